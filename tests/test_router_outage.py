"""A router outage: what is published while no router is up is gone (Zenoh drops it, whatever
the QoS). The run must go on when the router comes back, and say what it lost.

- a rollout lost on the way: the learner, waiting, republishes its policy naming the workers
  whose rollout it lacks; such a sim, itself waiting for a newer policy, sends a new rollout
  (drivers on a lossy local transport, threads, as the services run them);
- a sim that is not named, or that is still collecting, does not resend (no surplus shards);
- the monitor writes each outage into the recording (an MCAP metadata record) and the services
  give up, non-zero and saying why, when the router stays away past ``--router-grace-s``
  (real Zenoh, a `dagcraft router` process killed and started again, 127.0.0.1 only).
"""

from __future__ import annotations

import dataclasses
import itertools
import threading
import time

import torch

from dagcraft import topics
from dagcraft.config import load_config
from dagcraft.contracts import PolicyUpdate
from dagcraft.transport import LocalTransport
from dagcraft.wiring import connect
from dagcraft.world import load_world
from services.commander.driver import CommanderDriver
from services.learner.driver import LearnerDriver
from services.sim.driver import SimDriver


class LossyTransport(LocalTransport):
    """Drops the rollouts numbered in ``drop`` (1-based), as a router outage would."""

    def __init__(self, *a, drop: set[int], **k):
        super().__init__(*a, **k)
        self.drop, self.rollouts, self.dropped = drop, 0, 0

    def publish(self, topic, data, sender: str = "", **parts) -> None:
        if topic is topics.ROLLOUT:
            self.rollouts += 1
            if self.rollouts in self.drop:
                self.dropped += 1
                return
        super().publish(topic, data, sender=sender, **parts)


def _small_cfg(tmp_path):
    cfg = load_config("configs/hrl_oracle.yaml")
    return dataclasses.replace(cfg, num_envs=16, num_steps=16, run_dir=str(tmp_path),
                               total_steps=10**9)  # fmt: skip


def test_a_lost_rollout_is_sent_again_and_training_goes_on(tmp_path) -> None:
    torch.set_num_threads(1)
    cfg = _small_cfg(tmp_path)
    spec = load_world(cfg.world)
    # with policy lag 1 one lost rollout only uses up the lag's headroom; the second would
    # leave the sim and the learner waiting for each other for ever
    out = LossyTransport(spec, "outage", drop={3, 6})
    sim = SimDriver(spec, cfg, out, max_policy_lag=1)
    commander = CommanderDriver(spec, cfg, out, inline=True)
    learner = LearnerDriver(spec, cfg, out, run_dir=tmp_path, republish_s=0.2)
    connect(out, sims=[sim], learner=learner, commander=commander)
    learner.start()
    stop = threading.Event()
    errors: list[BaseException] = []

    def guard(fn):
        def run():
            try:
                fn()
            except BaseException as exc:
                errors.append(exc)
                stop.set()

        return run

    @guard
    def sim_loop():
        while not stop.is_set():
            if sim.wait_ready(stop, 0.1):
                sim.step()

    @guard
    def learner_loop():
        while not stop.is_set() and learner.learner.version < 8:
            learner.step(stop)

    threads = [threading.Thread(target=sim_loop, daemon=True),
               threading.Thread(target=learner_loop, daemon=True)]  # fmt: skip
    for t in threads:
        t.start()
    threads[1].join(60.0)
    stop.set()
    threads[0].join(10.0)
    learner.finish()
    assert not errors, errors
    assert out.dropped == 2
    assert learner.learner.version >= 8, f"training stalled at update {learner.learner.version}"
    assert sim.lost >= 1 and sim.counters["rollouts_lost"] == sim.lost
    assert max(len(q) for q in learner.inbox.values()) <= 2  # no surplus shards piled up


def _sim_waiting_for_a_newer_policy(tmp_path) -> SimDriver:
    cfg = _small_cfg(tmp_path)
    spec = load_world(cfg.world)
    sim = SimDriver(spec, cfg, LocalTransport(spec), max_policy_lag=1)
    sd = {k: v.clone() for k, v in sim.worker.actor.state_dict().items()}
    sim.on_policy(PolicyUpdate(0, sd, incarnation=5))
    sim.base, sim.sent = 0, 2  # two rollouts out with policy 0: waits for policy 1
    assert not sim.ready()
    return sim


