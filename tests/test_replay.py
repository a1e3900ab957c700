"""Replay of recordings (dagcraft.services.monitor.replay), on loopback only.

Recordings are written here with :class:`McapRecorder` and known log times; each replay goes onto
a fresh router with a raw subscriber on ``dagcraft/**``. Every wait is bounded; the module runs in
a few seconds.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dagcraft import topics
from dagcraft.bus import Bus, Router, wait_for
from dagcraft.cli import main as cli_main
from dagcraft.proto import pack_array, pb
from dagcraft.services.monitor.recorder import McapRecorder, RecordedMessage, read_messages
from dagcraft.services.monitor.replay import (
    render_frames,
    replay,
    rewrite_run,
    run_replay,
    topic_filter,
)
from dagcraft.services.sim.core import N_ACTIONS, CraftSim
from dagcraft.world import load_world

RUN = "rec-1"
T0 = 1_735_689_600_000_000_000
WAIT_S = 5.0


class Collector:
    """Raw subscriber callback: (key, payload, schema, arrival monotonic time), thread-safe."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes, str, float]] = []
        self._lock = threading.Lock()

    def __call__(self, key: str, payload: bytes, schema: str, stamp_ns: int) -> None:
        with self._lock:
            self.items.append((key, payload, schema, time.monotonic()))

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)

    def wait(self, n: int, timeout_s: float = WAIT_S) -> bool:
        return wait_for(lambda: len(self) >= n, timeout_s)

    def triples(self) -> list[tuple[str, bytes, str]]:
        with self._lock:
            return [(k, p, s) for k, p, s, _ in self.items]


@dataclass
class Wire:
    """A fresh router, a publishing bus and a listening bus with a raw subscriber."""

    endpoint: str
    pub: Bus
    sub: Bus
    got: Collector

    def __iter__(self):
        return iter((self.pub, self.sub, self.got))


@pytest.fixture
def bus_pair() -> Iterator[Wire]:
    got = Collector()
    with (
        Router() as router,
        Bus.connect(router.endpoint, name="replay") as pub,
        Bus.connect(router.endpoint, name="listener") as sub,
    ):
        sub.subscribe_raw("dagcraft/**", got)
        assert pub.wait_for_subscribers(topics.WORLD.key(RUN), WAIT_S)
        yield Wire(router.endpoint, pub, sub, got)


def _hdr(i: int, sender: str) -> pb.Header:
    return pb.Header(run_id=RUN, sender=sender, seq=i, stamp_ns=T0 + i)


def _message(i: int) -> tuple[str, object]:
    """The i-th message of the mixed recording: several types on several keys."""
    kind = i % 7
    if kind == 0:
        return topics.FRAME.key(RUN, worker=i % 2), pb.Frame(
            header=_hdr(i, "sim-0"), env_id=8 * (i % 2), step=i, agent_x=[1, 2], agent_y=[3, 4]
        )
    if kind == 1:
        return topics.HEARTBEAT.key(RUN, service="sim-0"), pb.Heartbeat(
            service="sim-0", pid=1234, uptime_s=i * 0.1, counters={"published_frame": i}
        )
    if kind == 2:
        return topics.INVENTORY.key(RUN, worker=0), pb.InventoryReport(
            header=_hdr(i, "sim-0"), worker=0, env_ids=[i % 16], request_ids=[i]
        )
    if kind == 3:
        return topics.ASSIGNMENT.key(RUN, worker=0), pb.OptionAssignment(
            header=_hdr(i, "commander"), env_ids=[i % 16], request_ids=[i], options=[1, 2]
        )
    if kind == 4:
        return topics.STATS.key(RUN), pb.TrainingStats(
            header=_hdr(i, "learner"), update=i, env_steps=512 * i
        )
    if kind == 5:
        return topics.POLICY.key(RUN), pb.PolicyWeights(
            header=_hdr(i, "learner"),
            version=i,
            tensors=[pack_array("w", np.arange(6, dtype=np.float32).reshape(2, 3) * i)],
        )
    return topics.ROLLOUT.key(RUN, worker=1), pb.RolloutBatch(
        header=_hdr(i, "sim-1"), worker=1, num_envs=8, num_steps=4, policy_version=i
    )


