"""Prometheus metrics (dagcraft/metrics.py): derived from published messages, one registry per
service, a real HTTP /metrics, ports as configured; and a live in-process run's /metrics.

``live_run`` (a short in-process run of every service over real Zenoh on loopback, ended by a
STOP on the bus once the test has seen what it wants) is shared with the Prometheus, Grafana and
dashboard-browser tests (``from test_metrics import live_run``: pytest puts tests/ on sys.path).
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import threading
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import generate_latest
from prometheus_client.parser import text_string_to_metric_families

from dagcraft import launch, metrics, topics
from dagcraft.bus import Bus, Router, wait_for
from dagcraft.launch import members
from dagcraft.proto import pack_array, pb
from dagcraft.service import ServiceConfig, send_control

SMALL = """\
name: small
mode: hrl
num_envs: 16
num_steps: 32
log_every: 1
commander: {backend: oracle}
hrl: {stale_steps: 20, cooldown: 5}
"""
SERVICES = ("monitor", "commander", "learner", "sim-0")


def samples(text: str) -> dict[tuple[str, tuple], float]:
    """``{(sample name, sorted labels): value}`` of an exposition."""
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def scrape(url: str) -> str:
    with urllib.request.urlopen(url, timeout=5) as resp:
        return resp.read().decode()


# ---- a live in-process run -------------------------------------------------------------------------


@dataclass
class LiveRun:
    cfg: ServiceConfig
    endpoint: str  # the run's Zenoh router
    metrics: dict[str, str] = field(default_factory=dict)  # service -> /metrics URL
    result: dict[str, object] = field(default_factory=dict)

    def wait_for_stats(self, updates: int, timeout_s: float = 40.0) -> list[pb.TrainingStats]:
        """Block until the learner has published ``updates`` TrainingStats (bounded)."""
        got: list[pb.TrainingStats] = []
        with Bus.connect(self.endpoint, name="watcher") as bus:
            bus.subscribe(topics.STATS.key(self.cfg.run_id), lambda k, m: got.append(m))
            assert wait_for(lambda: len(got) >= updates or "error" in self.result, timeout_s), (
                f"only {len(got)} updates in {timeout_s}s"
            )
        assert "error" not in self.result, self.result.get("error")
        return got


@contextlib.contextmanager
def live_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, *, run_id: str = "live",
             **cfg_fields) -> Iterator[LiveRun]:  # fmt: skip
    """Every service as a thread (free metrics ports), running until the test is done with it:
    then a STOP on the bus ends it (all waits bounded)."""
    routers: list[Router] = []

    class SpyRouter(Router):  # run_in_process always starts its own router: catch its endpoint
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            routers.append(self)

    monkeypatch.setattr(launch, "Router", SpyRouter)
    config = tmp_path / "small.yaml"
    config.write_text(SMALL)
    cfg = ServiceConfig(config=str(config), run_id=run_id, run_dir=str(tmp_path / "run"),
                        total_steps=10**9, heartbeat_s=0.5, token="live-run-token",
                        **cfg_fields)  # fmt: skip
    result: dict[str, object] = {}

    def go() -> None:
        try:
            result["run"] = launch.run_in_process(cfg, timeout_s=120)
        except BaseException as exc:
            result["error"] = exc

    th = threading.Thread(target=go, name="live-run", daemon=True)
    th.start()
    try:
        assert wait_for(lambda: routers, 10.0), "no router started"
        ok = wait_for(lambda: set(SERVICES) <= set(metrics.endpoints()) or not th.is_alive(), 60.0)
        assert ok and th.is_alive(), f"services did not come up: {result.get('error')!r}"
        yield LiveRun(cfg, routers[0].endpoint, metrics.endpoints(), result)
    finally:
        if routers and th.is_alive():
            with Bus.connect(routers[0].endpoint, name="stopper") as bus:
                send_control(bus, run_id, pb.Control.COMMAND_STOP, reason="test done",
                             token=cfg.token)  # fmt: skip
        th.join(45.0)
    assert not th.is_alive(), "the run did not stop"
    assert "error" not in result, result.get("error")


# ---- unit: metrics from messages ------------------------------------------------------------------


def _metrics(**kw) -> metrics.ServiceMetrics:
    return metrics.ServiceMetrics("test", run_id="r", **kw)


def _exposed(m: metrics.ServiceMetrics) -> dict:
    return samples(generate_latest(m.registry).decode())


def test_sim_metrics_from_rollouts_and_episodes() -> None:
    m = _metrics()
    masks = np.ones((4, 3), bool)
    masks[0, 0] = False  # one paused step: not simulated
    ro = pb.RolloutBatch(worker=0, policy_version=7, num_envs=3, num_steps=4)
    ro.arrays.append(pack_array("masks", masks))
    m.observe(topics.ROLLOUT, ro, 1000)
    m.observe(topics.ROLLOUT, ro, 1000)
    m.observe(topics.EPISODE, pb.EpisodeSummary(episode_return=43.0, goal=1,
                                                subtasks_reached=["wood", "gold"]), 50)  # fmt: skip
    m.observe(topics.EPISODE, pb.EpisodeSummary(episode_return=2.0, truncated=True,
                                                subtasks_reached=["wood"]), 40)  # fmt: skip
    s = _exposed(m)
    assert s[("dagcraft_sim_env_steps_total", ())] == 22
    assert s[("dagcraft_sim_rollouts_total", ())] == 2
    assert s[("dagcraft_sim_policy_version", ())] == 7
    assert s[("dagcraft_sim_env_steps_per_second", ())] > 0
    assert s[("dagcraft_sim_episodes_total", (("outcome", "goal"),))] == 1
    assert s[("dagcraft_sim_episodes_total", (("outcome", "truncated"),))] == 1
    assert s[("dagcraft_sim_subtask_reached_total", (("subtask", "wood"),))] == 2
    assert s[("dagcraft_sim_subtask_reached_total", (("subtask", "gold"),))] == 1
    assert s[("dagcraft_sim_episode_return_count", ())] == 2
    assert s[("dagcraft_sim_episode_return_bucket", (("le", "5.0"),))] == 1
    assert s[("dagcraft_bus_published_messages_total", (("topic", "rollout"),))] == 2
    assert s[("dagcraft_bus_published_bytes_total", (("topic", "episode"),))] == 90
    assert s[("dagcraft_service_info", (("run_id", "r"), ("service", "test")))] == 1


def test_learner_metrics_from_training_stats() -> None:
    m = _metrics()
    for update, early in ((1, False), (2, True)):
        m.observe(topics.STATS, pb.TrainingStats(
            update=update, env_steps=512 * update, policy_version=update, subtasks=["wood", "gold"],
            completion_rates=[0.5, 0.25], goal_success_rate=0.25, td_error_var=[0.1, 0.3],
            td_error_mean=[0.0, -0.1], approx_kl_max=0.02, early_stop=early, value_loss=1.5,
            entropy=1.2, update_seconds=0.3, env_steps_per_s=5000.0, policy_lag=1.0,
        ), 300)  # fmt: skip
    s = _exposed(m)
    assert s[("dagcraft_learner_updates_total", ())] == 2
    assert s[("dagcraft_learner_env_steps_total", ())] == 1024
    assert s[("dagcraft_learner_kl_early_stops_total", ())] == 1
    assert s[("dagcraft_learner_approx_kl_max", ())] == pytest.approx(0.02)
    assert s[("dagcraft_learner_value_loss", ())] == 1.5
    assert s[("dagcraft_learner_policy_version", ())] == 2
    assert s[("dagcraft_learner_policy_lag", ())] == 1
    assert s[("dagcraft_learner_goal_success_ratio", ())] == 0.25
    assert s[("dagcraft_learner_subtask_completion_ratio", (("subtask", "wood"),))] == 0.5
    assert s[("dagcraft_learner_td_error_variance", (("agent", "1"),))] == pytest.approx(0.3)
    assert s[("dagcraft_learner_update_duration_seconds_count", ())] == 2


def test_commander_metrics_from_query_logs_assignments_and_weights() -> None:
    m = _metrics(option_names=lambda: ["IDLE", "COLLECT_WOOD", "COLLECT_STONE"])
    kind = pb.CommanderQueryLog
    for log in (
        kind(kind=kind.KIND_ASSIGNMENT, backend="llm", latency_s=1.2, n_envs_served=3),
        kind(kind=kind.KIND_ASSIGNMENT, backend="llm", cache_hit=True, n_envs_served=2),
        kind(kind=kind.KIND_ASSIGNMENT, backend="llm", error="bad json", fallback=True),
        kind(kind=kind.KIND_REPAIR, backend="llm", repaired=True, latency_s=0.004),
    ):
        m.observe(topics.QUERY_LOG, log, 10)
    m.observe(topics.ASSIGNMENT, pb.OptionAssignment(
        env_ids=[0, 1], n_agents=2, options=[1, 2, 1, -1],
        sources=[pb.SOURCE_LLM, pb.SOURCE_CACHE]), 10)  # fmt: skip
    m.observe(topics.WEIGHTS, pb.WeightVector(subtasks=["wood", "stone"], ema_weights=[1.5, 0.5],
                                              shaping_lambda=0.8, rolled_back=True), 10)  # fmt: skip
    s = _exposed(m)
    q = "dagcraft_commander_queries_total"
    assert s[(q, (("backend", "llm"), ("kind", "assignment")))] == 3
    assert s[(q, (("backend", "llm"), ("kind", "repair")))] == 1
    assert s[("dagcraft_commander_cache_hits_total", ())] == 1
    assert s[("dagcraft_commander_parse_failures_total", ())] == 1
    assert s[("dagcraft_commander_fallbacks_total", ())] == 1
    assert s[("dagcraft_commander_repairs_total", ())] == 1
    assert s[("dagcraft_commander_envs_served_total", ())] == 5
    lat = "dagcraft_commander_query_latency_seconds"
    assert s[(f"{lat}_count", (("backend", "llm"),))] == 3  # the cache hit asked no backend
    assert s[(f"{lat}_bucket", (("backend", "llm"), ("le", "0.005")))] == 2
    opt = "dagcraft_commander_option_assignments_total"
    assert s[(opt, (("option", "COLLECT_WOOD"),))] == 2
    assert s[(opt, (("option", "COLLECT_STONE"),))] == 1
    assert s[("dagcraft_commander_assignment_sources_total", (("source", "cache"),))] == 1
    assert s[("dagcraft_commander_weight", (("target", "wood"),))] == 1.5
    assert s[("dagcraft_commander_shaping_lambda", ())] == pytest.approx(0.8)
    assert s[("dagcraft_commander_rollbacks_total", ())] == 1


def test_scrape_time_counters_bus_stats_and_mcap_bytes() -> None:
    counters = {"published_frame": 9, "rejected_wrong_type": 2, "mcap_bytes": 4096}
    stats = {
        "received": {"dagcraft/r/sim/0/frame": {"messages": 5, "bytes": 500},
                     "dagcraft/r/sim/1/frame": {"messages": 1, "bytes": 100},
                     "elsewhere/x": {"messages": 1, "bytes": 1}},
        "rejected": {"decode_error": 3}, "callback_errors": 1,
    }  # fmt: skip
    s = _exposed(_metrics(counters=lambda: counters, bus_stats=lambda: stats))
    assert s[("dagcraft_service_events_total", (("event", "rejected_wrong_type"),))] == 2
    assert ("dagcraft_service_events_total", (("event", "published_frame"),)) not in s
    assert s[("dagcraft_monitor_mcap_written_bytes", ())] == 4096
    assert s[("dagcraft_bus_received_messages_total", (("topic", "frame"),))] == 6
    assert s[("dagcraft_bus_received_bytes_total", (("topic", "other"),))] == 1
    assert s[("dagcraft_bus_rejected_messages_total", (("reason", "decode_error"),))] == 3
    assert s[("dagcraft_bus_callback_errors_total", ())] == 1


def test_a_bad_message_never_breaks_publishing(caplog: pytest.LogCaptureFixture) -> None:
    m = _metrics()
    m.observe(topics.STATS, "not a message", 1)  # raises inside: logged once, swallowed
    m.observe(topics.STATS, "not a message", 1)
    assert sum("metrics of a stats message failed" in r.message for r in caplog.records) == 1
    assert _exposed(m)[("dagcraft_bus_published_messages_total", (("topic", "stats"),))] == 2


def test_registries_are_per_service_and_the_server_stops() -> None:
    a, b = metrics.ServiceMetrics("svc-a"), metrics.ServiceMetrics("svc-b")
    a.observe(topics.ROLLOUT, pb.RolloutBatch(), 0)
    port = a.serve("127.0.0.1", 0)
    try:
        assert metrics.endpoints()["svc-a"] == f"http://127.0.0.1:{port}/metrics"
        for path in ("/metrics", "/metrics/"):  # the compose config scrapes /metrics/
            s = samples(scrape(f"http://127.0.0.1:{port}{path}"))
            assert s[("dagcraft_sim_rollouts_total", ())] == 1
        assert _exposed(b)[("dagcraft_sim_rollouts_total", ())] == 0
    finally:
        a.close()
    assert "svc-a" not in metrics.endpoints()
    with pytest.raises(urllib.error.URLError, match="refused"):
        scrape(f"http://127.0.0.1:{port}/metrics")
    a.close()  # idempotent


def test_ports() -> None:
    assert metrics.resolve_port("monitor", None) == 9100
    assert metrics.resolve_port("commander", None) == 9101
    assert metrics.resolve_port("learner", None) == 9102
    assert metrics.resolve_port("sim-0", None) == 9103
    assert metrics.resolve_port("sim-2", None) == 9105
    assert metrics.resolve_port("sim-2", 0) == 0
    assert metrics.resolve_port("learner", -1) is None
    assert metrics.resolve_port("replay", None) is None
    assert ServiceConfig().metrics_host == "127.0.0.1"
    # the launcher: one port for the run = the first of a block; None/0/negative pass through
    cfg = ServiceConfig(sim_workers=2, metrics_port=9200)

    def port_of(args: list[str]) -> int | None:
        return int(args[args.index("--metrics-port") + 1]) if "--metrics-port" in args else None

    ports = {m.name: port_of(m.args) for m in members(cfg)}
    assert ports == {"monitor": 9200, "commander": 9201, "learner": 9202, "sim-0": 9203,
                     "sim-1": 9204}  # fmt: skip
    assert {port_of(m.args) for m in members(ServiceConfig())} == {None}
    assert {port_of(m.args) for m in members(ServiceConfig(metrics_port=-1))} == {-1}


# ---- integration: the services' /metrics during a run ---------------------------------------------------


def test_live_run_serves_metrics_per_service(tmp_path: Path, monkeypatch) -> None:
    with live_run(tmp_path, monkeypatch, run_id="metrics") as run:
        assert set(run.metrics) >= set(SERVICES)
        assert all(u.startswith("http://127.0.0.1:") for u in run.metrics.values())
        assert len({run.metrics[s] for s in SERVICES}) == len(SERVICES)  # own port each
        stats = run.wait_for_stats(2)
        got = {name: samples(scrape(run.metrics[name])) for name in SERVICES}
    sim, learner, commander, monitor = (got[s] for s in ("sim-0", "learner", "commander",
                                                          "monitor"))  # fmt: skip
    assert sim[("dagcraft_sim_env_steps_total", ())] > 0
    assert sim[("dagcraft_sim_rollouts_total", ())] >= 2
    assert sim[("dagcraft_bus_published_messages_total", (("topic", "frame"),))] > 0
    assert learner[("dagcraft_learner_updates_total", ())] >= 2
    assert learner[("dagcraft_learner_env_steps_total", ())] >= stats[1].env_steps
    assert learner[("dagcraft_bus_received_messages_total", (("topic", "rollout"),))] >= 2
    assert commander[("dagcraft_commander_queries_total",
                      (("backend", "oracle"), ("kind", "assignment")))] > 0  # fmt: skip
    assert sum(v for (n, _), v in commander.items()
               if n == "dagcraft_commander_option_assignments_total") > 0  # fmt: skip
    assert monitor[("dagcraft_bus_received_messages_total", (("topic", "heartbeat"),))] > 0
    assert ("dagcraft_service_info", (("run_id", "metrics"), ("service", "monitor"))) in monitor
    # metrics stay with their service: the monitor simulates nothing
    assert monitor[("dagcraft_sim_env_steps_total", ())] == 0


def test_promtool_accepts_the_exposition() -> None:
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool is not installed (apt-get install prometheus)")
    m = _metrics(option_names=lambda: ["IDLE"])
    m.observe(topics.EPISODE, pb.EpisodeSummary(episode_return=3.0), 1)
    m.observe(topics.QUERY_LOG, pb.CommanderQueryLog(backend="oracle", latency_s=0.001), 1)
    proc = subprocess.run([promtool, "check", "metrics"], input=generate_latest(m.registry),
                          capture_output=True, timeout=30, check=False)  # fmt: skip
    assert proc.returncode == 0, (proc.stdout + proc.stderr).decode()
