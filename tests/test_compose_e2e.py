"""The compose deployment end to end: docker-compose.yml (+ docker-compose.local.yml, only for
the images that cannot be pulled here) in containers, trained to 90% of the goal.

Run by ``make test-compose``: deploy/docker/test-compose.sh builds the images first (the
dagcraft image offline from a wheelhouse, on a debootstrap Debian base, and Debian's
Prometheus), then runs this with DAGCRAFT_COMPOSE_E2E=1; without it the test is skipped (it
drives the machine's Docker engine), and ``make test`` deselects it (marker ``compose``). It
needs root, a Docker engine and docker-compose, and fails (does not skip) without them.

What it checks, in a fresh folder (no ./runs: as on a fresh clone) with a fresh DAGCRAFT_TOKEN:
- the stack comes up in order (the monitor healthy before the others start);
- the sim container, SIGKILLed mid-run from the host, is restarted by its policy and training
  goes on (more updates after the kill); the same for the router, and the monitor notes the
  recording's gap (a ``dagcraft.outage`` metadata record);
- the default HRL + oracle config reaches 90% goal (learner stats.jsonl on the host);
- one metric through the containerized Prometheus' HTTP API;
- a STOP Control with the token ends the run; `docker-compose down` leaves no container;
- the recording, read on the host: every topic of an HRL run present, the file closed cleanly
  (indexed, with a summary), not recovered.
Everything stays on this machine: containers talk on the compose bridge network; the test
reaches the published 127.0.0.1 ports.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from dagcraft import topics
from dagcraft.bus import Bus
from dagcraft.proto import pb
from dagcraft.service import send_control

pytestmark = [
    pytest.mark.compose,
    # it builds nothing but drives the machine's Docker engine: only when asked for
    pytest.mark.skipif(
        os.environ.get("DAGCRAFT_COMPOSE_E2E") != "1",
        reason="run by `make test-compose` (DAGCRAFT_COMPOSE_E2E=1)",
    ),
]

ROOT = Path(__file__).resolve().parent.parent
PROJECT = "dagcraft-e2e"
RUN_ID = "compose"
GOAL_RATE = 0.9
DEADLINE_S = 600.0  # the whole run, start to 90% goal (about 2 minutes here)


def compose(workdir: Path, env: dict, *args: str, timeout: float = 300.0,
            check: bool = True) -> subprocess.CompletedProcess:  # fmt: skip
    cmd = ["docker-compose", "-p", PROJECT, "-f", "docker-compose.yml",
           "-f", "docker-compose.local.yml", *args]  # fmt: skip
    return subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True,
                          timeout=timeout, check=check)  # fmt: skip


def container(workdir: Path, env: dict, service: str) -> str:
    return compose(workdir, env, "ps", "-q", service).stdout.strip()


def inspect(cid: str, fmt: str) -> str:
    return subprocess.run(["docker", "inspect", "-f", fmt, cid], capture_output=True,
                          text=True, check=True).stdout.strip()  # fmt: skip


def stats_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):  # a line being written
            rows.append(json.loads(line))
    return rows


def wait(pred, timeout_s: float, what: str, every_s: float = 1.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = pred()
        if value:
            return value
        time.sleep(every_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def fresh_checkout(tmp: Path) -> Path:
    """The files the compose run mounts, in a folder with no runs/ (as a fresh clone)."""
    work = tmp / "clone"
    for rel in ("docker-compose.yml", "docker-compose.local.yml", "deploy/zenoh/router.json5",
                "prometheus/prometheus.yml", "grafana"):  # fmt: skip
        src, dst = ROOT / rel, work / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if src.is_dir() else shutil.copy2)(src, dst)
    return work


def test_compose_trains_to_goal_survives_a_sim_kill_and_records(tmp_path: Path) -> None:
    assert shutil.which("docker-compose"), "docker-compose is not installed"
    subprocess.run(["docker", "info"], capture_output=True, check=True)
    for image in ("dagcraft:latest", "dagcraft-prometheus:local"):
        subprocess.run(["docker", "image", "inspect", image], capture_output=True, check=True)
    work = fresh_checkout(tmp_path)
    token = secrets.token_urlsafe(24)
    env = {**os.environ, "DAGCRAFT_TOKEN": token}
    run_dir = work / "runs" / RUN_ID
    compose(work, env, "down", "-v", "--remove-orphans", check=False)
    t0 = time.monotonic()
    try:
        up = compose(work, env, "up", "-d", timeout=300.0)
        assert up.returncode == 0, up.stderr
        # the monitor was healthy before the others started (depends_on: service_healthy)
        mon = container(work, env, "monitor")
        assert inspect(mon, "{{.State.Health.Status}}") == "healthy"
        for svc in ("commander", "learner", "sim"):
            cid = container(work, env, svc)
            assert inspect(cid, "{{.State.Running}}") == "true", svc
            assert inspect(cid, "{{.State.StartedAt}}") >= inspect(mon, "{{.State.StartedAt}}")

        # training runs; then the sim is killed as a crash would (SIGKILL from the host, not
        # `docker kill`, which counts as a manual stop and is not restarted)
        stats = run_dir / "stats.jsonl"
        wait(lambda: len(stats_rows(stats)) >= 5, 240.0, "5 training updates")
        sim = container(work, env, "sim")
        os.kill(int(inspect(sim, "{{.State.Pid}}")), signal.SIGKILL)
        n_kill = len(stats_rows(stats))
        wait(lambda: int(inspect(sim, "{{.RestartCount}}")) >= 1
             and inspect(sim, "{{.State.Running}}") == "true", 60.0, "the sim restarted")  # fmt: skip
        wait(lambda: len(stats_rows(stats)) >= n_kill + 5, 180.0, "updates after the sim kill")

        # the router too (restart: unless-stopped brings it back): every service reconnects,
        # training goes on, and the monitor notes the gap in the recording
        router = container(work, env, "zenohd")
        os.kill(int(inspect(router, "{{.State.Pid}}")), signal.SIGKILL)
        n_router = len(stats_rows(stats))
        wait(lambda: int(inspect(router, "{{.RestartCount}}")) >= 1
             and inspect(router, "{{.State.Running}}") == "true", 60.0, "the router restarted")  # fmt: skip
        wait(lambda: len(stats_rows(stats)) >= n_router + 5, 180.0,
             "updates after the router restart")  # fmt: skip

        def reached() -> dict | None:
            rows = stats_rows(stats)
            hit = [r for r in rows if (r.get("goal_success_rate") or 0) >= GOAL_RATE]
            return hit[0] if hit else None

        first = wait(reached, DEADLINE_S - (time.monotonic() - t0), f"{GOAL_RATE:.0%} goal", 2.0)
        print(f"compose: {GOAL_RATE:.0%} goal at update {first['update']}, "
              f"{first['env_steps']:,} env steps, {time.monotonic() - t0:.0f} s after up")  # fmt: skip

        # one metric through the containerized Prometheus (it scrapes every 5 s)
        def scraped() -> float | None:
            q = urllib.parse.urlencode({"query": "dagcraft_sim_env_steps_total"})
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:9090/api/v1/query?{q}",
                                            timeout=5) as r:  # fmt: skip
                    body = json.load(r)
            except OSError:
                return None
            vals = [float(s["value"][1]) for s in body["data"]["result"]]
            return max(vals) if vals and max(vals) > 0 else None

        steps = wait(scraped, 60.0, "dagcraft_sim_env_steps_total in Prometheus", 2.0)
        assert steps > 0

        # the run ends as a user ends it: a STOP Control carrying the token, over the router
        with Bus.connect("tcp/127.0.0.1:7447", mode="client", name="e2e-stopper") as bus:
            send_control(bus, RUN_ID, pb.Control.COMMAND_STOP, reason="e2e done", token=token)
        for svc in ("learner", "sim", "commander"):
            cid = container(work, env, svc)
            wait(lambda c=cid: inspect(c, "{{.State.Running}}") == "false", 60.0, f"{svc} exit")
            assert inspect(cid, "{{.State.ExitCode}}") == "0", svc
    finally:
        logs = compose(work, env, "logs", "--no-color", "--tail", "40", check=False).stdout
        down = compose(work, env, "down", "-v", "--remove-orphans", timeout=180.0, check=False)
        left = subprocess.run(["docker", "ps", "-aq", "--filter",
                               f"label=com.docker.compose.project={PROJECT}"],
                              capture_output=True, text=True).stdout.split()  # fmt: skip
        if down.returncode != 0 or left:
            print(logs)
    assert down.returncode == 0, down.stderr
    assert not left, f"containers left behind: {left}"

    # the recording, on the host: closed cleanly (indexed), every topic of an HRL run
    from dagcraft.services.monitor.recorder import info

    segments = sorted(run_dir.glob("segment-*.mcap"))
    assert segments, f"no recording in {run_dir}"
    summaries = [info(p) for p in segments]
    assert all(s["indexed"] and not s["truncated"] for s in summaries), summaries
    assert not list(run_dir.glob("*recovered*")), "a segment had to be recovered"
    outages = [o for s in summaries for o in s["outages"]]
    assert len(outages) >= 1 and all(float(o["seconds"]) < 60 for o in outages), outages
    print(f"compose: router outage noted in the recording: {outages}")
    keys = {t["key"] for s in summaries for t in s["topics"]}
    expected = {t.name for t in topics.TOPICS if t is not topics.WEIGHTS}
    seen = {t.name for k in keys if (t := topics.topic_of(k)) is not None}
    assert expected <= seen, f"topics missing from the recording: {sorted(expected - seen)}"