def _record(path: Path, n: int = 200, gap_ns: int = 1_000_000) -> list[tuple[str, str, bytes]]:
    """Record n mixed messages at log times T0 + i * gap_ns; returns (key, type, payload)."""
    out = []
    with McapRecorder(path, background_flush=False) as rec:
        for i in range(n):
            key, msg = _message(i)
            data = msg.SerializeToString()
            rec.write(key, msg.DESCRIPTOR.full_name, data, log_time_ns=T0 + i * gap_ns)
            out.append((key, msg.DESCRIPTOR.full_name, data))
    return out


@pytest.fixture
def recording(tmp_path: Path) -> tuple[Path, list[tuple[str, str, bytes]]]:
    path = tmp_path / "mixed.mcap"
    return path, _record(path)


# ---- replay onto the bus ------------------------------------------------------------------------


@pytest.mark.parametrize("speed", [0.0, float("inf")])
def test_fast_replay_delivers_the_same_messages_in_order(bus_pair, recording, speed) -> None:
    pub, _, got = bus_pair
    path, written = recording
    counts = replay(path, pub, speed=speed)
    assert got.wait(len(written)), f"received {len(got)} of {len(written)}"
    time.sleep(0.1)  # nothing extra arrives
    assert got.triples() == [(k, p, t) for k, t, p in written]
    assert counts["messages"] == len(written)
    assert counts["bytes"] == sum(len(p) for _, _, p in written)
    assert counts["errors"] == 0 and counts["stopped"] is False
    assert counts["span_s"] == pytest.approx((len(written) - 1) * 1e-3)
    assert counts["wall_s"] < 5.0
    expected_keys: dict[str, int] = {}
    for k, _, _ in written:
        expected_keys[k] = expected_keys.get(k, 0) + 1
    assert counts["keys"] == expected_keys
    assert len(expected_keys) == 8  # two frame keys


def test_replayed_messages_decode_on_a_typed_subscriber(bus_pair, recording) -> None:
    """What a live service would see: every replayed sample passes the bus's checks."""
    pub, sub, _ = bus_pair
    path, written = recording
    typed: list[tuple[str, object]] = []
    lock = threading.Lock()

    def on(key: str, msg: object) -> None:
        with lock:
            typed.append((key, msg))

    sub.subscribe("dagcraft/**", on)
    assert pub.wait_for_subscribers(topics.WORLD.key(RUN), WAIT_S)
    replay(path, pub, speed=0)
    assert wait_for(lambda: len(typed) >= len(written), WAIT_S)
    assert sub.rejected == {}
    assert [(k, m.SerializeToString()) for k, m in typed] == [(k, p) for k, _, p in written]


def test_speed_one_keeps_the_recorded_timing(tmp_path: Path, bus_pair) -> None:
    pub, _, got = bus_pair
    path = tmp_path / "spaced.mcap"
    n, gap = 21, 0.05  # a 1.0 s recording
    written = _record(path, n=n, gap_ns=int(gap * 1e9))
    t0 = time.monotonic()
    counts = replay(path, pub, speed=1.0)
    took = time.monotonic() - t0
    assert counts["messages"] == n
    assert counts["span_s"] == pytest.approx(1.0)
    assert 0.95 <= took <= 2.0, took
    assert got.wait(n)
    arrivals = [t for _, _, _, t in got.items]
    assert arrivals[-1] - arrivals[0] >= 0.9
    gaps = np.diff(arrivals)
    assert np.median(gaps) == pytest.approx(gap, abs=0.02)
    assert got.triples() == [(k, p, t) for k, t, p in written]

    # twice as fast: about half the time
    t0 = time.monotonic()
    replay(path, pub, speed=2.0)
    took = time.monotonic() - t0
    assert 0.45 <= took <= 1.2, took


