"""Bad input on every topic of a running stack, and the control token.

``test_bad_input_on_every_topic``: while a small in-process run trains (every service a thread
over real Zenoh sessions on 127.0.0.1), a vandal publishes on every topic of the run: garbage
bytes, truncated protobufs, a message of another type, a payload over the size limit, a
foreign encoding, and well-typed messages that fail validation. Each kind is sent several
times. Then:

* every subscriber's bus rejected each sample, by reason, and logged each (key, reason) once;
  the services counted the well-typed invalid ones (heartbeat counters) and logged them once;
* no service crashed, no callback raised, nobody stopped early: training went on to its
  budget, the policy versions and updates stayed in order, the commander kept answering.

The control token tests check that a Control without the run's token is refused and counted
(a STOP does not stop), the right one is obeyed, and the token appears in no log line and no
recorded message.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import logging
import threading
import time
from pathlib import Path

import pytest
import zenoh
from google.protobuf.message import DecodeError

from dagcraft import launch, topics
from dagcraft.bus import MAX_PAYLOAD_ENV, Bus, Router, wait_for
from dagcraft.proto import pb
from dagcraft.service import TOKEN_ENV, ServiceConfig, ServiceContext, send_control
from dagcraft.services.monitor.recorder import decode, read_messages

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
LIMIT = 1 << 20  # the services' payload limit in this test (DAGCRAFT_MAX_PAYLOAD_BYTES)
REPEAT = 3  # each bad sample is sent this many times: rejected 3 times, logged once
WAIT_S = 10.0


@pytest.fixture
def small_config(tmp_path: Path) -> Path:
    path = tmp_path / "small.yaml"
    path.write_text(SMALL)
    return path


def _quiet(cfg: ServiceConfig) -> ServiceConfig:
    """No metrics or dashboard servers for a hand-built context (when the config has them)."""
    names = {f.name for f in dataclasses.fields(ServiceConfig)}
    extra = {k: -1 for k in ("metrics_port", "dashboard_port") if k in names}
    return dataclasses.replace(cfg, **extra)


# Which service's bus subscribes to which topic (hrl mode, one sim worker). The monitor
# subscribes to everything raw; it rejects only oversized samples at the bus.
SUBSCRIBERS = {
    "rollout": ["learner"],
    "policy": ["sim-0"],
    "assignment": ["sim-0"],
    "inventory": ["commander"],
    "control": ["monitor", "commander", "learner", "sim-0"],
    "heartbeat": ["launcher"],
}


def _keys(run: str) -> dict[str, str]:
    """One concrete key per topic of the run."""
    parts = {"worker": 0, "service": "learner"}
    out = {}
    for t in topics.TOPICS:
        wanted = {k: v for k, v in parts.items() if "{" + k + "}" in t.pattern}
        out[t.name] = t.key(run, **wanted)
    return out


def _invalid_but_well_typed() -> dict[str, tuple[object, str]]:
    """Messages of the right type that the receiving service must refuse: topic -> (message,
    the service counter that counts it)."""
    return {
        "rollout": (pb.RolloutBatch(worker=0, num_envs=8, num_steps=NUM_STEPS), "rejected_rollouts"),
        "policy": (pb.PolicyWeights(version=10**9), "rejected_policy"),
        "assignment": (pb.OptionAssignment(env_ids=[0], request_ids=[1, 2], n_agents=2),
                       "rejected_assignment"),
        "inventory": (pb.InventoryReport(worker=0, n_agents=99, env_ids=[0]), "rejected_reports"),
        # a STOP from outside the run: no token
        "control": (pb.Control(command=pb.Control.COMMAND_STOP, reason="vandal"),
                    "control_refused"),
    }  # fmt: skip


def test_bad_input_on_every_topic(
    small_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog
) -> None:
    run_id, total = "vandal", BATCH * 10
    monkeypatch.setenv(MAX_PAYLOAD_ENV, str(LIMIT))
    routers: list[Router] = []
    rejected: collections.Counter = collections.Counter()
    callback_errors: list[tuple[str, str]] = []
    lock = threading.Lock()

    class SpyRouter(Router):  # run_in_process starts its own router: catch its endpoint
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            routers.append(self)

    real_reject, real_call = Bus._reject, Bus._call

    def spy_reject(self, key, reason, detail, *, exc_info=False):
        with lock:
            rejected[(self.name, key, reason)] += 1
        return real_reject(self, key, reason, detail, exc_info=exc_info)

    def spy_call(self, key, callback, *args):
        before = self.callback_errors
        real_call(self, key, callback, *args)
        if self.callback_errors != before:
            with lock:
                callback_errors.append((self.name, key))

    monkeypatch.setattr(launch, "Router", SpyRouter)
    monkeypatch.setattr(Bus, "_reject", spy_reject)
    monkeypatch.setattr(Bus, "_call", spy_call)
    caplog.set_level(logging.WARNING)
    cfg = ServiceConfig(config=str(small_config), run_id=run_id, run_dir=str(tmp_path),
                        total_steps=total, heartbeat_s=0.2)  # fmt: skip
    result: dict[str, object] = {}

    def go() -> None:
        try:
            result["run"] = launch.run_in_process(cfg, timeout_s=90)
        except BaseException as exc:
            result["error"] = exc

    keys = _keys(run_id)
    th = threading.Thread(target=go, name="run-in-process", daemon=True)
    th.start()
    try:
        assert wait_for(lambda: routers, WAIT_S), "no router started"
        with Bus.connect(routers[0].endpoint, name="vandal", max_payload_bytes=8 * LIMIT) as bus:
            samples: dict[str, bytes] = {}  # a real payload of every topic, to truncate
            stats: list[pb.TrainingStats] = []
            bus.subscribe_raw(
                topics.everything(run_id),
                lambda k, p, s, t: samples.setdefault(topics.topic_of(k).name, p),
            )
            bus.subscribe(keys["stats"], lambda k, m: stats.append(m))
            assert wait_for(lambda: len(stats) >= 1, 60.0), "training did not start"
            samples.setdefault("control", pb.Control(
                command=pb.Control.COMMAND_STOP, token="not-the-token", reason="x"
            ).SerializeToString())  # fmt: skip
            at_update = stats[-1].update
            for name, key in keys.items():
                topic = topics.topic_of(key)
                other = "dagcraft.v1.Heartbeat" if name != "heartbeat" else "dagcraft.v1.Frame"
                real = samples.get(name, b"")
                for _ in range(REPEAT):
                    bus.publish_raw(key, b"\xff\xff\xff\xff garbage", topic.message)
                    if len(real) > 4:
                        bus.publish_raw(key, real[: len(real) // 2], topic.message)  # truncated
                    bus.publish_raw(key, pb.Heartbeat(service="x").SerializeToString()
                                    if name != "heartbeat" else pb.Frame().SerializeToString(),
                                    other)  # fmt: skip
                    bus.publish_raw(key, b"\x00" * (LIMIT + 1), topic.message)  # oversized
                    bus.session.put(
                        key,
                        b"hello",
                        encoding="text/plain",  # foreign encoding
                        congestion_control=zenoh.CongestionControl.BLOCK,
                    )
            for name, (msg, _) in _invalid_but_well_typed().items():
                for _ in range(REPEAT):
                    bus.publish(keys[name], msg)
            vandal_done_ns = time.time_ns()
    finally:
        th.join(120)
    assert not th.is_alive()
    assert "error" not in result, result.get("error")
    run = result["run"]
    assert run.errors == {}, run.errors
    assert callback_errors == [], callback_errors  # no handler raised on any bad sample

    # ---- rejected at the subscribers' buses, by reason, each time; logged once per kind
    with lock:
        seen = dict(rejected)
    for name, services in SUBSCRIBERS.items():
        for service in services:
            for reason in ("decode_error", "wrong_type", "oversized", "encoding"):
                n = seen.get((service, keys[name], reason), 0)
                # best-effort topics (heartbeats) may drop a sample under load; none else may
                assert n >= (REPEAT if topics.topic_of(keys[name]).reliable else 1), (
                    service, name, reason, n)  # fmt: skip
    for name, key in keys.items():  # the monitor records everything but what is too big
        if topics.topic_of(key).reliable:
            assert seen.get(("monitor", key, "oversized"), 0) >= REPEAT, name
    bus_logs = collections.Counter(
        (r.args[0], r.args[1], r.args[2]) for r in caplog.records
        if r.name == "dagcraft.bus" and "rejected a sample" in r.getMessage()
    )  # fmt: skip
    assert bus_logs and set(bus_logs.values()) == {1}, bus_logs  # once per (bus, key, reason)
    assert set(bus_logs) == {k for k in seen}

    # ---- the services counted the well-typed invalid ones, and logged each kind once
    rec = []  # the recording keeps the garbage as it came: decode what decodes
    for r in read_messages(sorted(tmp_path.glob("segment-*.mcap"))[0]):
        with contextlib.suppress(DecodeError):
            rec.append((r, decode(r)))
    hbs = [m for r, m in rec if r.key.endswith("/heartbeat") and isinstance(m, pb.Heartbeat)]

    def counter(service: str, name: str) -> int:
        return max((h.counters.get(name, 0) for h in hbs if h.service == service), default=0)

    refused = {"learner": "rejected_rollouts", "sim-0": "rejected_policy"}
    assert counter("learner", refused["learner"]) == REPEAT
    assert counter("sim-0", "rejected_policy") == REPEAT
    assert counter("sim-0", "rejected_assignment") == REPEAT
    assert counter("commander", "rejected_reports") >= REPEAT
    for service in SUBSCRIBERS["control"]:  # the STOP without a token (+ a truncated one)
        assert counter(service, "control_refused") >= REPEAT, service
    for service in ("learner", "sim-0", "commander"):
        assert counter(service, "bus_rejected_decode_error") >= REPEAT, service
        assert counter(service, "bus_callback_errors") == 0, service
    messages = [r.getMessage() for r in caplog.records]
    assert sum("rejected rollout on" in m for m in messages) == 1
    assert sum("rejected policy weights" in m for m in messages) == 1
    assert sum("refused a Control" in m and "learner:" in m for m in messages) == 1

    # ---- nothing stopped early or went out of order: training reached its budget
    stats_msgs = [m for r, m in rec if r.key == keys["stats"]]
    assert stats_msgs[-1].env_steps >= total
    assert stats_msgs[-1].update > at_update
    assert [s.update for s in stats_msgs] == list(range(1, len(stats_msgs) + 1))
    assert [s.policy_version for s in stats_msgs] == [s.update for s in stats_msgs]
    versions = [m.version for r, m in rec if r.key == keys["policy"] and m.header.sender]
    assert versions == sorted(versions) and set(versions) == set(range(len(stats_msgs) + 1))
    # the commander kept answering after the vandal left
    late = [r for r, m in rec if r.key == keys["assignment"] and m.header.sender == "commander"
            and r.log_time_ns > vandal_done_ns]  # fmt: skip
    assert late, "no assignment after the bad input"


# ---- the control token ------------------------------------------------------------------------


def test_stop_needs_the_run_token_and_the_token_is_never_logged_or_recorded(
    small_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog
) -> None:
    from dagcraft.services.monitor.service import MonitorService

    token = "s3cret-token-" + "x" * 20
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    run_id = "token"
    cfg = _quiet(ServiceConfig(config=str(small_config), run_id=run_id, run_dir=str(tmp_path),
                               token=token, heartbeat_s=0.2))  # fmt: skip
    caplog.set_level(logging.DEBUG)
    with (
        Router() as router,
        Bus.connect(router.endpoint, name="sim-0") as sbus,
        Bus.connect(router.endpoint, name="monitor") as mbus,
        Bus.connect(router.endpoint, name="sender") as bus,
    ):
        mctx = ServiceContext("monitor", cfg, bus=mbus, obeys_broadcast_stop=False)
        monitor = MonitorService(cfg, mctx)
        ctx = ServiceContext("sim-0", cfg, bus=sbus)
        ctx.ready()
        key = topics.CONTROL.key(run_id)
        try:
            assert bus.wait_for_subscribers(key, WAIT_S)
            # no token, a wrong token, the right one with one character changed
            for bad in ("", "wrong", token[:-1] + "y"):
                send_control(bus, run_id, pb.Control.COMMAND_STOP, reason="bad", token=bad)
            assert wait_for(lambda: ctx.counters.get("control_refused", 0) == 3, WAIT_S)
            time.sleep(0.2)
            assert not ctx.stop.is_set()  # refused STOPs did not stop it
            # the right token (from the environment, as dagcraft up passes it) does
            monkeypatch.setenv(TOKEN_ENV, token)
            send_control(bus, run_id, pb.Control.COMMAND_STOP, reason="good")
            assert ctx.stop.wait(WAIT_S)
            assert ctx.counters["control_refused"] == 3
            assert wait_for(lambda: monitor.recorder.recorder.messages >= 4, WAIT_S)
        finally:
            ctx.close()
            monitor.close()
            mctx.close()
    # recorded, with every token blanked; nothing in the file holds the token's bytes
    segment = sorted(tmp_path.glob("segment-*.mcap"))[0]
    controls = [decode(r) for r in read_messages(segment) if r.key == key]
    assert [c.reason for c in controls] == ["bad", "bad", "bad", "good"]
    assert all(c.token == "" for c in controls)
    assert all(token.encode() not in r.payload for r in read_messages(segment))
    assert token.encode() not in segment.read_bytes()
    # and in no log line
    assert caplog.records and all(token not in r.getMessage() for r in caplog.records)
    assert any("refused a Control" in r.getMessage() for r in caplog.records)


def test_run_in_process_and_up_give_every_run_a_token(monkeypatch: pytest.MonkeyPatch) -> None:
    """No token configured: each run gets a fresh random one; a configured one is kept."""
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    a, b = launch.with_token(ServiceConfig()), launch.with_token(ServiceConfig())
    assert a.token and b.token and a.token != b.token and len(a.token) >= 24
    assert launch.with_token(ServiceConfig(token="mine")).token == "mine"
    monkeypatch.setenv(TOKEN_ENV, "from-env")
    assert launch.with_token(ServiceConfig()).token == "from-env"
    # the launcher never puts it on a command line
    cfg = launch.with_token(ServiceConfig())
    assert all("from-env" not in " ".join(m.args) for m in launch.members(cfg))


def test_an_unknown_bus_mode_is_a_clear_error_before_any_bus_opens(capsys) -> None:
    """``--bus-mode`` takes client or peer: anything else is an argparse error naming the
    choices (every service's flags and ``dagcraft up``'s), and a ServiceConfig built in code
    with another value is a ValueError when its bus would open."""
    from dagcraft.service import open_bus, parse_service_args

    assert parse_service_args("t", ["--bus-mode", "peer"]).bus_mode == "peer"
    with pytest.raises(SystemExit):
        parse_service_args("t", ["--bus-mode", "multicast"])
    assert "invalid choice: 'multicast'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="bus_mode must be 'client' or 'peer'"):
        open_bus(ServiceConfig(bus_mode="multicast"), "sim-0")
    # a service alone takes no 'auto' (only the launcher resolves it)
    with pytest.raises(SystemExit):
        parse_service_args("t", ["--bus-mode", "auto"])
    with pytest.raises(ValueError, match="bus_mode must be 'client' or 'peer'"):
        open_bus(ServiceConfig(bus_mode="auto"), "sim-0")


def test_the_launchers_auto_bus_mode_is_peer_on_this_host_only(tmp_path, monkeypatch) -> None:
    """``dagcraft up`` defaults to ``--bus-mode auto``: peer when its router is on this host
    (the embedded one, or --connect to a loopback endpoint), client for a router elsewhere or
    when a Zenoh config file decides; what the services get is the resolved mode."""
    from dagcraft.cli import build_parser
    from dagcraft.service import resolve_bus_mode

    monkeypatch.delenv("DAGCRAFT_ZENOH_CONFIG", raising=False)
    up = build_parser("up").parse_args(["up"])
    assert up.bus_mode == "auto"
    assert build_parser("up").parse_args(["up", "--bus-mode", "client"]).bus_mode == "client"
    auto = ServiceConfig(bus_mode="auto")
    assert resolve_bus_mode(auto).bus_mode == "peer"  # tcp/127.0.0.1:7447
    for ep in ("tcp/localhost:7447", "tcp/[::1]:7447"):
        assert resolve_bus_mode(dataclasses.replace(auto, connect=ep)).bus_mode == "peer"
    far = dataclasses.replace(auto, connect="tcp/10.1.2.3:7447")
    assert resolve_bus_mode(far).bus_mode == "client"
    filed = dataclasses.replace(auto, zenoh_config=str(tmp_path / "client-{service}.json5"))
    assert resolve_bus_mode(filed).bus_mode == "client"
    # an explicit mode is kept
    assert resolve_bus_mode(dataclasses.replace(far, bus_mode="peer")).bus_mode == "peer"
    assert resolve_bus_mode(ServiceConfig(bus_mode="client")).bus_mode == "client"
    # the launcher hands the resolved mode to every service on its command line
    from dagcraft import launch

    peer = resolve_bus_mode(auto)
    assert all("--bus-mode" in m.args and "peer" in m.args for m in launch.members(peer))
