"""Chaos benchmark: ``dagcraft up --restart on-failure`` on an external router, with services
(and the router) SIGKILLed on a seeded schedule, on 127.0.0.1 only.

Every ``--every-s`` seconds (jittered) the schedule picks one service or, one time in three,
two at once, among the monitor, the commander, the learner, the sims and the router, and
kills them with SIGKILL; the launcher restarts the services (the learner resumes from its
checkpoint), the benchmark restarts the router on its port after ``--router-down-s``. The
kills stop after ``--minutes``; the run then goes on to its env-step budget. Reported (one
JSON object): whether the run finished (the learner reached its budget and the launcher
exited 0), the kills, the checkpoint resumes, the updates lost and env steps repeated (the
learner's work since its last checkpoint, redone after a resume), and per reliable topic the
messages published (the last heartbeat counters of each process incarnation) vs recorded.

    dagcraft bench chaos --minutes 2 --seed 0 [--total-steps 3000000] [--json]

A benchmark, not a test (tests/test_chaos.py runs a short schedule): it prints numbers;
docs/reliability.md records them.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from dagcraft.bus import free_port
from dagcraft.launch import terminate
from dagcraft.service import BUS_MODES
from dagcraft.services.monitor.recorder import info
from dagcraft.soak import count as count_messages

_UP_PID = re.compile(r"dagcraft\.launch: (\S+) is up \(pid (\d+)\)")
_STEPS = re.compile(r"\| steps +([\d.]+)M \|")


class _Progress:
    """The most env steps a learner progress line has reported so far, reading only the log
    lines that came since the last call."""

    def __init__(self, lines: list[str]):
        self.lines, self.read, self.steps = lines, 0, 0.0

    def __call__(self) -> float:
        new = self.lines[self.read :]
        self.read += len(new)
        found = [float(m) * 1e6 for line in new for m in _STEPS.findall(line)]
        self.steps = max([self.steps, *found])
        return self.steps


_RESUMED = re.compile(r"resumed at update (\d+) \(policy version \d+, (\d+) env steps\)")
MODULE_OF = {"monitor": "dagcraft.services.monitor.service",
             "commander": "dagcraft.services.commander.service",
             "learner": "dagcraft.services.learner.service",
             "sim": "dagcraft.services.sim.service"}  # fmt: skip


def children(parent: int) -> dict[str, int]:
    """The launcher's service processes now: name -> pid (from /proc: ppid and cmdline)."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat[stat.rindex(")") + 2 :].split()[1])
            if ppid != parent:
                continue
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        args = [a.decode(errors="replace") for a in argv]
        for name, module in MODULE_OF.items():
            if module in args:
                worker = args[args.index("--worker") + 1] if "--worker" in args else "0"
                out[f"sim-{worker}" if name == "sim" else name] = int(d.name)
    return out


class RouterProcess:
    """`dagcraft router` on a fixed loopback port, killed and started again by the schedule."""

    def __init__(self, port: int):
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "dagcraft.cli", "router", "--listen", self.endpoint],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        line = self.proc.stdout.readline()
        if "listening" not in line:
            raise RuntimeError(f"the router did not start: {line!r}")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            terminate(self.proc, 10)


def schedule(seed: int, minutes: float, every_s: float,
             victims: list[str]) -> list[tuple[float, list[str]]]:  # fmt: skip
    """(seconds after start, victims) for each kill: seeded, jittered +-50%, one time in three
    two victims at once."""
    rng = random.Random(seed)
    out, t = [], 0.0
    while True:
        t += every_s * rng.uniform(0.5, 1.5)
        if t > minutes * 60:
            return out
        k = 2 if rng.random() < 1 / 3 and len(victims) > 1 else 1
        out.append((round(t, 2), sorted(rng.sample(victims, k))))


def work_redone(stats_file: Path, log_text: str) -> dict[str, int]:
    """Updates lost and env steps repeated: at each restart the learner had logged updates
    (and env steps) past its checkpoint (``resumed at update N (..., S env steps)``; none
    before its first checkpoint: 0, 0); those are done again."""
    rows = [json.loads(line) for line in stats_file.read_text().splitlines() if line.strip()]
    resumes = [(int(n), int(s)) for n, s in _RESUMED.findall(log_text)]
    lost_updates = repeated_steps = 0
    best_update = best_steps = prev = 0
    for r in rows:
        if r["update"] <= prev:  # a restarted learner counts again from its checkpoint
            # its resume line names update r - 1; none: it started afresh (no checkpoint yet)
            match = next((x for x in resumes if x[0] == r["update"] - 1), (0, 0))
            if match in resumes:
                resumes.remove(match)
            n, steps = match
            lost_updates += best_update - n
            repeated_steps += max(0, best_steps - steps)
        best_update = max(best_update, r["update"])
        best_steps = max(best_steps, r["env_steps"])
        prev = r["update"]
    return {"resumes": len(_RESUMED.findall(log_text)), "updates_lost": lost_updates,
            "env_steps_repeated": repeated_steps, "updates": best_update,
            "env_steps": best_steps}  # fmt: skip