def test_a_sim_resends_only_when_named_and_waiting(tmp_path) -> None:
    sim = _sim_waiting_for_a_newer_policy(tmp_path)
    sd = {k: v.clone() for k, v in sim.worker.actor.state_dict().items()}
    sim.on_policy(PolicyUpdate(0, sd, incarnation=5, waiting_for=(1,)))  # another worker's
    assert sim.lost == 0 and not sim.ready()
    sim.on_policy(PolicyUpdate(0, sd, incarnation=5))  # a plain republish
    assert sim.lost == 0 and not sim.ready()
    sim.on_policy(PolicyUpdate(0, sd, incarnation=5, waiting_for=(0, 1)))
    assert sim.lost == 1 and sim.ready()
    # a sim that is within its lag (collecting) keeps counting: its rollout is on the way
    sim.on_policy(PolicyUpdate(0, sd, incarnation=5, waiting_for=(0,)))
    assert sim.lost == 1


def test_waiting_for_crosses_the_codec() -> None:
    from dagcraft import codec

    spec = load_world()
    upd = PolicyUpdate(3, {"w": torch.zeros(2)}, incarnation=9, waiting_for=(0, 2))
    (msg,) = codec.encode(topics.POLICY, upd, spec, run_id="r", sender="learner")
    back = codec.decode(topics.POLICY, type(msg).FromString(msg.SerializeToString()), spec)
    assert back.waiting_for == (0, 2) and back.version == 3 and back.incarnation == 9


# ---- real Zenoh: a router process killed and started again ---------------------------------


