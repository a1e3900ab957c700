"""The monitor service: records every message of the run to MCAP and watches heartbeats.

Every sample on ``dagcraft/<run>/**`` is written as it arrived (payload bytes untouched, the
Zenoh encoding's schema naming the protobuf type) to ``runs/<run>/segment-NNN.mcap``; a
restarted monitor opens the next segment. Heartbeats are tracked so a silent service is
reported. Every sample also feeds the live dashboard (:mod:`.dashboard`, on 127.0.0.1:9180 by
default; ``--dashboard-port -1``: none); the recording's size is one of its Prometheus metrics.
"""

from __future__ import annotations

import logging
import threading
import time

from dagcraft import topics
from dagcraft.bus import warn_once
from dagcraft.proto import MESSAGE_TYPES, pb
from dagcraft.service import ServiceConfig, ServiceContext, run_service, service_entry
from dagcraft.services.monitor.recorder import SegmentedRecorder

log = logging.getLogger("dagcraft.monitor")

SILENT_AFTER_S = 5.0


class MonitorService:
    def __init__(self, cfg: ServiceConfig, ctx: ServiceContext):
        self.cfg, self.ctx = cfg, ctx
        self.recorder = SegmentedRecorder(
            ".", cfg.run_id, directory=cfg.directory, flush_interval_s=1.0
        )
        self.last_seen: dict[str, float] = {}
        self.silent: set[str] = set()
        self.rejected = 0
        self._last_sample = time.monotonic()
        self._lock = threading.Lock()
        self.dashboard = self._start_dashboard()
        self._sub = ctx.bus.subscribe_raw(topics.everything(cfg.run_id), self._on_sample)
        log.info("recording %s to %s", topics.everything(cfg.run_id), self.recorder.path)

    def _start_dashboard(self):
        """The dashboard server, or None when it is off or its port is taken (the recording
        matters more than the page)."""
        port = self.cfg.dashboard_port
        if port is not None and port < 0:
            return None
        from dagcraft.services.monitor import dashboard
        from dagcraft.world import load_world

        tc = self.cfg.train_config()
        state = dashboard.DashboardState(load_world(tc.world), run_id=self.cfg.run_id,
                                         kl_target=tc.ppo.target_kl)  # fmt: skip
        try:
            return dashboard.DashboardServer(
                state, self.cfg.metrics_host, dashboard.DEFAULT_PORT if port is None else port
            ).start()
        except OSError as exc:
            log.error("no dashboard (port %s): %s", port, exc)
            return None

    def _on_sample(self, key: str, payload: bytes, schema: str, stamp_ns: int) -> None:
        self._last_sample = time.monotonic()
        if schema not in MESSAGE_TYPES:
            with self._lock:
                self.rejected += 1
            self.ctx.count("rejected_unknown_type")
            return
        topic = topics.topic_of(key)
        if (
            topic is not None and topic.message != schema
        ):  # a mistyped sample must not claim the key
            self.ctx.count("rejected_wrong_type")
            return
        try:
            self.recorder.write(
                key, schema, payload, log_time_ns=time.time_ns(), publish_time_ns=stamp_ns
            )
        except (ValueError, RuntimeError) as exc:
            self.ctx.count("rejected_record")
            warn_once(log, ("monitor", key, "record"), "not recorded (%s): %s", key, exc)
            return
        if self.dashboard is not None:
            self.dashboard.state.ingest(key, schema, payload, stamp_ns)
        if schema == "dagcraft.v1.Heartbeat":
            try:
                hb = pb.Heartbeat.FromString(payload)
            except Exception:  # garbage on the heartbeat topic: recorded, not trusted
                return
            with self._lock:
                self.last_seen[hb.service] = time.monotonic()
                if hb.service in self.silent:
                    self.silent.discard(hb.service)
                    log.info("%s is back", hb.service)

    def check_heartbeats(self) -> list[str]:
        now = time.monotonic()
        with self._lock:
            gone = [
                s
                for s, t in self.last_seen.items()
                if now - t > SILENT_AFTER_S and s not in self.silent
            ]
            self.silent.update(gone)
        for s in gone:
            log.warning("no heartbeat from %s for %.0fs", s, SILENT_AFTER_S)
        self.ctx.detail = ", ".join(sorted(self.silent))
        self.ctx.state = pb.Heartbeat.STATE_DEGRADED if self.silent else pb.Heartbeat.STATE_RUNNING
        return gone

    def run(self) -> None:
        self.ctx.state = pb.Heartbeat.STATE_RUNNING
        while not self.ctx.stop.wait(0.5):
            self.check_heartbeats()
            self.ctx.counters["mcap_bytes"] = self.recorder.recorder.bytes_written

    def close(self, quiet_s: float = 0.5, max_wait_s: float = 5.0) -> None:
        """Drain first: wait until the bus has been quiet for ``quiet_s`` (messages still in
        flight from services that just stopped), at most ``max_wait_s``; then close the file."""
        deadline = time.monotonic() + max_wait_s
        while time.monotonic() < deadline and time.monotonic() - self._last_sample < quiet_s:
            time.sleep(0.05)
        self._sub.close()
        if self.dashboard is not None:
            self.dashboard.close()
        self.recorder.close()
        log.info("recording closed: %s", self.recorder.path)


def main(cfg: ServiceConfig, stop: threading.Event | None = None) -> int:
    return run_service("monitor", cfg, MonitorService, stop, obeys_broadcast_stop=False)


if __name__ == "__main__":
    service_entry("monitor", main, __doc__)