def chaos(minutes: float = 2.0, seed: int = 0, *, config: str = "configs/hrl_oracle.yaml",
          total_steps: int = 3_000_000, every_s: float = 15.0, router: bool = True,
          router_down_s: float = 2.0, sim_workers: int = 1, finish_timeout_s: float = 600.0,
          log_file: str | None = None, run_dir: Path | None = None,
          by_progress: bool = False, bus_mode: str = "client") -> dict[str, Any]:  # fmt: skip
    """Run the schedule on a fresh stack; the figures docs/reliability.md records. With
    ``by_progress`` each kill waits for its share of the budget instead of its second (the
    schedule's ``minutes`` spread over the first 80% of ``total_steps``, read from the
    learner's progress lines): on a host fast enough to spend the budget before the last
    second of the schedule, every kill still lands while the run goes on. ``bus_mode``: the
    services' (``dagcraft up --bus-mode``); in peer mode they talk directly and the router only
    introduces them."""
    started = time.time()
    with tempfile.TemporaryDirectory(prefix="dagcraft-chaos-") as tmp:
        run_dir = Path(run_dir or Path(tmp) / "run")
        rtr = RouterProcess(free_port())
        rtr.start()
        victims = ["monitor", "commander", "learner", *[f"sim-{w}" for w in range(sim_workers)]]
        if router:
            victims.append("router")
        plan = schedule(seed, minutes, every_s, victims)
        cmd = [sys.executable, "-m", "dagcraft.cli", "up", "--config", config, "--run-dir",
               str(run_dir), "--run-id", "chaos", "--connect", rtr.endpoint, "--restart",
               "on-failure", "--total-steps", str(total_steps), "--sim-workers",
               str(sim_workers), "--metrics-port", "-1", "--dashboard-port", "-1",
               "--bus-mode", bus_mode]  # fmt: skip
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        lines: list[str] = []
        threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
        done: list[dict[str, Any]] = []
        rc = None
        try:
            deadline = time.monotonic() + 180
            while not _UP_PID.search("".join(lines)) or "sim-0 is up" not in "".join(lines):
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError("the stack did not come up:\n" + "".join(lines)[-3000:])
                time.sleep(0.2)
            t0 = time.monotonic()
            span = max(minutes * 60.0, 1e-9)
            progress = _Progress(lines)
            for at, names in plan:
                while proc.poll() is None and (
                    progress() < 0.8 * total_steps * at / span
                    if by_progress
                    else time.monotonic() - t0 < at
                ):
                    time.sleep(0.1)
                if proc.poll() is not None:
                    break
                pids = children(proc.pid)
                killed = []
                for name in names:
                    if name == "router":
                        rtr.kill()
                        killed.append(name)
                    elif name in pids:
                        os.kill(pids[name], signal.SIGKILL)
                        killed.append(name)
                if "router" in killed:
                    time.sleep(router_down_s)
                    rtr.start()
                done.append({"at_s": round(time.monotonic() - t0, 1), "killed": killed})
            try:
                rc = proc.wait(timeout=finish_timeout_s)
            except subprocess.TimeoutExpired:
                rc = None
        finally:
            terminate(proc, 60)
            rtr.stop()
        text = "".join(lines)
        if log_file:
            Path(log_file).write_text(text)
        segments = sorted(run_dir.glob("segment-*.mcap"))
        stats = run_dir / "stats.jsonl"
        redone = work_redone(stats, text) if stats.exists() else {}
        counts = count_messages(run_dir)
        readable = [run_dir / "recovered" / s.name if (run_dir / "recovered" / s.name).exists()
                    else s for s in segments]  # fmt: skip
        outages = sum(len(info(s)["outages"]) for s in readable)
        killed_segments = sum(1 for s in segments if not info(s)["indexed"])
    reached = redone.get("env_steps", 0) >= total_steps
    return {
        "date": time.strftime("%Y-%m-%d %H:%M", time.localtime(started)),
        "machine": {"cpus": os.cpu_count()},
        "minutes": minutes,
        "seed": seed,
        "config": config,
        "total_steps": total_steps,
        "bus_mode": bus_mode,
        "finished": rc == 0 and reached,
        "launcher_exit_code": rc,
        "kills": done,
        "kills_total": sum(len(d["killed"]) for d in done),
        **redone,
        "restarts_logged": text.count("restarting it"),
        # restarted before its first checkpoint: training started over and its stats file
        # with it, so updates_lost cannot count what those incarnations did
        "learner_restarts_from_scratch": text.count("it starts over"),
        "segments": len(segments),
        "segments_recovered": killed_segments,
        "recording_gaps_noted": outages,
        "messages": counts,
        "published_total": sum(c["published"] for c in counts.values()),
        "recorded_total": sum(c["recorded"] for c in counts.values()),
        "lost_total": sum(c["lost"] for c in counts.values()),
        "tracebacks": text.count("Traceback (most recent call last)"),
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, default=2.0, help="how long the kills go on")
    p.add_argument("--seed", type=int, default=0, help="the schedule's seed")
    p.add_argument("--config", default="configs/hrl_oracle.yaml")
    p.add_argument("--total-steps", type=int, default=3_000_000, help="the run's env-step budget")
    p.add_argument("--every-s", type=float, default=15.0, help="mean seconds between kills")
    p.add_argument("--no-router", action="store_true", help="never kill the router")
    p.add_argument("--router-down-s", type=float, default=2.0)
    p.add_argument("--sim-workers", type=int, default=1)
    p.add_argument("--log", default=None, help="also write the stack's log here")
    p.add_argument(
        "--bus-mode",
        choices=BUS_MODES,
        default="client",
        help="the services' bus mode (dagcraft up --bus-mode)",
    )


def run_from_args(args: argparse.Namespace, json_out: bool = False) -> int:
    result = chaos(args.minutes, args.seed, config=args.config, total_steps=args.total_steps,
                   every_s=args.every_s, router=not args.no_router,
                   router_down_s=args.router_down_s, sim_workers=args.sim_workers,
                   log_file=args.log, bus_mode=args.bus_mode)  # fmt: skip
    print(json.dumps(result) if json_out else json.dumps(result, indent=2))
    return 0 if result["finished"] else 1