def _wait(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


def _start_ticker(pub, key: str, run_id: str, stop: threading.Event) -> threading.Thread:
    """A thread publishing a heartbeat on ``key`` every 50 ms until ``stop`` (or the bus closes)."""
    from dagcraft.codec import header
    from dagcraft.proto import pb

    def tick():
        while not stop.wait(0.05):
            try:
                pub.publish(key, pb.Heartbeat(header=header(run_id, "ticker"), service="t"))
            except Exception:  # the bus closing at the end
                return

    thread = threading.Thread(target=tick, daemon=True)
    thread.start()
    return thread


def test_an_outage_is_a_noted_gap_and_a_router_that_stays_away_ends_the_service(tmp_path):
    from dagcraft.bus import Bus, free_port
    from dagcraft.chaos import RouterProcess
    from dagcraft.service import ROUTER_GONE, Service, ServiceConfig, run_service
    from dagcraft.services.monitor.recorder import info, read_messages
    from services.monitor.service import MonitorService

    router = RouterProcess(free_port())  # the chaos benchmark's: killed, started again
    router.start()
    cfg = ServiceConfig(connect=router.endpoint, run_id="outage", run_dir=str(tmp_path),
                        heartbeat_s=0.2, metrics_port=-1, dashboard_port=-1,
                        router_grace_s=30.0)  # fmt: skip
    stop = threading.Event()
    result: dict = {}
    mon = threading.Thread(target=lambda: result.setdefault(
        "monitor", run_service("monitor", cfg, MonitorService, stop, obeys_broadcast_stop=False)),
        daemon=True)  # fmt: skip
    pub_stop = threading.Event()
    try:
        mon.start()
        pub = Bus.connect(router.endpoint, name="ticker", timeout_s=5)
        key = topics.HEARTBEAT.key("outage", service="ticker")

        ticker = _start_ticker(pub, key, "outage", pub_stop)
        time.sleep(1.0)
        router.kill()
        t_kill = time.monotonic()
        time.sleep(2.0)
        router.start()
        t_back = time.monotonic()
        # the ticker's messages reach the recording again (Zenoh re-declared the subscriber)
        assert _wait(lambda: pub.routers() > 0, 15.0), "the ticker never reconnected"
        time.sleep(1.5)
        pub_stop.set()
        ticker.join(2.0)
        pub.close()
    finally:
        stop.set()
        mon.join(20.0)
        pub_stop.set()
    assert result.get("monitor") == 0
    (segment,) = sorted(tmp_path.glob("segment-*.mcap"))
    summary = info(segment)
    assert summary["indexed"]
    (outage,) = summary["outages"]
    noted = float(outage["seconds"])
    assert 1.5 <= noted <= (t_back - t_kill) + 6.0, (noted, t_back - t_kill)
    assert "no Zenoh router" in outage["reason"]
    # the recording's largest silence is that outage, no longer
    stamps = [m.log_time_ns for m in read_messages(segment, [key])]
    assert len(stamps) > 20
    gaps = [(b - a) / 1e9 for a, b in itertools.pairwise(stamps)]
    assert max(gaps) <= noted + 1.0, (max(gaps), noted)
    assert max(gaps) >= 1.5  # the kill did make a gap

    # a router that never comes back: the service gives up after router_grace_s, exit 3
    class Idle(Service):
        def __init__(self, c, ctx):
            self.ctx = ctx

        def run(self):
            self.ctx.stop.wait()

    short = dataclasses.replace(cfg, router_grace_s=1.0)
    done: dict = {}
    th = threading.Thread(target=lambda: done.setdefault(
        "rc", run_service("sim-0", short, Idle, threading.Event())), daemon=True)  # fmt: skip
    th.start()
    time.sleep(0.8)
    router.kill()
    th.join(15.0)
    router.stop()
    assert done.get("rc") == ROUTER_GONE


def test_a_router_that_restarts_between_two_heartbeats_is_still_an_outage(tmp_path) -> None:
    """Polling the router count once a heartbeat misses a router that is killed and back
    before the next poll; the bus's link events do not: the outage handlers (the monitor's
    recording-gap note) get the span Zenoh saw the link closed."""
    from dagcraft.bus import Bus, free_port
    from dagcraft.chaos import RouterProcess
    from dagcraft.service import ServiceConfig, ServiceContext

    router = RouterProcess(free_port())
    router.start()
    cfg = ServiceConfig(connect=router.endpoint, run_id="blip", run_dir=str(tmp_path),
                        metrics_port=-1, router_grace_s=30.0)  # fmt: skip
    bus = Bus.connect(router.endpoint, name="blip", timeout_s=5)
    spans: list[tuple[int, int]] = []
    try:
        ctx = ServiceContext("blip", cfg, bus=bus)  # no heartbeat thread: checked by hand
        ctx.outage_handlers.append(lambda start, end: spans.append((start, end)))
        ctx.check_router()
        assert spans == [] and ctx.outage is None
        t_kill = time.time_ns()
        router.kill()
        router.start()
        assert _wait(lambda: bus.routers() > 0, 15.0), "the bus never reconnected"
        t_back = time.time_ns()
        assert ctx.outage is None  # nothing polled during the outage
        ctx.check_router()
        assert len(spans) == 1, spans
        start, end = spans[0]
        assert t_kill - 10**8 <= start < end <= t_back + 10**8, (start, end, t_kill, t_back)
        assert ctx.counters.get("router_outages") == 1
        ctx.check_router()  # the same outage is not noted twice
        assert len(spans) == 1
        ctx.close()
    finally:
        bus.close()
        router.stop()


def test_in_peer_mode_an_outage_is_noted_and_the_linked_services_go_on_recording(tmp_path):
    """Peer mode (``--bus-mode peer``): the router only introduces the services, so once the
    monitor and a publisher are linked, a router outage stops nothing between them. The
    outage is still noted, saying so (not "not recorded"), and the recording has no gap."""
    from dagcraft.bus import Bus, free_port
    from dagcraft.chaos import RouterProcess
    from dagcraft.service import ServiceConfig, run_service
    from dagcraft.services.monitor.recorder import info, read_messages
    from services.monitor.service import PEER_OUTAGE, MonitorService

    router = RouterProcess(free_port())
    router.start()
    cfg = ServiceConfig(connect=router.endpoint, run_id="peerout", run_dir=str(tmp_path),
                        heartbeat_s=0.2, metrics_port=-1, dashboard_port=-1,
                        router_grace_s=30.0, bus_mode="peer")  # fmt: skip
    stop, pub_stop = threading.Event(), threading.Event()
    result: dict = {}
    mon = threading.Thread(target=lambda: result.setdefault(
        "monitor", run_service("monitor", cfg, MonitorService, stop, obeys_broadcast_stop=False)),
        daemon=True)  # fmt: skip
    key = topics.HEARTBEAT.key("peerout", service="ticker")
    try:
        mon.start()
        pub = Bus.connect(router.endpoint, mode="peer", name="ticker", timeout_s=5)
        # the monitor's bus and the ticker's link directly (introduced by the router)
        assert _wait(lambda: pub.peers() >= 1, 15.0), "the router never introduced the peers"

        ticker = _start_ticker(pub, key, "peerout", pub_stop)
        time.sleep(1.0)
        router.kill()
        t_kill = time.monotonic()
        time.sleep(2.0)
        assert pub.peers() >= 1  # the direct link outlived the router
        router.start()
        assert _wait(lambda: pub.routers() > 0, 15.0), "the ticker never reconnected"
        time.sleep(1.0)
        pub_stop.set()
        ticker.join(2.0)
        pub.close()
    finally:
        stop.set()
        mon.join(20.0)
        pub_stop.set()
        router.stop()
    assert result.get("monitor") == 0
    (segment,) = sorted(tmp_path.glob("segment-*.mcap"))
    (outage,) = info(segment)["outages"]
    assert outage["reason"] == PEER_OUTAGE and outage["bus_mode"] == "peer"
    assert 1.5 <= float(outage["seconds"]) <= time.monotonic() - t_kill
    stamps = [m.log_time_ns for m in read_messages(segment, [key])]
    assert len(stamps) > 40
    gaps = [(b - a) / 1e9 for a, b in itertools.pairwise(stamps)]
    assert max(gaps) < 1.0, max(gaps)  # no gap where the router was down
