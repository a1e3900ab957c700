"""The four services together over real Zenoh sessions on loopback (127.0.0.1, no scouting).

In process (``run_in_process``: every service a thread, with a fake commander backend) and as OS
processes (``dagcraft up``): training finishes, every inventory report is answered, the policy
advances, and the monitor's MCAP recording holds what was published; a SIGKILL-ed monitor leaves a
file that ``dagcraft mcap recover`` salvages; garbage on the bus is rejected and counted while
the run goes on. The configs are tiny (16 envs x 32 steps, a few updates); every wait is bounded.

Test-side hooks (the services expose neither): per-key publish counts come from wrapping
``Bus._put`` of every bus of the process, bus-level rejections from wrapping ``Bus._reject``, and
the embedded router of ``run_in_process`` from wrapping ``dagcraft.launch.Router``.
"""

from __future__ import annotations

import collections
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from procs import reap

from dagcraft import codec, launch, topics
from dagcraft.bus import Bus, Router, wait_for
from dagcraft.cli import main as cli_main
from dagcraft.contracts import Source
from dagcraft.proto import MESSAGE_TYPES, pb
from dagcraft.service import ServiceConfig
from dagcraft.services.commander.core import FakeBackend
from dagcraft.services.commander.oracle import OraclePlanner
from dagcraft.services.monitor.recorder import decode, info, read_messages
from dagcraft.world import load_world

NUM_ENVS, NUM_STEPS = 16, 32
BATCH = NUM_ENVS * NUM_STEPS
SMALL = f"""\
name: small
mode: hrl
num_envs: {NUM_ENVS}
num_steps: {NUM_STEPS}
log_every: 1
commander: {{backend: oracle}}
hrl: {{stale_steps: 20, cooldown: 5}}
"""
TOTAL = BATCH * 4  # 4-5 updates (paused steps do not count)
MAX_LAG = ServiceConfig.max_policy_lag
WAIT_S = 10.0


@pytest.fixture(scope="module")
def small_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("config") / "small.yaml"
    path.write_text(SMALL)
    return path


@pytest.fixture(scope="module")
def spec():
    return load_world(None)


# ---- reading a recording ------------------------------------------------------------------------


@dataclass
class Recording:
    """Every message of a run's MCAP file, decoded, grouped by topic kind (log-time order)."""

    path: Path
    by_topic: dict[str, list[tuple[str, object]]] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    undecodable: list[str] = field(default_factory=list)

    @classmethod
    def read(cls, path: Path, *, strict: bool = True) -> Recording:
        """Every key is a topic's and carries its type; every payload decodes (``strict``), or
        the keys of those that do not are listed in ``undecodable``."""
        rec = cls(path)
        for r in read_messages(path):
            topic = topics.topic_of(r.key)
            assert topic is not None, f"foreign key {r.key}"
            assert r.message_type == topic.message, (r.key, r.message_type)
            rec.counts[r.key] = rec.counts.get(r.key, 0) + 1
            try:
                msg = decode(r)
            except Exception:
                if strict:
                    raise
                rec.undecodable.append(r.key)
                continue
            rec.by_topic.setdefault(topic.name, []).append((r.key, msg))
        return rec

    def msgs(self, topic: topics.Topic) -> list:
        return [m for _, m in self.by_topic.get(topic.name, [])]

    def keys(self, topic: topics.Topic) -> set[str]:
        return {k for k, _ in self.by_topic.get(topic.name, [])}


def _segment(run_dir: Path) -> Path:
    segments = sorted(run_dir.glob("segment-*.mcap"))
    assert len(segments) == 1, segments
    return segments[0]


def _check_training(rec: Recording, spec, *, workers: int, total: int) -> None:
    """The learner's stats add up to the rollouts it consumed: one per worker per update, in
    order; env steps per update = num_envs * num_steps minus the paused steps of every shard."""
    stats = rec.msgs(topics.STATS)
    assert stats, "no TrainingStats recorded"
    updates = [s.update for s in stats]
    assert updates == list(range(1, len(stats) + 1))
    assert stats[-1].env_steps >= total > (stats[-2].env_steps if len(stats) > 1 else 0)
    rollouts: dict[int, list] = collections.defaultdict(list)
    for key, msg in rec.by_topic[topics.ROLLOUT.name]:
        assert key == topics.ROLLOUT.key(key.split("/")[1], worker=msg.worker)
        rollouts[msg.worker].append(codec.rollout_from_msg(msg, spec))
    assert sorted(rollouts) == list(range(workers))
    offsets = {w: {r.env_offset for r in rs} for w, rs in rollouts.items()}
    per = NUM_ENVS // workers
    assert offsets == {w: {w * per} for w in range(workers)}
    done = 0
    for i, s in enumerate(stats):
        shards = [rollouts[w][i] for w in range(workers)]  # the i-th rollout of every worker
        assert sum(r.num_envs for r in shards) == NUM_ENVS
        paused = sum(int((~r.masks).sum()) for r in shards)
        assert s.env_steps - done == BATCH - paused == sum(r.real_steps() for r in shards)
        assert s.policy_version == i + 1
        assert s.policy_lag <= MAX_LAG
        done = s.env_steps
    # the policy only moves forward: 0 (initial, maybe republished), then one per update
    versions = [p.version for p in rec.msgs(topics.POLICY)]
    assert versions == sorted(versions) and versions[0] == 0
    assert set(versions) == set(range(len(stats) + 1))


