"""Prometheus metrics of a dagcraft service, and the same numbers as TensorBoard scalars.

Every service's metrics are derived from what it *publishes*: ``ServiceContext.publish`` hands
each message to :meth:`ServiceMetrics.observe`, which updates the metrics of that topic (a sim's
rollouts and episodes, the learner's training stats, the commander's query logs, assignments and
weight vectors). The services' code therefore needs no metric calls of its own, and what
Prometheus shows is what went onto the bus (and into the MCAP recording). What is not published
(bus receive counts and rejections, the service's own counters, MCAP bytes) is read at scrape time.

Each :class:`ServiceMetrics` has its own ``CollectorRegistry`` (never the process-wide default):
the services of an in-process run (tests) are threads of one process, and each serves its own
``/metrics`` on its own port. Names follow Prometheus conventions: prefix ``dagcraft_``,
``_total`` counters, ``_seconds`` histograms, base units, few labels with small value sets. The
HTTP server is prometheus-client's (it answers every path, so ``/metrics`` and ``/metrics/`` both
work) and binds 127.0.0.1 unless told otherwise.

Ports (``ServiceConfig.metrics_port``): ``None`` = the service's default (:func:`default_port`),
``0`` = a free port, negative = no server. :func:`endpoints` lists the servers this process runs
(how an in-process run's free ports are found).

TensorBoard scalars of the same statistics are written by ``dagcraft/tensorboard.py``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from dagcraft import topics
from dagcraft.proto import pb, unpack_array

log = logging.getLogger("dagcraft.metrics")

DEFAULT_PORTS = {"monitor": 9100, "commander": 9101, "learner": 9102, "sim": 9103}
"""The default /metrics port of each service; sim worker ``i`` serves on 9103 + i."""

RETURN_BUCKETS = (0.0, 2.0, 5.0, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0)
"""Episode return buckets: the default world pays 43 for every subtask of a full episode."""
LATENCY_BUCKETS = (0.0005, 0.001, 0.005, 0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
"""Commander query latency buckets: the oracle answers in microseconds, an LLM in seconds."""
UPDATE_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0)
"""Learner update duration buckets (one PPO update: 4 epochs x 4 minibatches)."""

_QUERY_KINDS = {v.number: v.name.removeprefix("KIND_").lower()
                for v in pb.CommanderQueryLog.Kind.DESCRIPTOR.values}  # fmt: skip
_SOURCES = {v.number: v.name.removeprefix("SOURCE_").lower() for v in pb.Source.DESCRIPTOR.values}

_servers: dict[str, str] = {}  # service name -> URL of its /metrics in this process
_servers_lock = threading.Lock()


def endpoints() -> dict[str, str]:
    """``{service name: metrics URL}`` of every metrics server this process runs now."""
    with _servers_lock:
        return dict(_servers)


def default_port(service: str) -> int | None:
    """The default port of a service name (``monitor``, ``commander``, ``learner``, ``sim-<i>``);
    None for a name that has none."""
    base, _, index = service.partition("-")
    if base == "sim":
        return DEFAULT_PORTS["sim"] + (int(index) if index.isdigit() else 0)
    return DEFAULT_PORTS.get(service)


def resolve_port(service: str, configured: int | None) -> int | None:
    """The port to bind: the configured one (0: a free port), the default for ``None``, or None
    (no server) for a negative port or a service without a default."""
    if configured is None:
        return default_port(service)
    return None if configured < 0 else configured


class ServiceMetrics:
    """The metrics of one service: updated from its published messages (:meth:`observe`),
    completed at scrape time from ``counters`` (the service's counters) and ``bus_stats``
    (``Bus.stats``), served by :meth:`serve`."""

    def __init__(
        self,
        service: str,
        *,
        run_id: str = "",
        counters: Callable[[], Mapping[str, int]] = dict,
        bus_stats: Callable[[], Mapping[str, Any]] | None = None,
        option_names: Callable[[], list[str]] | None = None,
    ):
        self.service = service
        self.registry = reg = CollectorRegistry()
        self._option_names_fn = option_names
        self._option_names: list[str] | None = None
        self._last_rollout_t: float | None = None
        self._learner_env_steps = 0
        self._errors = 0
        self._server = None
        self._server_thread: threading.Thread | None = None
        self.port: int | None = None

        def counter(name, doc, labels=()):
            return Counter(name, doc, labels, registry=reg)

        def gauge(name, doc, labels=()):
            return Gauge(name, doc, labels, registry=reg)

        info = gauge("dagcraft_service_info", "Always 1: which service and run this is.",
                     ("service", "run_id"))  # fmt: skip
        info.labels(service, run_id).set(1)

        # bus (what this service published)
        self.published = counter("dagcraft_bus_published_messages_total",
                                 "Messages this service published, by topic.", ("topic",))  # fmt: skip
        self.published_bytes = counter("dagcraft_bus_published_bytes_total",
                                       "Payload bytes this service published, by topic.",
                                       ("topic",))  # fmt: skip

        # sim: rollouts and episodes
        self.env_steps = counter("dagcraft_sim_env_steps_total",
                                 "Env steps simulated (paused steps excluded).")  # fmt: skip
        self.env_steps_rate = gauge("dagcraft_sim_env_steps_per_second",
                                    "Env steps per second between the last two rollouts.")  # fmt: skip
        self.rollouts = counter("dagcraft_sim_rollouts_total", "Rollouts published.")
        self.sim_policy = gauge("dagcraft_sim_policy_version",
                                "Policy version of the last published rollout.")  # fmt: skip
        self.episodes = counter("dagcraft_sim_episodes_total",
                                "Finished episodes by outcome (goal, game_over, truncated).",
                                ("outcome",))  # fmt: skip
        for outcome in ("goal", "game_over", "truncated"):  # known values: exposed from the start
            self.episodes.labels(outcome)
        self.episode_return = Histogram("dagcraft_sim_episode_return",
                                        "Undiscounted team return of finished episodes.",
                                        buckets=RETURN_BUCKETS, registry=reg)  # fmt: skip
        self.subtasks_reached = counter("dagcraft_sim_subtask_reached_total",
                                        "Finished episodes that completed each subtask.",
                                        ("subtask",))  # fmt: skip

        # learner: one TrainingStats per update
        self.updates = counter("dagcraft_learner_updates_total", "PPO updates done.")
        self.learner_env_steps = counter("dagcraft_learner_env_steps_total",
                                         "Env steps the learner has consumed.")  # fmt: skip
        self.kl_early_stops = counter("dagcraft_learner_kl_early_stops_total",
                                      "Updates that stopped their epochs early on the KL target.")  # fmt: skip
        self.update_seconds = Histogram("dagcraft_learner_update_duration_seconds",
                                        "Wall time of one PPO update.", buckets=UPDATE_BUCKETS,
                                        registry=reg)  # fmt: skip
        self.stat_gauges = {
            field: gauge(f"dagcraft_learner_{name}", doc)
            for field, name, doc in (
                ("policy_loss", "policy_loss", "Mean clipped surrogate policy loss."),
                ("value_loss", "value_loss", "Mean value-function loss."),
                ("entropy", "entropy", "Mean policy entropy (nats)."),
                ("approx_kl_max", "approx_kl_max", "Largest approximate KL of the last update."),
                ("approx_kl_mean", "approx_kl_mean", "Mean approximate KL of the last update."),
                ("clipfrac", "clip_fraction", "Fraction of samples whose ratio was clipped."),
                ("explained_variance", "explained_variance", "Explained variance of values."),
                ("goal_success_rate", "goal_success_ratio",
                 "Fraction of the recent finished episodes that reached the final goal."),
                ("mean_episode_return", "episode_return_mean", "Mean return of recent episodes."),
                ("env_steps_per_s", "env_steps_per_second", "Env steps per second of an update."),
                ("policy_version", "policy_version", "Policy version produced by the last update."),
                ("policy_lag", "policy_lag", "Mean policy lag of the consumed rollouts (versions)."),
            )
        }  # fmt: skip
        self.completion = gauge("dagcraft_learner_subtask_completion_ratio",
                                "Fraction of the recent finished episodes that completed each "
                                "subtask (the thesis's completion curves).", ("subtask",))  # fmt: skip
        self.td_var = gauge("dagcraft_learner_td_error_variance",
                            "Variance of the TD error per agent over the last update's batch.",
                            ("agent",))  # fmt: skip
        self.td_mean = gauge("dagcraft_learner_td_error_mean",
                             "Mean TD error per agent over the last update's batch.", ("agent",))  # fmt: skip

        # commander
        self.queries = counter("dagcraft_commander_queries_total",
                               "Commander queries (CommanderQueryLog entries) by backend and kind.",
                               ("backend", "kind"))  # fmt: skip
        self.cache_hits = counter("dagcraft_commander_cache_hits_total",
                                  "Queries answered from the commander's cache.")  # fmt: skip
        self.parse_failures = counter("dagcraft_commander_parse_failures_total",
                                      "Queries whose reply could not be used (error set: an "
                                      "unparsable or invalid reply, or a backend failure).")  # fmt: skip
        self.repairs = counter("dagcraft_commander_repairs_total",
                               "Queries whose repair attempt's reply was used.")  # fmt: skip
        self.fallbacks = counter("dagcraft_commander_fallbacks_total",
                                 "Queries that fell back (reply unusable or backend failed).")  # fmt: skip
        self.envs_served = counter("dagcraft_commander_envs_served_total",
                                   "Envs whose assignment a query's reply served.")  # fmt: skip
        self.latency = Histogram("dagcraft_commander_query_latency_seconds",
                                 "Seconds from prompt to full reply, by backend.", ("backend",),
                                 buckets=LATENCY_BUCKETS, registry=reg)  # fmt: skip
        self.options = counter("dagcraft_commander_option_assignments_total",
                               "Options assigned to agents, by option.", ("option",))  # fmt: skip
        self.sources = counter("dagcraft_commander_assignment_sources_total",
                               "Assigned envs by who decided (oracle, llm, cache, fallback).",
                               ("source",))  # fmt: skip
        self.weight = gauge("dagcraft_commander_weight",
                            "Mixing Board weight in force per target (EMA weights).", ("target",))  # fmt: skip
        self.shaping_lambda = gauge("dagcraft_commander_shaping_lambda",
                                    "lambda_t, the PBRS blending coefficient in force.")  # fmt: skip
        self.rollbacks = counter("dagcraft_commander_rollbacks_total",
                                 "Weight vectors that rolled the previous weights back.")  # fmt: skip

        reg.register(_ScrapeTimeCollector(counters, bus_stats))
        self._handlers: dict[str, Callable[[Any], None]] = {
            topics.ROLLOUT.name: self._on_rollout,
            topics.EPISODE.name: self._on_episode,
            topics.STATS.name: self._on_stats,
            topics.QUERY_LOG.name: self._on_query_log,
            topics.ASSIGNMENT.name: self._on_assignment,
            topics.WEIGHTS.name: self._on_weights,
        }

    # ---- updates from published messages -------------------------------------------------------
    def observe(self, topic: topics.Topic, msg: Any, nbytes: int) -> None:
        """Count one published message and update its topic's metrics. Never raises: a metric
        is not worth a failed publish (errors are logged once and counted)."""
        try:
            self.published.labels(topic.name).inc()
            self.published_bytes.labels(topic.name).inc(nbytes)
            handler = self._handlers.get(topic.name)
            if handler is not None:
                handler(msg)
        except Exception:
            self._errors += 1
            if self._errors == 1:
                log.exception("%s: metrics of a %s message failed (logged once)", self.service,
                              topic.name)  # fmt: skip

    def _on_rollout(self, msg: pb.RolloutBatch) -> None:
        masks = next((a for a in msg.arrays if a.name == "masks"), None)
        steps = int(unpack_array(masks, copy=False).sum()) if masks is not None else 0
        self.env_steps.inc(steps)
        self.rollouts.inc()
        self.sim_policy.set(msg.policy_version)
        now = time.monotonic()
        if self._last_rollout_t is not None and now > self._last_rollout_t:
            self.env_steps_rate.set(steps / (now - self._last_rollout_t))
        self._last_rollout_t = now

    def _on_episode(self, msg: pb.EpisodeSummary) -> None:
        outcome = "goal" if msg.goal > 0 else "game_over" if msg.game_over else "truncated"
        self.episodes.labels(outcome).inc()
        self.episode_return.observe(msg.episode_return)
        for name in msg.subtasks_reached:
            self.subtasks_reached.labels(name).inc()

    def _on_stats(self, msg: pb.TrainingStats) -> None:
        self.updates.inc()
        if msg.env_steps > self._learner_env_steps:  # a counter only grows (a resume starts high)
            self.learner_env_steps.inc(msg.env_steps - self._learner_env_steps)
            self._learner_env_steps = msg.env_steps
        if msg.early_stop:
            self.kl_early_stops.inc()
        self.update_seconds.observe(msg.update_seconds)
        for field, g in self.stat_gauges.items():
            g.set(getattr(msg, field))
        for name, rate in zip(msg.subtasks, msg.completion_rates, strict=False):
            self.completion.labels(name).set(rate)
        for agent, v in enumerate(msg.td_error_var):
            self.td_var.labels(str(agent)).set(v)
        for agent, v in enumerate(msg.td_error_mean):
            self.td_mean.labels(str(agent)).set(v)

    def _on_query_log(self, msg: pb.CommanderQueryLog) -> None:
        backend = msg.backend or "unknown"
        self.queries.labels(backend, _QUERY_KINDS.get(msg.kind, "unspecified")).inc()
        self.cache_hits.inc(msg.cache_hit)
        self.parse_failures.inc(bool(msg.error))
        self.repairs.inc(msg.repaired)
        self.fallbacks.inc(msg.fallback)
        self.envs_served.inc(msg.n_envs_served)
        if not msg.cache_hit:  # a cache hit asked no backend: its latency is not the backend's
            self.latency.labels(backend).observe(msg.latency_s)

    def _on_assignment(self, msg: pb.OptionAssignment) -> None:
        names = self._names()
        ids, counts = np.unique(np.asarray(msg.options, np.int64), return_counts=True)
        for i, n in zip(ids.tolist(), counts.tolist(), strict=True):
            if i >= 0:  # -1: the agent keeps its option
                self.options.labels(names[i] if i < len(names) else str(i)).inc(n)
        for s in msg.sources:
            self.sources.labels(_SOURCES.get(s, "unspecified")).inc()

    def _on_weights(self, msg: pb.WeightVector) -> None:
        for name, w in zip(msg.subtasks, msg.ema_weights, strict=False):
            self.weight.labels(name).set(w)
        self.shaping_lambda.set(msg.shaping_lambda)
        self.rollbacks.inc(msg.rolled_back)

    def _names(self) -> list[str]:
        """Option names (the world's), resolved on first use; ids as text when unknown."""
        if self._option_names is None:
            try:
                self._option_names = self._option_names_fn() if self._option_names_fn else []
            except Exception as exc:  # the config or world does not load: ids it is
                log.warning("%s: option names unknown (%s); labelling by id", self.service, exc)
                self._option_names = []
        return self._option_names

    # ---- serving -----------------------------------------------------------------------------
    def serve(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Serve /metrics on ``host:port`` (0: a free port) in a daemon thread; returns the port."""
        self._server, self._server_thread = start_http_server(port, host, registry=self.registry)
        self.port = int(self._server.server_address[1])
        url = f"http://{host}:{self.port}/metrics"
        with _servers_lock:
            _servers[self.service] = url
        log.info("%s: metrics on %s", self.service, url)
        return self.port

    def close(self) -> None:
        """Stop the HTTP server (idempotent)."""
        server, self._server = self._server, None
        if server is None:
            return
        with _servers_lock:
            if _servers.get(self.service, "").endswith(f":{self.port}/metrics"):
                del _servers[self.service]
        server.shutdown()
        server.server_close()
        if self._server_thread is not None:
            self._server_thread.join(timeout=2.0)


class _ScrapeTimeCollector(Collector):
    """What is read when Prometheus scrapes: bus receive counts and rejections, the service's
    own counters (events such as rejected or dropped messages and fallbacks), MCAP bytes."""

    def __init__(self, counters: Callable[[], Mapping[str, int]],
                 bus_stats: Callable[[], Mapping[str, Any]] | None):  # fmt: skip
        self._counters, self._bus_stats = counters, bus_stats

    def collect(self) -> Iterator[Metric]:
        counters = dict(self._counters())
        events = CounterMetricFamily("dagcraft_service_events",
                                     "The service's own event counters (rejected and dropped "
                                     "messages, fallbacks, rollouts, ...).", labels=["event"])  # fmt: skip
        for name, n in sorted(counters.items()):
            # published_* are the bus metrics; mcap_bytes is a size, exposed below
            if not name.startswith("published_") and name != "mcap_bytes":
                events.add_metric([name], n)
        yield events
        if "mcap_bytes" in counters:  # the monitor keeps its recording's size there
            yield GaugeMetricFamily("dagcraft_monitor_mcap_written_bytes",
                                    "Bytes written to the current MCAP segment.",
                                    value=counters["mcap_bytes"])  # fmt: skip
        if self._bus_stats is None:
            return
        stats = self._bus_stats()
        received = CounterMetricFamily("dagcraft_bus_received_messages",
                                       "Messages this service received, by topic.",
                                       labels=["topic"])  # fmt: skip
        received_bytes = CounterMetricFamily("dagcraft_bus_received_bytes",
                                             "Payload bytes this service received, by topic.",
                                             labels=["topic"])  # fmt: skip
        by_topic: dict[str, list[int]] = {}
        for key, c in stats.get("received", {}).items():
            t = topics.topic_of(key)
            acc = by_topic.setdefault(t.name if t is not None else "other", [0, 0])
            acc[0] += c["messages"]
            acc[1] += c["bytes"]
        for name, (n, b) in sorted(by_topic.items()):
            received.add_metric([name], n)
            received_bytes.add_metric([name], b)
        yield received
        yield received_bytes
        rejected = CounterMetricFamily("dagcraft_bus_rejected_messages",
                                       "Samples the bus refused to deliver, by reason.",
                                       labels=["reason"])  # fmt: skip
        for reason, n in sorted(stats.get("rejected", {}).items()):
            rejected.add_metric([reason], n)
        yield rejected
        yield CounterMetricFamily("dagcraft_bus_callback_errors",
                                  "Subscriber callbacks that raised.",
                                  value=stats.get("callback_errors", 0))  # fmt: skip