def test_stop_ends_a_replay_early(tmp_path: Path, bus_pair) -> None:
    pub, _, _ = bus_pair
    path = tmp_path / "long.mcap"
    _record(path, n=41, gap_ns=50_000_000)  # 2 s at speed 1
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    t0 = time.monotonic()
    counts = replay(path, pub, speed=1.0, stop=stop)
    assert time.monotonic() - t0 < 1.0
    assert counts["stopped"] is True
    assert 1 <= counts["messages"] < 41
    # a callable works too, and a stop that is already set publishes nothing
    assert replay(path, pub, speed=0, stop=lambda: True)["messages"] == 0


def test_topic_filtering(bus_pair, recording) -> None:
    pub, _, got = bus_pair
    path, written = recording
    frames = [(k, p, t) for k, t, p in written if t == topics.FRAME.message]
    counts = replay(path, pub, speed=0, topics=["frame"])
    assert counts["messages"] == len(frames) > 0
    assert got.wait(len(frames))
    time.sleep(0.1)
    assert got.triples() == frames

    # key expressions and several entries: worker 1's keys plus the stats
    got.items.clear()
    exprs = [f"dagcraft/{RUN}/sim/1/**", topics.STATS.key(RUN)]
    selected = [
        (k, p, t)
        for k, t, p in written
        if k.startswith(f"dagcraft/{RUN}/sim/1/") or k == topics.STATS.key(RUN)
    ]
    counts = replay(path, pub, speed=0, topics=exprs)
    assert counts["messages"] == len(selected)
    assert got.wait(len(selected))
    time.sleep(0.1)
    assert got.triples() == selected
    assert {k for k, _, _ in selected} == {
        topics.FRAME.key(RUN, worker=1),
        topics.ROLLOUT.key(RUN, worker=1),
        topics.STATS.key(RUN),
    }
    # nothing matches: nothing is published
    assert replay(path, pub, speed=0, topics=["dagcraft/other-run/**"])["messages"] == 0
    assert topic_filter(None) is None
    assert topic_filter(["rollout", "x/y"]) == ["dagcraft/*/sim/*/rollout", "x/y"]


def test_run_id_rewriting(bus_pair, recording) -> None:
    pub, sub, got = bus_pair
    path, written = recording
    old_run = Collector()
    sub.subscribe_raw(topics.everything(RUN), old_run)
    assert pub.wait_for_subscribers(topics.WORLD.key(RUN), WAIT_S)
    counts = replay(path, pub, speed=0, run_id="fresh-2")
    expected = [
        (k.replace(f"dagcraft/{RUN}/", "dagcraft/fresh-2/", 1), p, t) for k, t, p in written
    ]
    assert got.wait(len(written))
    time.sleep(0.1)
    assert got.triples() == expected
    assert len(old_run) == 0  # a live run under the old id hears nothing
    assert set(counts["keys"]) == {k for k, _, _ in expected}
    assert all(k.startswith("dagcraft/fresh-2/") for k in counts["keys"])
    # the recorded bytes are untouched (Header.run_id inside keeps the recorded id)
    assert pb.Frame.FromString(got.items[0][1]).header.run_id == RUN

    assert rewrite_run("dagcraft/a/sim/0/rollout", "b") == "dagcraft/b/sim/0/rollout"
    assert rewrite_run("dagcraft/a/world", None) == "dagcraft/a/world"
    assert rewrite_run("other/a/world", "b") == "other/a/world"
    with pytest.raises(ValueError, match="run id"):
        replay(path, pub, run_id="no/slashes")


def test_bad_arguments_and_unindexed_files(tmp_path: Path, bus_pair, recording) -> None:
    pub, _, _ = bus_pair
    path, _ = recording
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="speed"):
            replay(path, pub, speed=bad)
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="recover"):
        replay(torn, pub, speed=0)


# ---- the CLI --------------------------------------------------------------------------------------


