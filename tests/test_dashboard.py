"""The dashboard (services/monitor/dashboard.py): its state from raw samples, its HTTP API on a
real uvicorn server on 127.0.0.1, the page and its script, and the same state fed from an MCAP
recording (``dagcraft dashboard FILE.mcap``). The page in a real browser: test_dashboard_browser.
"""

from __future__ import annotations

import io
import itertools
import threading
import time
from pathlib import Path

import httpx
import pytest
from PIL import Image

from dagcraft import topics
from dagcraft.proto import pb
from dagcraft.services.monitor.dashboard import (
    DashboardServer,
    DashboardState,
    feed_recording,
    serve_recording,
)
from dagcraft.services.monitor.recorder import SegmentedRecorder, recording_files
from dagcraft.services.monitor.replay import _world_of
from dagcraft.world import load_world

RUN = "dash"


@pytest.fixture(scope="module")
def spec():
    return load_world(None)


def _stats(update: int, spec) -> pb.TrainingStats:
    names = [s.name for s in spec.subtasks]
    return pb.TrainingStats(
        update=update, env_steps=1000 * update, policy_version=update, subtasks=names,
        completion_rates=[min(1.0, 0.1 * update)] * len(names), goal_success_rate=0.05 * update,
        td_error_var=[0.5 / update, 0.25 / update], approx_kl_max=0.01 + 0.002 * update,
        mean_episode_return=2.0 * update, env_steps_per_s=9000.0, early_stop=update == 3,
    )  # fmt: skip


def _messages(spec) -> list[tuple[str, object]]:
    """A small run's worth of messages: (key, message)."""
    K = pb.CommanderQueryLog
    out: list[tuple[str, object]] = [
        (topics.WORLD.key(RUN), pb.WorldSpec(name=spec.name, source_yaml=spec.source_yaml)),
        (topics.HEARTBEAT.key(RUN, service="learner"),
         pb.Heartbeat(service="learner", state=pb.Heartbeat.STATE_RUNNING)),
        (topics.INVENTORY.key(RUN, worker=0),
         pb.InventoryReport(env_ids=[1, 9], n_agents=2, options=[0, 1, 2, 3])),
        (topics.ASSIGNMENT.key(RUN, worker=0),
         pb.OptionAssignment(env_ids=[1, 9], n_agents=2, options=[4, -1, 5, 5])),
        (topics.QUERY_LOG.key(RUN), K(kind=K.KIND_ASSIGNMENT, backend="llm", model="smol",
                                      reasoning="wood first: the pickaxe needs it",
                                      latency_s=0.8, n_envs_served=2)),
        (topics.QUERY_LOG.key(RUN), K(kind=K.KIND_ASSIGNMENT, backend="llm", error="bad json",
                                      fallback=True)),
        (topics.WEIGHTS.key(RUN), pb.WeightVector(update=2, subtasks=["wood", "stone"],
                                                  ema_weights=[1.2, 0.8], shaping_lambda=0.9)),
        (topics.EPISODE.key(RUN, worker=0), pb.EpisodeSummary(goal=1, episode_return=43.0)),
        (topics.EPISODE.key(RUN, worker=0), pb.EpisodeSummary(truncated=True)),
        (topics.ROLLOUT.key(RUN, worker=0), pb.RolloutBatch(worker=0)),
    ]  # fmt: skip
    out += [(topics.STATS.key(RUN), _stats(u, spec)) for u in (1, 2, 3)]
    for step in range(3):
        frame = pb.Frame(env_id=0, step=step, agent_x=[5 + step, 6], agent_y=[5, 7],
                         agent_hp=[100, 100], enemy_x=[50], enemy_y=[10], enemy_hp=[100],
                         enemy_alive=[True], inventory=[1, 0, 0, 0, 0, 0, 0, 0, 0],
                         options=[1, 2])  # fmt: skip
        out.append((topics.FRAME.key(RUN, worker=0), frame))
    out.append((topics.FRAME.key(RUN, worker=1), pb.Frame(env_id=8, step=1)))  # not env 0
    return out


def _fed(spec) -> DashboardState:
    state = DashboardState(spec, run_id=RUN, envs_shown=4)
    for n, (key, msg) in enumerate(_messages(spec)):
        msg.header.stamp_ns = 10**18 + n * 10**9
        state.ingest(key, msg.DESCRIPTOR.full_name, msg.SerializeToString(), msg.header.stamp_ns)
    return state


