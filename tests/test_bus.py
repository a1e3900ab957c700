"""The Zenoh message bus (dagcraft.bus), on loopback only.

One in-process router on ``tcp/127.0.0.1:<free port>`` per module, fresh client buses per test.
Every wait is bounded (``wait_for`` with a timeout); the whole module runs in a few seconds.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from dagcraft import topics
from dagcraft.bus import (
    Bus,
    BusClosedError,
    Router,
    check_endpoint,
    config_json,
    endpoint,
    free_port,
    qos_for,
    wait_for,
    zenoh_config,
)
from dagcraft.proto import MESSAGE_TYPES, pack_array, pb

ROOT = Path(__file__).resolve().parent.parent
RUN = "run1"
WAIT_S = 5.0  # upper bound of every wait; the happy path takes milliseconds


class Collector:
    """A thread-safe subscriber callback that keeps what it receives."""

    def __init__(self) -> None:
        self.items: list[tuple] = []
        self._lock = threading.Lock()

    def __call__(self, key: str, *args: object) -> None:
        with self._lock:
            self.items.append((key, *args))

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)

    def wait(self, n: int, timeout_s: float = WAIT_S) -> bool:
        return wait_for(lambda: len(self) >= n, timeout_s)


def header(seq: int = 0) -> pb.Header:
    return pb.Header(run_id=RUN, sender="test/0", seq=seq, stamp_ns=time.time_ns())


@pytest.fixture(scope="module")
def router() -> Iterator[Router]:
    with Router() as r:
        yield r


@pytest.fixture
def pub(router: Router) -> Iterator[Bus]:
    with Bus.connect(router.endpoint, name="pub") as b:
        yield b


@pytest.fixture
def sub(router: Router) -> Iterator[Bus]:
    with Bus.connect(router.endpoint, name="sub") as b:
        yield b


def ready(bus: Bus, *keys: str) -> None:
    for key in keys:
        assert bus.wait_for_subscribers(key, WAIT_S), f"no subscriber matched {key}"


# --------------------------------------------------------------------------- delivery


def test_three_types_arrive_decoded_and_equal(pub: Bus, sub: Bus) -> None:
    world = pb.WorldSpec(header=header(1), name="bridge_v1", width=12, height=9, n_agents=2)
    world.items.extend(["wood", "stone"])
    world.display_names["wood"] = "Wood"
    rollout = pb.RolloutBatch(header=header(2), worker=3, policy_version=7, num_envs=4)
    rollout.arrays.append(pack_array("rewards", np.arange(8, dtype=np.float32).reshape(2, 4)))
    rollout.episodes.append(pb.EpisodeSummary(worker=3, env_id=1, episode_return=2.5))
    assignment = pb.OptionAssignment(
        header=header(3), env_ids=[0, 1], n_agents=2, options=[1, -1, 2, 0], reasoning="go"
    )
    sent = {
        topics.WORLD.key(RUN): world,
        topics.ROLLOUT.key(RUN, worker=3): rollout,
        topics.ASSIGNMENT.key(RUN, worker=3): assignment,
    }
    got = Collector()
    sub.subscribe(topics.everything(RUN), got)
    ready(pub, *sent)
    for key, msg in sent.items():
        assert pub.publish(key, msg) == msg.ByteSize()
    assert got.wait(3)
    received = dict(got.items)
    assert received.keys() == sent.keys()
    for key, msg in sent.items():
        assert type(received[key]) is type(msg)
        assert received[key] == msg
    assert not sub.rejected and sub.callback_errors == 0


def test_encoding_names_the_type_and_raw_subscription(pub: Bus, sub: Bus) -> None:
    key = topics.STATS.key(RUN)
    raw = Collector()
    sub.subscribe_raw(key, raw)
    ready(pub, key)
    msg = pb.TrainingStats(header=header(), update=4, entropy=1.25)
    before = time.time_ns()
    pub.publish(key, msg)
    # A publisher that set no encoding at all: the raw schema falls back to the topic's type.
    pub.session.put(key, msg.SerializeToString())
    assert raw.wait(2)
    (k1, payload, schema, stamp_ns), (k2, _, schema2, _) = raw.items
    assert k1 == k2 == key
    assert schema == "dagcraft.v1.TrainingStats" == schema2
    assert pb.TrainingStats.FromString(payload) == msg
    assert before - 1_000_000_000 < stamp_ns < time.time_ns() + 1_000_000_000

    # The sample's Zenoh encoding itself, seen through the plain session.
    encodings: list[str] = []
    s = sub.session.declare_subscriber(key, lambda sample: encodings.append(str(sample.encoding)))
    try:
        # The bus's own subscriber already matches, so publish until this one is reached too.
        assert wait_for(lambda: pub.publish(key, msg) and encodings, WAIT_S)
        assert encodings[0] == "application/protobuf;dagcraft.v1.TrainingStats"
    finally:
        s.undeclare()


def test_wildcard_subscriptions(pub: Bus, sub: Bus) -> None:
    rollouts, everything = Collector(), Collector()
    assert topics.ROLLOUT.subscription(RUN) == "dagcraft/run1/sim/*/rollout"
    sub.subscribe("dagcraft/run1/sim/*/rollout", rollouts)
    sub.subscribe("dagcraft/run1/**", everything)
    keys = [
        topics.ROLLOUT.key(RUN, worker=0),
        topics.ROLLOUT.key(RUN, worker=1),
        topics.INVENTORY.key(RUN, worker=0),
        topics.ROLLOUT.key("run2", worker=0),  # another run: matches neither
    ]
    ready(pub, *keys[:3])
    for i, key in enumerate(keys):
        t = topics.topic_of(key)
        assert t is not None
        pub.publish(key, MESSAGE_TYPES[t.message](header=header(i)))
    sentinel = topics.CONTROL.key(RUN)
    ready(pub, sentinel)
    pub.publish(sentinel, pb.Control(header=header(9)))
    assert everything.wait(4)
    assert rollouts.wait(2)
    time.sleep(0.05)
    assert sorted(k for k, _ in rollouts.items) == keys[:2]
    assert sorted(k for k, _ in everything.items) == sorted([*keys[:3], sentinel])


def test_20000_reliable_messages_arrive_in_order(pub: Bus, sub: Bus) -> None:
    n = 20_000
    key = topics.EPISODE.key(RUN, worker=5)
    assert qos_for(topics.EPISODE)["congestion_control"] == zenoh.CongestionControl.BLOCK
    seqs: list[int] = []
    sub.subscribe(key, lambda _k, m: seqs.append(m.header.seq))
    ready(pub, key)
    msg = pb.EpisodeSummary(header=header(), worker=5, env_id=2, length=10)
    t0 = time.perf_counter()
    total = 0
    for i in range(n):
        msg.header.seq = i
        total += pub.publish(key, msg)
    assert wait_for(lambda: len(seqs) >= n, 15.0), f"{len(seqs)} of {n} arrived"
    elapsed = time.perf_counter() - t0
    assert seqs == list(range(n))
    assert pub.stats()["published"][key] == {"messages": n, "bytes": total}
    assert sub.stats()["received"][key] == {"messages": n, "bytes": total}
    print(f"{n} messages in {elapsed:.2f} s ({n / elapsed:,.0f} msg/s)")


def test_peer_mode_buses_through_router(router: Router) -> None:
    with (
        Bus.connect(router.endpoint, mode="peer", name="peer-a") as a,
        Bus.connect(router.endpoint, mode="peer", name="peer-b") as b,
    ):
        got = Collector()
        key = topics.HEARTBEAT.key(RUN, service="sim")
        b.subscribe(topics.HEARTBEAT.subscription(RUN), got)
        ready(a, key)
        a.publish(key, pb.Heartbeat(header=header(), service="sim", pid=1))
        assert got.wait(1)
        assert got.items[0][1].service == "sim"


# --------------------------------------------------------------------------- rejection


def test_bad_samples_are_rejected_counted_and_logged_once(
    router: Router, pub: Bus, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="dagcraft.bus")
    with Bus.connect(router.endpoint, max_payload_bytes=1024, name="small") as sub:
        got = Collector()
        sub.subscribe(topics.everything(RUN), got)
        ep_key = topics.EPISODE.key(RUN, worker=1)
        ro_key = topics.ROLLOUT.key(RUN, worker=1)
        ready(pub, ep_key, ro_key)
        good = pb.EpisodeSummary(header=header(), worker=1, subtasks_reached=["collect_wood"])
        blob = good.SerializeToString()

        pub.publish_raw(ep_key, b"\xff\xff\xff\xff", "dagcraft.v1.EpisodeSummary")  # garbage
        pub.publish_raw(ep_key, b"\xff\xfe\xfd", "dagcraft.v1.EpisodeSummary")  # same key+reason
        pub.publish_raw(ep_key, blob[: len(blob) - 4], "dagcraft.v1.EpisodeSummary")  # truncated
        frame = pb.Frame(env_id=1, step=2, agent_x=[1, 2]).SerializeToString()
        pub.publish_raw(ro_key, frame, "dagcraft.v1.Frame")  # wrong type for the topic
        pub.publish_raw(ep_key, blob, "dagcraft.v1.NoSuchMessage")  # unknown type
        pub.session.put(ep_key, b"hello", encoding="text/plain")  # not protobuf
        big = pb.EpisodeSummary(header=header(), subtasks_reached=["x" * 2000])
        pub.publish(ep_key, big)  # over the subscriber's 1024 bytes
        expected = {
            "decode_error": 3,
            "wrong_type": 1,
            "unknown_type": 1,
            "encoding": 1,
            "oversized": 1,
        }
        assert wait_for(lambda: sub.rejected == expected, WAIT_S), sub.rejected
        assert len(got) == 0

        pub.publish(ep_key, good)  # the subscriber still works
        assert got.wait(1)
        assert got.items == [(ep_key, good)]
        stats = sub.stats()
        assert stats["received"][ep_key]["messages"] == 1
        assert stats["rejected_by_key"] == {ep_key: 6, ro_key: 1}

    logged = [(r.levelno, r.getMessage()) for r in caplog.records if r.name == "dagcraft.bus"]
    decode_logs = [m for _, m in logged if "decode_error" in m and ep_key in m]
    assert len(decode_logs) == 1, logged  # three decode errors on one key: logged once
    assert len(logged) == 5, logged  # one per (key, reason)
    assert all(level == logging.WARNING for level, _ in logged)


def test_raising_callback_is_counted_and_subscriber_survives(
    pub: Bus, sub: Bus, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.ERROR, logger="dagcraft.bus")
    key = topics.QUERY_LOG.key(RUN)
    seen: list[int] = []

    def callback(_key: str, msg: pb.CommanderQueryLog) -> None:
        if msg.header.seq < 3:
            raise RuntimeError(f"boom {msg.header.seq}")
        seen.append(msg.header.seq)

    sub.subscribe(key, callback)
    ready(pub, key)
    for i in range(5):
        pub.publish(key, pb.CommanderQueryLog(header=header(i)))
    assert wait_for(lambda: len(seen) == 2, WAIT_S)
    assert seen == [3, 4]
    assert sub.callback_errors == 3
    assert sub.stats()["callback_errors_by_key"] == {key: 3}
    assert not sub.rejected
    records = [r for r in caplog.records if r.name == "dagcraft.bus"]
    assert len(records) == 1 and "boom 0" in (records[0].exc_text or "")


def test_decode_false_delivers_validated_bytes(pub: Bus, sub: Bus) -> None:
    key = topics.WEIGHTS.key(RUN)
    got = Collector()
    sub.subscribe(key, got, decode=False)
    ready(pub, key)
    msg = pb.WeightVector(header=header(), subtasks=["a"], raw_logits=[0.5])
    pub.publish(key, msg)
    pub.publish_raw(key, b"\x00", "dagcraft.v1.Frame")  # wrong type: still rejected
    assert got.wait(1)
    assert wait_for(lambda: sub.rejected == {"wrong_type": 1}, WAIT_S)
    assert got.items == [(key, msg.SerializeToString())]


# --------------------------------------------------------------------------- publisher API


def test_publish_checks_type_key_and_size(router: Router, pub: Bus) -> None:
    with pytest.raises(TypeError, match=r"carries dagcraft\.v1\.RolloutBatch"):
        pub.publish(topics.ROLLOUT.key(RUN, worker=0), pb.Frame())
    with pytest.raises(TypeError):
        pub.publish(topics.ROLLOUT.key(RUN, worker=0), b"bytes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="wildcards"):
        pub.publish("dagcraft/run1/sim/*/rollout", pb.RolloutBatch())
    with pytest.raises(ValueError, match="invalid key"):
        pub.publish("dagcraft//x", pb.Frame())
    with pytest.raises(ValueError, match="bad message type"):
        pub.publish_raw(topics.FRAME.key(RUN, worker=0), b"", "")
    # A key of no topic may carry any message (reliable QoS).
    assert pub.publish("dagcraft/run1/scratch", pb.Frame(env_id=1)) == 2
    assert qos_for(None)["reliability"] == zenoh.Reliability.RELIABLE
    assert qos_for(topics.FRAME)["congestion_control"] == zenoh.CongestionControl.DROP
    assert qos_for(topics.CONTROL)["express"] is True
    with (
        Bus.connect(router.endpoint, max_payload_bytes=10) as small,
        pytest.raises(ValueError, match="max_payload_bytes"),
    ):
        small.publish(topics.FRAME.key(RUN, worker=0), pb.Frame(agent_x=list(range(20))))


def test_closed_bus_refuses_work(router: Router) -> None:
    bus = Bus.connect(router.endpoint)
    key = topics.FRAME.key(RUN, worker=0)
    bus.publish(key, pb.Frame())
    bus.subscribe(topics.everything(RUN), Collector())
    bus.close()
    bus.close()  # idempotent
    assert bus.closed and bus.session.is_closed()
    with pytest.raises(BusClosedError):
        bus.publish(key, pb.Frame())
    with pytest.raises(BusClosedError):
        bus.publish(topics.FRAME.key(RUN, worker=1), pb.Frame())
    with pytest.raises(BusClosedError):
        bus.subscribe(topics.everything(RUN), Collector())


def test_close_flushes_what_the_bus_published(router: Router, sub: Bus, monkeypatch) -> None:
    """Closing a session drops what still waits in its send queue (seen in CI: a replay of 200
    messages closed straight after the last put lost the last 64), so ``close`` first waits for
    the router to take everything in (``flush``). A fresh bus publishes a burst and closes at
    once, ten times: every message arrives. (The loss was 1 run in 60 on this host, so these
    rounds alone would seldom catch a regression; the spy below checks that close flushes.)"""
    got = Collector()
    sub.subscribe(topics.STATS.subscription(RUN), got)
    key = topics.STATS.key(RUN)
    for r in range(10):
        bus = Bus.connect(router.endpoint, name=f"burst-{r}")
        ready(bus, key)
        for i in range(200):
            bus.publish(key, pb.TrainingStats(header=header(i), update=r * 1000 + i))
        bus.close()
    assert got.wait(2000), f"{len(got)} of 2000 arrived"

    calls: list[str] = []
    real = Bus.flush
    monkeypatch.setattr(Bus, "flush", lambda self, *a, **k: calls.append(self.name) or real(self))
    quiet = Bus.connect(router.endpoint, name="quiet")
    quiet.close()  # published nothing: nothing to flush
    loud = Bus.connect(router.endpoint, name="loud")
    loud.publish(key, pb.TrainingStats(header=header(0)))
    assert loud.flush() is True  # the router answered
    loud.close()
    assert calls == ["loud", "loud"]
    assert loud.flush() is False  # closed


def _stalled_subscriber_run(
    router_extra: dict | None, settle_s: float, stall_s: float = 3.0
) -> tuple[int, int]:
    """A raw subscriber whose callback stalls ``stall_s`` at the 50th of a stream of reliable
    100 KB messages (200/s for 5 s); returns (published, received)."""
    got, stalled = [0], threading.Event()

    def slow(key: str, *_: object) -> None:
        got[0] += 1
        if got[0] == 50 and not stalled.is_set():
            stalled.set()
            time.sleep(stall_s)

    big = pb.PolicyWeights(tensors=[pack_array("w", np.zeros(25_000, np.float32))])
    key = topics.POLICY.key(RUN)
    with (
        Router(extra=router_extra) as r,
        Bus.connect(r.endpoint, name="slow") as sub,
        Bus.connect(r.endpoint, name="fast") as pub,
    ):
        sub.subscribe_raw(topics.everything(RUN), slow)
        ready(pub, key)
        n, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < 5.0:
            pub.publish(key, big)
            n += 1
            time.sleep(max(0.0, t0 + n / 200 - time.monotonic()))
        wait_for(lambda: got[0] >= n, settle_s)
        return n, got[0]


def test_a_stalled_subscriber_slows_the_publisher_and_loses_nothing() -> None:
    """Zenoh gives a link up when a BLOCK queue stays full ``wait_before_close`` (its default
    5 s; 1 s here, to see it quickly): what is sent meanwhile is lost. dagcraft's configs wait
    BLOCK_WAIT_S (30 s), so a stall of 3 s pauses the publisher and nothing is lost."""
    from dagcraft.bus import BLOCK_WAIT_S

    assert BLOCK_WAIT_S >= 10
    short = {"transport/link/tx/queue/congestion_control/block/wait_before_close": 1_000_000}
    # the control stalls 4.5 s, not 3: one `make test` (2026-12-21) lost nothing with a 3 s
    # stall, likely because socket buffers took in enough of it that the queue stayed full < 1 s
    sent, got = _stalled_subscriber_run(short, settle_s=3.0, stall_s=4.5)
    assert got < sent, "with a 1 s wait the router should have closed the stalled link"
    sent, got = _stalled_subscriber_run(None, settle_s=10.0)
    assert got == sent


def test_flush_without_a_router_returns_false_at_once() -> None:
    r = Router()
    bus = Bus.connect(r.endpoint, name="orphan")
    bus.publish(topics.STATS.key(RUN), pb.TrainingStats())
    r.close()
    assert wait_for(lambda: bus.routers() == 0, WAIT_S)
    t0 = time.monotonic()
    assert bus.flush(timeout_s=3.0) is False
    bus.close()
    assert time.monotonic() - t0 < 1.0


# --------------------------------------------------------------------------- configs


def test_config_keeps_to_loopback_without_multicast() -> None:
    ep = endpoint(7447)
    assert ep == "tcp/127.0.0.1:7447"
    for mode, kw in (
        ("client", {"connect": [ep]}),
        ("peer", {"connect": [ep], "listen": [7448], "gossip": True}),
        ("router", {"listen": [ep]}),
    ):
        cfg = zenoh_config(mode=mode, **kw)
        assert json.loads(cfg.get_json("mode")) == mode
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        gossip = json.loads(cfg.get_json("scouting/gossip"))
        assert gossip["enabled"] is bool(kw.get("gossip")) and gossip.get("multihop") in (
            False,
            None,
        )
        listen = json.loads(cfg.get_json("listen/endpoints"))
        connect = json.loads(cfg.get_json("connect/endpoints"))
        assert isinstance(listen, list), listen  # not Zenoh's per-mode default dict
        assert listen == [endpoint(7448)] if mode == "peer" else listen == kw.get("listen", [])
        assert connect == kw.get("connect", [])
        assert all(e.startswith("tcp/127.0.0.1:") for e in listen + connect)

    text = config_json(mode="router", listen=[ep])
    assert json.loads(text)["scouting"]["multicast"]["enabled"] is False
    # `extra` speaks Zenoh 1.10 key paths, but cannot break the network rule.
    cfg = zenoh_config(
        mode="client",
        connect=[ep],
        extra={"transport/link/tx/queue/congestion_control/block/wait_before_close": 1_000_000},
    )
    block = json.loads(cfg.get_json("transport/link/tx/queue/congestion_control/block"))
    assert block["wait_before_close"] == 1_000_000
    with pytest.raises(ValueError, match="multicast"):
        zenoh_config(connect=[ep], extra={"scouting/multicast/enabled": True})
    with pytest.raises(ValueError, match="multihop"):
        zenoh_config(connect=[ep], extra={"scouting/gossip": {"enabled": True}})
    with pytest.raises(ValueError, match="tcp/HOST:PORT"):
        zenoh_config(connect=[ep], extra={"listen/endpoints": ["udp/127.0.0.1:9"]})
    with pytest.raises(ValueError, match="Zenoh rejected"):
        zenoh_config(connect=[ep], extra={"no_such_key": 1})
    with pytest.raises(ValueError, match="router needs"):
        zenoh_config(mode="router")
    with pytest.raises(ValueError, match="client needs"):
        zenoh_config(mode="client")


@pytest.mark.parametrize(
    "bad",
    [
        "udp/127.0.0.1:7447",
        "quic/127.0.0.1:7447",
        "127.0.0.1:7447",
        "tcp/127.0.0.1",
        "tcp/127.0.0.1:0",
        "tcp/127.0.0.1:70000",
        "tcp/999.1.1.1:7447",
        "tcp//127.0.0.1:7447",
        "tcp/127.0.0.1:7447#iface=lo",
        "tcp/[zz::1]:7447",
        "",
    ],
)
def test_malformed_endpoint_raises(bad: str) -> None:
    with pytest.raises(ValueError, match="endpoint"):
        check_endpoint(bad)
    with pytest.raises(ValueError, match="endpoint"):
        zenoh_config(mode="client", connect=[bad])
    with pytest.raises(ValueError, match="endpoint"):
        Bus.connect(bad, timeout_s=0.1)


def test_other_tcp_hosts_are_allowed_but_not_with_gossip() -> None:
    for ep in ("tcp/0.0.0.0:7447", "tcp/zenohd:7447", "tcp/[::1]:7447", "tcp/localhost:7447"):
        assert check_endpoint(ep) == ep
    assert endpoint(7447, "::1") == "tcp/[::1]:7447"
    text = config_json(mode="router", listen=["tcp/0.0.0.0:7447"])  # e.g. zenohd in a container
    assert json.loads(text)["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    with pytest.raises(ValueError, match="loopback"):
        zenoh_config(mode="router", listen=["tcp/0.0.0.0:7447"], gossip=True)


def test_free_port_is_bindable() -> None:
    import socket

    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


# --------------------------------------------------------------------------- connecting


def test_connect_without_router_fails_within_timeout() -> None:
    port = free_port()
    for mode, timeout_s in (("client", 0.5), ("peer", 0.3)):
        t0 = time.monotonic()
        with pytest.raises(ConnectionError, match=f"127.0.0.1:{port}"):
            Bus.connect(endpoint(port), mode=mode, timeout_s=timeout_s)  # type: ignore[arg-type]
        assert time.monotonic() - t0 < timeout_s + 2.0


def test_client_waits_for_a_late_router() -> None:
    port = free_port()
    routers: list[Router] = []
    timer = threading.Timer(0.3, lambda: routers.append(Router(port)))
    timer.start()
    try:
        with Bus.connect(endpoint(port), timeout_s=WAIT_S) as bus:
            assert bus.session.info.routers_zid()
    finally:
        timer.join()
        for r in routers:
            r.close()


def test_router_on_busy_port_fails_clearly() -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ConnectionError, match="Address already in use"):
            Router(port)


def test_wait_for() -> None:
    assert wait_for(lambda: True, 0.0)
    t0 = time.monotonic()
    assert not wait_for(lambda: False, 0.05)
    assert 0.04 < time.monotonic() - t0 < 1.0


# --------------------------------------------------------------------------- shutdown


def test_process_exits_after_close() -> None:
    """A process with a router, two buses and live traffic exits promptly after closing."""
    script = textwrap.dedent(
        """
        import threading
        from dagcraft import topics
        from dagcraft.bus import Bus, Router, wait_for
        from dagcraft.proto import pb

        got = []
        with Router() as router:
            a = Bus.connect(router.endpoint)
            b = Bus.connect(router.endpoint)
            b.subscribe(topics.everything("r"), lambda k, m: got.append(m))
            b.subscribe_raw(topics.everything("r"), lambda *args: None)
            key = topics.FRAME.key("r", worker=0)
            assert a.wait_for_subscribers(key, 5)
            for i in range(1000):
                a.publish(key, pb.Frame(step=i))
            assert wait_for(lambda: len(got) > 0, 5)
            a.close()
            b.close()
        # zenoh-python runs each subscriber's callbacks on a Python thread of its own; closing
        # the buses ends them.
        assert wait_for(lambda: threading.active_count() == 1, 5), threading.enumerate()
        print("clean", len(got))
        """
    )
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-c", script],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("clean")
    assert time.monotonic() - t0 < 15


def test_close_while_another_thread_publishes(router: Router, monkeypatch) -> None:
    """zenoh-python's ``Publisher.undeclare()`` raises ``RuntimeError('Already borrowed')``
    while a ``put`` on another thread holds the publisher; ``Bus.close`` must swallow it (the
    race is reproduced here, not faked: undeclaring without the guard shows it), and the
    publishing thread gets a BusClosedError, never a RuntimeError."""
    import dagcraft.bus as busmod

    key = topics.FRAME.key(RUN, worker=0)

    def race(rounds: int) -> tuple[list[BaseException], list[BaseException]]:
        in_close, in_put = [], []
        for _ in range(rounds):
            bus = Bus.connect(router.endpoint)
            bus.publish(key, pb.Frame())

            def loop(bus: Bus = bus) -> None:
                while True:
                    try:
                        bus.publish(key, pb.Frame())
                    except BaseException as exc:  # what ended the loop is what the test checks
                        in_put.append(exc)
                        return

            t = threading.Thread(target=loop)
            t.start()
            time.sleep(0.002)
            try:
                bus.close()
            except RuntimeError as exc:
                in_close.append(exc)
                bus.session.close()
            t.join(5)
        return in_close, in_put

    in_close, in_put = race(20)
    assert in_close == [] and len(in_put) == 20
    assert all(type(e) is BusClosedError for e in in_put), in_put
    # without the guard of _undeclare the same race fails Bus.close (so the loop above met it)
    monkeypatch.setattr(busmod, "_undeclare", lambda entity, what: entity.undeclare())
    in_close, _ = race(20)
    assert in_close and all("Already borrowed" in str(e) for e in in_close)