def test_cli_replay_onto_a_router_prints_counts(bus_pair, recording, capsys) -> None:
    _, _, got = bus_pair
    path, written = recording
    ep = bus_pair.endpoint
    rc = cli_main(["replay", str(path), "--speed", "0", "--connect", ep, "--run-id", "cli-run"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["messages"] == len(written) and out["endpoint"] == ep
    assert got.wait(len(written))
    assert all(k.startswith("dagcraft/cli-run/") for k, _, _ in got.triples())

    rc = cli_main(["replay", str(path), "--speed", "0", "--connect", ep, "--topics", "stats"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["keys"] == {topics.STATS.key(RUN): sum(t.endswith("Stats") for _, t, _ in written)}


def test_cli_replay_without_connect_hints_that_nobody_listens(recording, capsys, caplog) -> None:
    path, written = recording
    with caplog.at_level(logging.WARNING, logger="dagcraft.replay"):
        assert cli_main(["replay", str(path), "--speed", "0"]) == 0
    assert json.loads(capsys.readouterr().out)["messages"] == len(written)
    assert "nobody hears the replay" in caplog.text and "--connect" in caplog.text
    assert cli_main(["replay", str(path.with_name("missing.mcap"))]) == 1


def test_run_replay_refuses_a_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        run_replay(tmp_path / "nope.mcap")


# ---- rendering ----------------------------------------------------------------------------------


def _frame_of(sim: CraftSim, env_offset: int = 0) -> pb.Frame:
    """The Frame the sim service publishes for env 0 of a shard (services/sim/service.py)."""
    spec = sim.spec
    return pb.Frame(
        env_id=env_offset,
        step=int(sim.t[0]),
        agent_x=sim.x[0].tolist(),
        agent_y=sim.y[0].tolist(),
        agent_hp=[int(h) for h in sim.hp[0]],
        enemy_x=[int(sim.ex[0])],
        enemy_y=[int(sim.ey[0])],
        enemy_hp=[int(sim.ehp[0])],
        enemy_alive=[bool(sim.ehp[0] > 0)],
        inventory=[int(sim.bits[0]) >> i & 1 for i in range(len(spec.items))],
        options=sim.options[0].tolist(),
    )


def _world_msg(spec) -> pb.WorldSpec:
    return pb.WorldSpec(name=spec.name, source_yaml=spec.source_yaml, sha256=spec.sha256)


@pytest.fixture(scope="module")
def stepped():
    """A 1-env sim stepped 24 times with random actions: its frames and the states drawn."""
    from dagcraft.render import Renderer

    spec = load_world(None)
    sim = CraftSim(spec, 1, obs_mode="hrl")
    sim.reset(3)
    rng = np.random.default_rng(3)
    renderer = Renderer(spec, cell=8)
    frames, images = [], []
    for i in range(24):
        sim.options[0] = [(i // 10 + a) % len(spec.options) for a in range(spec.n_agents)]
        sim.bits[0] |= 1 << (i // 8)  # the inventory grows: the panel changes
        frames.append(_frame_of(sim))
        images.append(renderer.draw(sim, 0))
        sim.step(rng.integers(0, N_ACTIONS, size=(1, spec.n_agents)))
    return spec, frames, images


def _record_frames(path: Path, spec, frames, *, other_env: bool = False) -> None:
    with McapRecorder(path, background_flush=False) as rec:
        w = _world_msg(spec)
        rec.write(topics.WORLD.key(RUN), w.DESCRIPTOR.full_name, w.SerializeToString(), T0)
        for i, f in enumerate(frames):
            t = T0 + (i + 1) * 1_000_000
            rec.write(
                topics.FRAME.key(RUN, worker=0), "dagcraft.v1.Frame", f.SerializeToString(), t
            )
            if other_env:  # worker 1's env 8, interleaved
                g = pb.Frame()
                g.CopyFrom(f)
                g.env_id = 8
                rec.write(
                    topics.FRAME.key(RUN, worker=1), "dagcraft.v1.Frame", g.SerializeToString(), t
                )


def test_render_frames_writes_one_gif_frame_per_frame_message(tmp_path: Path, stepped) -> None:
    spec, frames, _ = stepped
    path = tmp_path / "frames.mcap"
    _record_frames(path, spec, frames, other_env=True)
    n_frames = sum(
        1
        for r in read_messages(path)
        if r.message_type == "dagcraft.v1.Frame" and r.key.endswith("0/frame")
    )
    out = tmp_path / "out" / "replay.gif"
    result = render_frames(path, out, env_id=0)
    assert result == {
        "path": str(out),
        "frames": n_frames,
        "skipped": 0,
        "env_id": 0,
        "world": spec.name,
    }
    with Image.open(out) as im:
        assert im.n_frames == n_frames == 24
    # env_id=None: the env of the first frame; max_frames caps the count
    result = render_frames(path, tmp_path / "capped.gif", max_frames=7)
    assert result["env_id"] == 0 and result["frames"] == 7
    with Image.open(tmp_path / "capped.gif") as im:
        assert im.n_frames == 7
    assert render_frames(path, tmp_path / "w1.gif", env_id=8)["frames"] == 24


def test_render_frames_rebuilds_the_simulated_state(tmp_path: Path, stepped, monkeypatch) -> None:
    """Each drawn frame is pixel-identical to drawing the sim state it was taken from."""
    from dagcraft import render

    spec, frames, images = stepped
    path = tmp_path / "frames.mcap"
    _record_frames(path, spec, frames)
    captured: list[np.ndarray] = []
    real = render.write_gif

    def spy(imgs, p, fps=15):
        captured.extend(imgs)
        return real(imgs, p, fps=fps)

    monkeypatch.setattr(render, "write_gif", spy)
    render_frames(path, tmp_path / "x.gif")
    assert len(captured) == len(images)
    for i, (got, want) in enumerate(zip(captured, images, strict=True)):
        assert np.array_equal(got, want), f"frame {i} differs"


def test_render_frames_without_world_or_frames(tmp_path: Path, stepped) -> None:
    spec, frames, _ = stepped
    path = tmp_path / "no-world.mcap"
    with McapRecorder(path, background_flush=False) as rec:
        for i, f in enumerate(frames[:5]):
            rec.write(
                topics.FRAME.key(RUN, worker=0), "dagcraft.v1.Frame", f.SerializeToString(), T0 + i
            )
        bad = pb.Frame(env_id=0, agent_x=[1], agent_y=[1], agent_hp=[1])  # wrong agent count
        rec.write(
            topics.FRAME.key(RUN, worker=0), "dagcraft.v1.Frame", bad.SerializeToString(), T0 + 9
        )
    result = render_frames(path, tmp_path / "d.gif")  # the default world
    assert result["frames"] == 5 and result["skipped"] == 1 and result["world"] == spec.name

    empty = tmp_path / "empty.mcap"
    _record(empty, n=14)  # frames of envs 0 and 8 only
    with pytest.raises(ValueError, match="no usable"):
        render_frames(empty, tmp_path / "e.gif", env_id=5)
    with pytest.raises(ValueError, match="max_frames"):
        render_frames(empty, tmp_path / "e.gif", max_frames=0)


def test_cli_render(tmp_path: Path, stepped, capsys) -> None:
    spec, frames, _ = stepped
    path = tmp_path / "frames.mcap"
    _record_frames(path, spec, frames)
    out = tmp_path / "cli.gif"
    assert cli_main(["replay", str(path), "--render", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 24
    with Image.open(out) as im:
        assert im.n_frames == 24


def test_recorded_message_type_is_what_replay_reads(recording) -> None:
    path, written = recording
    recs = list(read_messages(path))
    assert all(isinstance(r, RecordedMessage) for r in recs)
    assert [(r.key, r.message_type, r.payload) for r in recs] == written