def _check_snapshot(snap: dict, spec) -> None:
    u = snap["updates"]
    assert u["update"] == [1, 2, 3]
    assert u["env_steps"] == [1000, 2000, 3000]
    assert u["kl_max"] == pytest.approx([0.012, 0.014, 0.016])
    assert u["early_stop"] == [False, False, True]
    assert u["reward"] == [2.0, 4.0, 6.0]
    assert set(u["completion"]) == {s.name for s in spec.subtasks}
    assert u["completion"]["wood"] == pytest.approx([0.1, 0.2, 0.3])
    assert u["td_var"][1] == pytest.approx([0.25, 0.125, 0.25 / 3])
    assert snap["weights"] == {"update": [2], "targets": ["wood", "stone"],
                               "values": [pytest.approx([1.2, 0.8])],
                               "lambda": [pytest.approx(0.9)]}  # fmt: skip
    names = [o.name for o in spec.options]
    # env 1: reported (0, 1), then assigned (4, keep); env 9 is not among the 4 shown; env 0
    # from its last frame
    assert snap["options"] == [{"env_id": 0, "options": [names[1], names[2]]},
                               {"env_id": 1, "options": [names[4], names[1]]}]  # fmt: skip
    d = snap["decisions"]
    assert d["total"] == 2
    assert d["entries"][0]["error"] == "bad json" and d["entries"][0]["fallback"]
    assert d["entries"][1]["reasoning"] == "wood first: the pickaxe needs it"
    assert snap["episodes"] == {"total": 2, "goal": 1, "truncated": 1}
    assert snap["frame"]["seq"] == 3 and snap["frame"]["first_seq"] == 1
    assert snap["services"]["learner"]["state"] == "running"
    assert snap["messages"]["rollout"] == 1 and snap["messages"]["frame"] == 4
    assert snap["kl_target"] == 0.015
    assert snap["errors"] == 0


def test_state_from_samples(spec) -> None:
    _check_snapshot(_fed(spec).snapshot(), spec)


def test_bad_samples_are_counted_not_raised(spec) -> None:
    state = DashboardState(spec)
    state.ingest(topics.STATS.key(RUN), "dagcraft.v1.TrainingStats", b"\xff\xff\xff")
    state.ingest(topics.WORLD.key(RUN), "dagcraft.v1.WorldSpec",
                 pb.WorldSpec(source_yaml="grid: [").SerializeToString())  # fmt: skip
    snap = state.snapshot()
    assert snap["errors"] == 2 and snap["n_updates"] == 0
    assert snap["world"]["name"] == spec.name  # the bad world did not replace the good one


def test_long_series_are_thinned(spec) -> None:
    state = DashboardState(spec, max_points=50)
    for u in range(1, 1001):
        msg = _stats(u, spec)
        state.ingest(topics.STATS.key(RUN), msg.DESCRIPTOR.full_name, msg.SerializeToString())
    updates = state.snapshot()["updates"]["update"]
    assert len(updates) <= 51 and updates[0] == 1 and updates[-1] == 1000
    assert updates == sorted(updates)


def test_http_api_page_and_frame(spec) -> None:
    server = DashboardServer(_fed(spec), "127.0.0.1", 0).start()
    try:
        assert server.url.startswith("http://127.0.0.1:")
        with httpx.Client(base_url=server.url, timeout=10) as client:
            _check_snapshot(client.get("/api/state").json(), spec)
            page = client.get("/")
            assert page.status_code == 200 and "chart-completion" in page.text
            for asset in ("/static/dashboard.js", "/static/dashboard.css"):
                assert client.get(asset).status_code == 200, asset
            png = client.get("/api/frame.png", params={"seq": 2})
            assert png.headers["content-type"] == "image/png"
            img = Image.open(io.BytesIO(png.content))
            assert img.width > 300 and img.height > 300
            newest = client.get("/api/frame.png").content
            assert newest != png.content  # agent 0 moved between frames 2 and 3
            # nothing mutates: no endpoint takes anything but GET
            for path in ("/api/state", "/api/frame.png", "/"):
                assert client.post(path).status_code == 405
    finally:
        server.close()
    with pytest.raises(httpx.ConnectError):
        httpx.get(server.url + "api/state", timeout=2)


def test_no_frame_yet_is_404(spec) -> None:
    server = DashboardServer(DashboardState(spec), "127.0.0.1", 0).start()
    try:
        assert httpx.get(server.url + "api/frame.png", timeout=10).status_code == 404
    finally:
        server.close()


def test_busy_port_fails_at_once(spec) -> None:
    server = DashboardServer(DashboardState(spec), "127.0.0.1", 0).start()
    try:
        with pytest.raises(OSError, match="in use"):
            DashboardServer(DashboardState(spec), "127.0.0.1", server.port)
    finally:
        server.close()


def _record(spec, directory: Path, **kwargs) -> Path:
    rec = SegmentedRecorder(".", RUN, directory=directory, flush_interval_s=1.0, **kwargs)
    for n, (key, msg) in enumerate(_messages(spec)):
        stamp = 10**18 + n * 10**7
        msg.header.stamp_ns = stamp
        rec.write(key, msg.DESCRIPTOR.full_name, msg.SerializeToString(), log_time_ns=stamp,
                  publish_time_ns=stamp)  # fmt: skip
    path = rec.path
    rec.close()
    return path