# ---- in process, fake commander -----------------------------------------------------------------


@dataclass
class FakeRun:
    run: launch.InProcessRun
    backend: FakeBackend
    published: collections.Counter
    run_dir: Path
    wall_s: float


@pytest.fixture(scope="module")
def fake_run(small_config: Path, spec, tmp_path_factory: pytest.TempPathFactory) -> FakeRun:
    """One in-process run with a scripted commander (the oracle's plan), publish counts kept."""
    planner = OraclePlanner(spec)
    backend = FakeBackend(spec, lambda s: tuple(int(o) for o in planner.table[s.bits]))
    published: collections.Counter = collections.Counter()
    lock = threading.Lock()
    real_put = Bus._put

    def counting_put(self, key, payload, message_type, topic):
        size = real_put(self, key, payload, message_type, topic)
        with lock:
            published[key] += 1
        return size

    run_dir = tmp_path_factory.mktemp("fake-run")
    cfg = ServiceConfig(config=str(small_config), run_id="fake", run_dir=str(run_dir),
                        total_steps=TOTAL, heartbeat_s=0.5)  # fmt: skip
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Bus, "_put", counting_put)
        t0 = time.monotonic()
        run = launch.run_in_process(cfg, timeout_s=60, commander_backend=backend)
        wall = time.monotonic() - t0
    return FakeRun(run, backend, published, run_dir, wall)


def test_in_process_run_with_a_fake_commander(fake_run: FakeRun, spec) -> None:
    run = fake_run.run
    assert run.errors == {}  # Bus.close swallows the undeclare race (tests/test_bus.py)
    assert not any(t.is_alive() for t in run.threads.values())
    assert fake_run.wall_s < 60
    seg = _segment(fake_run.run_dir)
    summary = info(seg)
    assert summary["indexed"] and summary["messages"] > 0
    rec = Recording.read(seg)
    _check_training(rec, spec, workers=1, total=TOTAL)
    updates = len(rec.msgs(topics.STATS))
    assert updates >= TOTAL // BATCH
    assert (fake_run.run_dir / "stats.jsonl").read_text().count("\n") == updates
    assert (fake_run.run_dir / "checkpoint.pt").is_file()

    # the fake backend was asked, and its answers (the oracle's plan) went out as assignments
    assert fake_run.backend.calls
    reports = {rid: r for r in rec.msgs(topics.INVENTORY) for rid in r.request_ids}
    answered: dict[int, tuple] = {}
    planner = OraclePlanner(spec)
    n_items, a = len(spec.items), spec.n_agents
    for asg in rec.msgs(topics.ASSIGNMENT):
        assert asg.reasoning == "fake" and set(asg.sources) == {Source.LLM}
        states = set()
        for j, rid in enumerate(asg.request_ids):
            rep = reports[rid]  # every assignment answers a recorded report
            k = list(rep.request_ids).index(rid)
            assert rep.env_ids[k] == asg.env_ids[j]
            bits = sum(c << i for i, c in enumerate(rep.inventory[k * n_items : (k + 1) * n_items]))
            assert tuple(asg.options[j * a : (j + 1) * a]) == tuple(planner.table[bits])
            assert rid not in answered  # answered once
            answered[rid] = tuple(asg.options[j * a : (j + 1) * a])
            states.add((bits, tuple(rep.options[k * a : (k + 1) * a]),
                        tuple(rep.triggers[k * a : (k + 1) * a])))  # fmt: skip
        # a slow (non-inline) backend's answers go out in parts, one per distinct state
        assert len(states) == 1
    assert answered
    # every report got its assignment (only those of the last moments, when the commander
    # stopped on the learner's STOP with reports still queued, may go unanswered)
    last_stats_ns = max(
        r.log_time_ns for r in read_messages(seg, [topics.STATS.subscription("fake")])
    )
    early = [
        rid
        for r in read_messages(seg, [topics.INVENTORY.subscription("fake")])
        if r.log_time_ns < last_stats_ns - 200_000_000
        for rid in decode(r).request_ids
    ]
    assert early and not set(early) - set(answered)
    # publishing side: one query log per assignment, one assignment per distinct state asked,
    # every report answered but the last ones (after the STOP the sim ends its rollout, at
    # most one report per step, while the commander is gone)
    pub = fake_run.published
    n_asg = pub[topics.ASSIGNMENT.key("fake", worker=0)]
    n_rep = pub[topics.INVENTORY.key("fake", worker=0)]
    assert n_asg == pub[topics.QUERY_LOG.key("fake")]
    assert 0 < n_rep <= n_asg + NUM_STEPS + 2
    assert len(fake_run.backend.calls) >= n_asg
    # rollouts: one per update, the sim at most max_policy_lag (+ the one in flight) ahead
    n_ro = pub[topics.ROLLOUT.key("fake", worker=0)]
    assert updates <= n_ro <= updates + MAX_LAG + 1
    assert pub[topics.FRAME.key("fake", worker=0)] == n_ro * NUM_STEPS
    assert pub[topics.WORLD.key("fake")] == 1 and pub[topics.CONTROL.key("fake")] == 1


