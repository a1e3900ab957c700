"""`dagcraft health` (heartbeat files, for container healthchecks) and `dagcraft router` (a
standalone Zenoh router from the project's safe config), both on 127.0.0.1 only."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from dagcraft import health
from dagcraft.bus import Router, free_port, load_config_file, zenoh_config
from dagcraft.cli import main
from dagcraft.service import ServiceConfig, ServiceContext

ROOT = Path(__file__).resolve().parent.parent


# ---- health files --------------------------------------------------------------------------


def test_health_file_fresh_old_stopping_missing_garbage(tmp_path: Path) -> None:
    health.write(tmp_path, "learner", state="running", pid=7, now=1000.0)
    ok, why = health.check(tmp_path, "learner", max_age_s=10, now=1005.0)
    assert ok and "running" in why
    ok, why = health.check(tmp_path, "learner", max_age_s=10, now=1011.0)
    assert not ok and "11.0 s ago" in why
    health.write(tmp_path, "learner", state=health.STOPPING, pid=7, now=1000.0)
    ok, why = health.check(tmp_path, "learner", max_age_s=10, now=1001.0)
    assert not ok and "stopping" in why
    ok, why = health.check(tmp_path, "sim-0", now=1001.0)
    assert not ok and "no heartbeat yet" in why
    (tmp_path / "monitor.json").write_text("{not json")
    ok, why = health.check(tmp_path, "monitor")
    assert not ok and "unreadable" in why
    assert not list(tmp_path.glob(".*.tmp")), "a temporary file was left behind"


def test_health_cli_exit_codes(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.delenv(health.ENV, raising=False)
    assert main(["health", "--service", "monitor"]) == 2  # no directory anywhere
    assert main(["health", "--service", "monitor", "--dir", str(tmp_path)]) == 1
    health.write(tmp_path, "monitor", state="degraded", pid=os.getpid())
    monkeypatch.setenv(health.ENV, str(tmp_path))
    assert main(["health", "--service", "monitor"]) == 0  # from $DAGCRAFT_HEALTH_DIR
    assert "degraded" in capsys.readouterr().out
    record = json.loads((tmp_path / "monitor.json").read_text())
    record["time"] -= 60
    (tmp_path / "monitor.json").write_text(json.dumps(record))
    assert main(["health", "--service", "monitor", "--max-age", "30"]) == 1


def test_a_service_writes_its_heartbeat_file_and_says_stopping_at_close(tmp_path: Path) -> None:
    with Router() as router:
        cfg = ServiceConfig(connect=router.endpoint, run_id="health", heartbeat_s=0.1,
                            metrics_port=-1, health_dir=str(tmp_path))  # fmt: skip
        ctx = ServiceContext("sim-0", cfg)
        try:
            assert not (tmp_path / "sim-0.json").exists(), "written before ready()"
            ctx.ready()
            deadline = time.monotonic() + 5
            while not (tmp_path / "sim-0.json").exists() and time.monotonic() < deadline:
                time.sleep(0.02)
            ok, why = health.check(tmp_path, "sim-0", max_age_s=2)
            assert ok, why
            first = json.loads((tmp_path / "sim-0.json").read_text())["time"]
            time.sleep(0.35)
            assert json.loads((tmp_path / "sim-0.json").read_text())["time"] > first  # fresh
        finally:
            ctx.close()
        ok, why = health.check(tmp_path, "sim-0", max_age_s=2)
        assert not ok and "stopping" in why


def test_a_service_trims_the_c_heap_on_its_schedule(tmp_path: Path, monkeypatch) -> None:
    from dagcraft import service

    assert isinstance(service.malloc_trim(), bool)  # the real call (glibc) never raises
    calls: list[float] = []
    monkeypatch.setattr(service, "malloc_trim", lambda: calls.append(time.monotonic()) or True)
    with Router() as router:
        for every_s in (0.1, 0.0):
            calls.clear()
            cfg = ServiceConfig(connect=router.endpoint, run_id="trim", heartbeat_s=0.02,
                                metrics_port=-1, malloc_trim_s=every_s)  # fmt: skip
            ctx = ServiceContext("monitor", cfg)
            try:
                ctx.ready()
                deadline = time.monotonic() + (5.0 if every_s else 0.5)
                while len(calls) < 3 and time.monotonic() < deadline:
                    time.sleep(0.02)
            finally:
                ctx.close()
            if every_s:  # on its schedule (never two within 0.1 s), counted in the heartbeat's
                assert len(calls) >= 3 and ctx.counters["malloc_trims"] == len(calls)
                assert min(b - a for a, b in itertools.pairwise(calls)) >= 0.09
            else:  # 0: never
                assert calls == [] and "malloc_trims" not in ctx.counters


def test_the_launcher_caps_malloc_arenas_unless_the_environment_says(monkeypatch) -> None:
    from dagcraft import launch

    seen: list[dict] = []

    class _Proc:
        stdout = iter(())

    monkeypatch.setattr(
        launch.subprocess, "Popen", lambda *a, env, **k: seen.append(env) or _Proc()
    )
    member = launch.Member("sim-0", "dagcraft.services.sim.service", [])
    monkeypatch.delenv("MALLOC_ARENA_MAX", raising=False)
    launch._spawn(member, "tok")
    monkeypatch.setenv("MALLOC_ARENA_MAX", "8")
    launch._spawn(member, "tok")
    assert [e["MALLOC_ARENA_MAX"] for e in seen] == [launch.MALLOC_ARENA_MAX, "8"] == ["2", "8"]
    assert seen[0]["DAGCRAFT_TOKEN"] == "tok"


# ---- the router ----------------------------------------------------------------------------


def _client_opens(ep: str) -> None:
    s = zenoh.open(zenoh_config(mode="client", connect=[ep], connect_timeout_s=3))
    s.close()


def test_router_on_a_named_endpoint_and_from_a_checked_file(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with Router(listen=ep) as r:
        assert r.endpoint == ep
        _client_opens(ep)
    # the project's router file (deploy/zenoh/router.json5), moved onto loopback
    text = json.loads((ROOT / "deploy/zenoh/router.json5").read_text())
    ep2 = f"tcp/127.0.0.1:{free_port()}"
    text["listen"]["endpoints"] = [ep2]
    (tmp_path / "router.json5").write_text(json.dumps(text))
    with Router(config=load_config_file(tmp_path / "router.json5", modes=("router",))) as r:
        assert r.endpoint == ep2
        _client_opens(ep2)


def test_router_config_files_are_held_to_the_network_rule(tmp_path: Path) -> None:
    base = json.loads((ROOT / "deploy/zenoh/router.json5").read_text())
    multicast = {**base, "scouting": {"multicast": {"enabled": True}}}
    (tmp_path / "m.json5").write_text(json.dumps(multicast))
    with pytest.raises(ValueError, match="multicast"):
        load_config_file(tmp_path / "m.json5", modes=("router",))
    deaf = {**base, "listen": {"endpoints": []}}
    (tmp_path / "d.json5").write_text(json.dumps(deaf))
    with pytest.raises(ValueError, match="listen/endpoints"):
        load_config_file(tmp_path / "d.json5", modes=("router",))
    # a router file is no service's config, and a client file no router's
    with pytest.raises(ValueError, match="mode"):
        load_config_file(ROOT / "deploy/zenoh/router.json5")
    with pytest.raises(ValueError, match="mode"):
        load_config_file(ROOT / "deploy/zenoh/client.json5", modes=("router",))


def test_dagcraft_router_process_serves_until_sigterm() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "dagcraft.cli", "router", "--listen", ep],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert f"listening on {ep}" in line, line
        _client_opens(ep)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