def test_a_recording_feeds_the_same_state(spec, tmp_path: Path) -> None:
    path = _record(spec, tmp_path)
    state = DashboardState(spec, run_id=RUN)
    assert feed_recording(state, path) == len(_messages(spec))
    _check_snapshot(state.snapshot(), spec)
    # at the recorded pace (10 ms gaps, twice as fast): the same, a bit later
    paced = DashboardState(spec, run_id=RUN)
    t0 = time.monotonic()
    assert feed_recording(paced, path, speed=2.0) == len(_messages(spec))
    assert time.monotonic() - t0 >= 0.9 * (len(_messages(spec)) - 1) * 0.005
    _check_snapshot(paced.snapshot(), spec)


def test_a_run_folder_of_many_segments_feeds_the_same_state(spec, tmp_path: Path) -> None:
    """A monitor that rotated its segments (``--segment-mb``): the run folder is the recording.
    The world, published once at the start, is found from any of its segments."""
    _record(spec, tmp_path, max_bytes=1)  # every write fills its segment: one message each
    files = recording_files(tmp_path)
    assert len(files) == len(_messages(spec))
    state = DashboardState(spec, run_id=RUN)
    for f in files:
        feed_recording(state, f)
    _check_snapshot(state.snapshot(), spec)

    other = load_world("worlds/suite/gen-k3-d4-t0.yaml")
    rec = SegmentedRecorder(".", RUN, directory=tmp_path / "other", max_bytes=1)
    world = pb.WorldSpec(name=other.name, source_yaml=other.source_yaml)
    rec.write(topics.WORLD.key(RUN), world.DESCRIPTOR.full_name, world.SerializeToString())
    rec.write(
        topics.STATS.key(RUN), "dagcraft.v1.TrainingStats", _stats(1, other).SerializeToString()
    )
    rec.close()
    later = recording_files(tmp_path / "other")[-1]
    assert later.name == "segment-001.mcap"
    assert _world_of(later).name == _world_of(tmp_path / "other").name == other.name != spec.name


@pytest.mark.parametrize("whole_folder", [False, True])
def test_serve_recording_until_stopped(spec, tmp_path: Path, monkeypatch, whole_folder) -> None:
    """``dagcraft dashboard FILE.mcap``, and ``dagcraft dashboard RUN_DIR`` on a run whose
    monitor rotated its segments."""
    path = _record(spec, tmp_path, max_bytes=1 if whole_folder else None)
    path = tmp_path if whole_folder else path
    servers: list[DashboardServer] = []
    real_start = DashboardServer.start

    def spy_start(self, *args, **kwargs):
        servers.append(self)
        return real_start(self, *args, **kwargs)

    monkeypatch.setattr(DashboardServer, "start", spy_start)
    stop = threading.Event()
    th = threading.Thread(target=serve_recording, args=(path,), daemon=True,
                          kwargs={"port": 0, "stop": stop})  # fmt: skip
    th.start()
    try:
        deadline = time.monotonic() + 10
        snap: dict = {}
        while time.monotonic() < deadline and snap.get("n_updates") != 3:
            time.sleep(0.05)
            if servers and servers[0]._server.started:
                snap = httpx.get(servers[0].url + "api/state", timeout=5).json()
        _check_snapshot(snap, spec)
    finally:
        stop.set()
        th.join(10)
    assert not th.is_alive()


def test_the_update_history_stays_bounded_over_a_long_run() -> None:
    """An hour is ~8,500 updates: the dashboard keeps evenly spaced rows (at most 2x the points
    it draws), the first and the latest among them, and counts them all."""
    from dagcraft.services.monitor.dashboard import DashboardState

    state = DashboardState(load_world(), run_id="r", max_points=50)
    key = topics.STATS.key("r")
    for u in range(1, 8555):
        msg = pb.TrainingStats(update=u, env_steps=u * 16384)
        state.ingest(key, "dagcraft.v1.TrainingStats", msg.SerializeToString())
    kept = state.updates.kept
    assert len(kept) <= 100 and len(state.updates) == 8554
    steps = [r["env_steps"] for r in state.updates.rows()]
    assert steps[0] == 16384 and steps[-1] == 8554 * 16384  # the first and the latest
    gaps = {b - a for a, b in itertools.pairwise(steps[:-1])}
    assert len(gaps) == 1  # evenly spaced (the latest aside)
    snap = state.snapshot()
    assert snap["n_updates"] == 8554 and len(snap["updates"]["env_steps"]) <= 50 + 1
    assert snap["updates"]["env_steps"][-1] == 8554 * 16384