def test_recording_holds_every_published_message(fake_run: FakeRun) -> None:
    seg = _segment(fake_run.run_dir)
    recorded = {t["key"]: t["count"] for t in info(seg)["topics"]}
    published = {k: n for k, n in fake_run.published.items() if k.startswith("dagcraft/fake/")}
    # the monitor's own goodbye (its STOPPING heartbeat) is published after its recording closed
    own = topics.HEARTBEAT.key("fake", service="monitor")
    assert published[own] - 1 <= recorded.pop(own) <= published.pop(own)
    assert recorded == published


# ---- bad input on a running bus -----------------------------------------------------------------


def test_bad_input_is_rejected_counted_and_the_run_goes_on(
    small_config: Path, spec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_id, total = "bad", BATCH * 10
    routers: list[Router] = []
    rejected: list[tuple[str, str, str]] = []
    lock = threading.Lock()

    class SpyRouter(Router):  # run_in_process always starts its own router: catch its endpoint
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            routers.append(self)

    real_reject = Bus._reject

    def spy_reject(self, key, reason, detail, *, exc_info=False):
        with lock:
            rejected.append((self.name, key, reason))
        return real_reject(self, key, reason, detail, exc_info=exc_info)

    monkeypatch.setattr(launch, "Router", SpyRouter)
    monkeypatch.setattr(Bus, "_reject", spy_reject)
    cfg = ServiceConfig(config=str(small_config), run_id=run_id, run_dir=str(tmp_path),
                        total_steps=total, heartbeat_s=0.2)  # fmt: skip
    result: dict[str, object] = {}

    def go() -> None:
        try:
            result["run"] = launch.run_in_process(cfg, timeout_s=60)
        except BaseException as exc:
            result["error"] = exc

    th = threading.Thread(target=go, name="run-in-process", daemon=True)
    th.start()
    try:
        assert wait_for(lambda: routers, WAIT_S), "no router started"
        with Bus.connect(routers[0].endpoint, name="vandal") as bus:
            stats: list[pb.TrainingStats] = []
            bus.subscribe(topics.STATS.key(run_id), lambda k, m: stats.append(m))
            assert wait_for(lambda: stats, 30.0), "training did not start"
            ro_key = topics.ROLLOUT.key(run_id, worker=0)
            inv_key = topics.INVENTORY.key(run_id, worker=0)
            for key, good in ((ro_key, "dagcraft.v1.RolloutBatch"),
                              (inv_key, "dagcraft.v1.InventoryReport")):  # fmt: skip
                bus.publish_raw(key, b"\xff\xff\xff\xff", good)  # garbage bytes
                bus.publish_raw(key, pb.Frame(env_id=1).SerializeToString(), "dagcraft.v1.Frame")
            bus.publish(ro_key, pb.RolloutBatch(worker=0))  # the right type, no arrays
            bus.publish(ro_key, pb.RolloutBatch(worker=5, num_envs=8, num_steps=32))
            bus.publish(inv_key, pb.InventoryReport(worker=0, n_agents=99, env_ids=[0]))
            sent_at_update = stats[-1].update
    finally:
        th.join(60)
    assert not th.is_alive()
    assert "error" not in result, result.get("error")
    run = result["run"]
    assert run.errors == {}  # Bus.close swallows the undeclare race (tests/test_bus.py)

    rec = Recording.read(_segment(tmp_path), strict=False)
    final = rec.msgs(topics.STATS)[-1]
    assert final.env_steps >= total and final.update > sent_at_update  # it went on
    # the subscribers' buses rejected the undecodable and mistyped samples
    with lock:
        seen = set(rejected)
    for name, key in (("learner", ro_key), ("commander", inv_key)):
        assert (name, key, "decode_error") in seen, (name, sorted(seen))
        assert (name, key, "wrong_type") in seen, (name, sorted(seen))

    # the services counted the well-typed but invalid ones (recorded heartbeat counters)
    def counter(service: str, name: str) -> int:
        hbs = [h for h in rec.msgs(topics.HEARTBEAT) if h.service == service]
        return max((h.counters.get(name, 0) for h in hbs), default=0)

    assert counter("learner", "rejected_rollouts") == 2
    assert counter("commander", "rejected_reports") == 1
    # the monitor refuses a sample whose type is not its key's topic type (the mistyped ones)
    assert counter("monitor", "rejected_wrong_type") == 2
    # the monitor records bytes as they came: the garbage is in the file, and is all that does
    # not decode; every real rollout does
    assert sorted(rec.undecodable) == sorted([inv_key, ro_key])
    real = [m for m in rec.msgs(topics.ROLLOUT) if m.num_steps == NUM_STEPS and m.worker == 0]
    assert len(real) >= len(rec.msgs(topics.STATS)) == final.update


def test_a_mistyped_first_sample_does_not_poison_a_key_of_the_recording(
    small_config: Path, tmp_path: Path
) -> None:
    from dagcraft.service import ServiceContext
    from dagcraft.services.monitor.service import MonitorService

    run_id = "poison"
    cfg = ServiceConfig(config=str(small_config), run_id=run_id, run_dir=str(tmp_path))
    ro_key = topics.ROLLOUT.key(run_id, worker=0)
    real = pb.RolloutBatch(worker=0, num_envs=1, num_steps=1)
    with (
        Router() as router,
        Bus.connect(router.endpoint, name="monitor") as mbus,
        Bus.connect(router.endpoint, name="vandal") as bus,
    ):
        ctx = ServiceContext("monitor", cfg, bus=mbus)
        svc = MonitorService(cfg, ctx)
        try:
            assert bus.wait_for_subscribers(ro_key, WAIT_S)
            bus.publish_raw(ro_key, pb.Frame(env_id=3).SerializeToString(), "dagcraft.v1.Frame")
            bus.publish(ro_key, real)
            recorder = svc.recorder.recorder
            assert wait_for(
                lambda: recorder.messages + ctx.counters.get("rejected_wrong_type", 0) >= 2, WAIT_S
            )
        finally:
            svc.close()
            ctx.close()
    recorded = [(r.key, r.message_type, r.payload) for r in read_messages(_segment(tmp_path))]
    assert (ro_key, "dagcraft.v1.RolloutBatch", real.SerializeToString()) in recorded
    assert all(t == "dagcraft.v1.RolloutBatch" for k, t, _ in recorded if k == ro_key)


# ---- dagcraft up: OS processes ----------------------------------------------------------------------

_UP_PID = re.compile(r"dagcraft\.launch: (\S+) is up \(pid (\d+)\)")
_ROUTER = re.compile(r"embedded Zenoh router on (tcp/127\.0\.0\.1:\d+)")


def _up_cmd(config: Path, run_dir: Path, total: int, workers: int, run_id: str) -> list[str]:
    return [sys.executable, "-m", "dagcraft.cli", "up", "--config", str(config),
            "--total-steps", str(total), "--run-dir", str(run_dir),
            "--sim-workers", str(workers), "--run-id", run_id]  # fmt: skip


@pytest.mark.parametrize(("workers", "bus"), [(1, "client"), (2, "client"), (2, "peer")])
def test_dagcraft_up_runs_every_service_as_a_process(
    small_config: Path, spec, tmp_path: Path, workers: int, bus: str
) -> None:
    """Every service as a process, the run to its end, every message recorded; with
    ``--bus-mode peer`` the services send to each other directly (the router introduces them)."""
    run_dir, run_id, total = tmp_path / "run", f"up{workers}{bus}", BATCH * 3
    proc = subprocess.Popen(
        [*_up_cmd(small_config, run_dir, total, workers, run_id), "--bus-mode", bus], cwd=tmp_path,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        out, _ = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        reap(proc, run_dir)
        out, _ = proc.communicate()  # what it printed, for the failure message
    finally:
        reap(proc, run_dir)
    assert proc.returncode == 0, out[-3000:]
    assert "Traceback (most recent call last)" not in out, out  # no service died, closing either
    names = ["monitor", "commander", "learner"] + [f"sim-{w}" for w in range(workers)]
    for name in names:  # each service's own log lines, prefixed by the launcher
        assert re.search(rf"^\[{name:>9}\] .*INFO", out, re.M), f"no log of {name}"
        assert f"{name} is up (pid" in out
    assert "training finished; stopping the other services" in out
    assert re.search(r"learner: training finished: \d+ env steps", out)

    seg = _segment(run_dir)
    summary = info(seg)
    assert summary["indexed"] and not summary["truncated"]
    rec = Recording.read(seg)  # every message decodes as its topic's type
    assert rec.keys(topics.ROLLOUT) == {
        topics.ROLLOUT.key(run_id, worker=w) for w in range(workers)
    }
    assert rec.keys(topics.FRAME) == {topics.FRAME.key(run_id, worker=w) for w in range(workers)}
    envs = {f.env_id for f in rec.msgs(topics.FRAME)}
    assert envs == {w * (NUM_ENVS // workers) for w in range(workers)}
    _check_training(rec, spec, workers=workers, total=total)
    assert summary["messages"] == sum(rec.counts.values())


def test_killed_monitor_leaves_a_recoverable_file(
    small_config: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir, run_id = tmp_path / "run", "crash"
    proc = subprocess.Popen(
        _up_cmd(small_config, run_dir, BATCH * 400, 1, run_id), cwd=tmp_path,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    lines: list[str] = []

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    text = lambda: "".join(lines)  # noqa: E731
    seg = run_dir / "segment-000.mcap"
    try:
        assert wait_for(lambda: "sim-0 is up (pid" in text(), 60.0, 0.05), text()[-3000:]
        pids = dict(_UP_PID.findall(text()))
        monitor_pid = int(pids["monitor"])
        up_at = time.monotonic()
        # the monitor's heartbeat names the same pid
        endpoint = _ROUTER.search(text()).group(1)
        with Bus.connect(endpoint, name="observer") as bus:
            hb: list[pb.Heartbeat] = []
            bus.subscribe(
                topics.HEARTBEAT.key(run_id, service="monitor"), lambda k, m: hb.append(m)
            )
            assert wait_for(lambda: hb, WAIT_S)
            assert hb[0].pid == monitor_pid
        # data on disk, and at least one flush (1 s) done
        assert wait_for(
            lambda: seg.exists() and seg.stat().st_size > 16_384 and time.monotonic() - up_at > 3,
            30.0,
            0.05,
        )
        assert "training finished" not in text()
        os.kill(monitor_pid, signal.SIGKILL)
        rc = proc.wait(30)  # the launcher sees the monitor die and stops the run
        reader.join(10)
    finally:
        reap(proc, run_dir)
    assert rc == 1, text()[-3000:]
    assert re.search(r"monitor exited unexpectedly \(exit code -9\)", text())

    assert cli_main(["mcap", "info", str(seg)]) == 0
    killed = json.loads(capsys.readouterr().out)
    assert killed["indexed"] is False and killed["truncated"] is True
    assert killed["messages"] > 0
    with pytest.raises(ValueError, match="recover"):
        next(read_messages(seg))

    out = tmp_path / "recovered.mcap"
    assert cli_main(["mcap", "recover", str(seg), "--out", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["out"] == str(out) and result["truncated"] is True
    assert result["messages"] == killed["messages"]
    recovered = info(out)
    assert recovered["indexed"] and recovered["messages"] == result["messages"]
    # a prefix-consistent subset: every key's messages are its first n (sequences 0..n-1),
    # each with a valid key and type, and each decodes
    sequences: dict[str, list[int]] = collections.defaultdict(list)
    for r in read_messages(out):
        topic = topics.topic_of(r.key)
        assert topic is not None and r.key.startswith(f"dagcraft/{run_id}/")
        assert r.message_type == topic.message and r.message_type in MESSAGE_TYPES
        decode(r)
        sequences[r.key].append(r.sequence)
    for key, seqs in sequences.items():
        assert sorted(seqs) == list(range(len(seqs))), key
    assert topics.ROLLOUT.key(run_id, worker=0) in sequences
    assert topics.WORLD.key(run_id) in sequences
