"""The monitor service: records every message of the run to MCAP and watches heartbeats.

Every sample on ``dagcraft/<run>/**`` is written as it arrived (payload bytes untouched, the
Zenoh encoding's schema naming the protobuf type) to ``runs/<run>/segment-NNN.mcap``; a
restarted monitor opens the next segment, and so does a segment that reaches ``--segment-mb``.
Heartbeats are tracked so a silent service is reported. Every sample also feeds the live
dashboard (:mod:`.dashboard`, on 127.0.0.1:9180 by default; ``--dashboard-port -1``: none); the
recording's size is one of its Prometheus metrics.

A disk error while recording (disk full, read-only file system, I/O error) costs the recording,
never the monitor: one ERROR line per outage, ``mcap_disk_errors`` and ``mcap_dropped`` (the
messages not recorded meanwhile) in its heartbeat counters, the failed segment abandoned (its
flushed part stays readable with ``dagcraft mcap recover``), and every ``RETRY_S`` seconds an
attempt to open the next segment; when one opens, recording resumes there.
"""

from __future__ import annotations

import errno
import logging
import threading
import time

from dagcraft import topics
from dagcraft.bus import warn_once
from dagcraft.proto import MESSAGE_TYPES, pb
from dagcraft.service import Service, ServiceConfig, ServiceContext, run_service, service_entry
from dagcraft.services.monitor.recorder import OUTAGE_METADATA, SegmentedRecorder

log = logging.getLogger("dagcraft.monitor")

SILENT_AFTER_S = 5.0
RETRY_S = 10.0  # after a disk error, seconds between attempts to open a new segment
PEER_OUTAGE = (
    "no Zenoh router: in peer mode the links between services already introduced "
    "stayed up and were recorded; a service started meanwhile was not introduced"
)


class MonitorService(Service):
    def __init__(self, cfg: ServiceConfig, ctx: ServiceContext):
        self.cfg, self.ctx = cfg, ctx
        self.recorder = SegmentedRecorder(
            ".", cfg.run_id, directory=cfg.directory, flush_interval_s=1.0,
            max_bytes=int(cfg.segment_mb * 2**20),
        )  # fmt: skip
        self.last_seen: dict[str, float] = {}
        self.silent: set[str] = set()
        self.rejected = 0
        self._last_sample = time.monotonic()
        self._lock = threading.Lock()
        self.disk_error: OSError | None = None  # set while the recording is down
        self._retry_at = 0.0
        self.dashboard = self._start_dashboard()
        self._sub = ctx.bus.subscribe_raw(topics.everything(cfg.run_id), self._on_sample)
        self.outages = 0
        ctx.outage_handlers.append(self.note_outage)
        log.info("recording %s to %s", topics.everything(cfg.run_id), self.recorder.path)

    def note_outage(self, start_ns: int, end_ns: int | None) -> None:
        """A router outage, written into the recording as a ``dagcraft.outage`` Metadata record
        (``end_ns`` empty: the recording ended during the outage). As a client of the router
        (the default) it is a gap: nothing reaches the monitor meanwhile, and a reader knows
        the gap is not a quiet run. In peer mode the links between services already introduced
        stay up, so their messages were still recorded (measured in docs/reliability.md); the
        note says so, and that a service started meanwhile was not introduced."""
        self.outages += 1
        self.ctx.count("recording_gaps")
        reason = (PEER_OUTAGE if self.cfg.bus_mode == "peer" else
                  "no Zenoh router: messages published meanwhile were not recorded")  # fmt: skip
        data = {"start_ns": str(start_ns), "end_ns": "" if end_ns is None else str(end_ns),
                "seconds": "" if end_ns is None else f"{(end_ns - start_ns) / 1e9:.3f}",
                "router": self.cfg.connect, "bus_mode": self.cfg.bus_mode,
                "reason": reason}  # fmt: skip
        try:
            self.recorder.add_metadata(OUTAGE_METADATA, data)
        except OSError as exc:
            log.error("could not note the outage in the recording: %s", exc)
        log.warning("%s of %s s noted in %s",
                    "router outage" if self.cfg.bus_mode == "peer" else "recording gap",
                    data["seconds"] or "?", self.recorder.path)  # fmt: skip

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
        except OSError as exc:
            self._on_disk_error(exc)
            self.ctx.count("mcap_dropped")
        except (ValueError, RuntimeError) as exc:
            if self.disk_error is not None:  # the segment was given up: a dropped message
                self.ctx.count("mcap_dropped")
            else:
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

    def _on_disk_error(self, exc: OSError) -> None:
        """The first disk error of an outage: log it once, count it, give the segment up."""
        with self._lock:
            first = self.disk_error is None
            if first:
                self.disk_error = exc
                self._retry_at = time.monotonic() + RETRY_S
        if not first:
            return
        self.ctx.count("mcap_disk_errors")
        name = errno.errorcode.get(exc.errno or 0, "error")
        log.error("recording stopped: %s writing %s (%s); the monitor keeps running, messages "
                  "are counted as mcap_dropped, a new segment is tried every %.0fs",
                  name, self.recorder.path, exc.strerror or exc, RETRY_S)  # fmt: skip
        self.recorder.recorder.abandon()

    def retry_recording(self, force: bool = False) -> bool:
        """While the recording is down, open a new segment when ``RETRY_S`` has passed (or
        ``force``). Returns whether recording is up."""
        with self._lock:
            if self.disk_error is None:
                return True
            if not force and time.monotonic() < self._retry_at:
                return False
            self._retry_at = time.monotonic() + RETRY_S
        try:
            path = self.recorder.reopen()
        except OSError as exc:
            self.ctx.count("mcap_reopen_failures")
            log.debug("new segment not opened yet: %s", exc)
            return False
        with self._lock:
            self.disk_error = None
        log.info("recording resumed in %s", path)
        return True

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
            rec = self.recorder.recorder
            if rec.error is not None and self.disk_error is None:  # a background flush failed
                self._on_disk_error(rec.error)
            if not self.retry_recording():
                self.ctx.state = pb.Heartbeat.STATE_DEGRADED
                self.ctx.detail = ", ".join(filter(None, [self.ctx.detail, "recording down"]))
            self.ctx.counters["mcap_bytes"] = self.recorder.bytes_written

    def close(self, quiet_s: float = 0.5, max_wait_s: float = 5.0) -> None:
        """Drain first: wait until the bus has been quiet for ``quiet_s`` (messages still in
        flight from services that just stopped), at most ``max_wait_s``; then close the file."""
        deadline = time.monotonic() + max_wait_s
        while time.monotonic() < deadline and time.monotonic() - self._last_sample < quiet_s:
            time.sleep(0.05)
        self._sub.close()
        if self.ctx.outage is not None:  # stopped during an outage: the gap runs to the end
            self.note_outage(self.ctx.outage, None)
        if self.dashboard is not None:
            self.dashboard.close()
        self.recorder.close()
        log.info("recording closed: %s", self.recorder.path)


def main(cfg: ServiceConfig, stop: threading.Event | None = None) -> int:
    return run_service("monitor", cfg, MonitorService, stop, obeys_broadcast_stop=False)


if __name__ == "__main__":
    service_entry("monitor", main, __doc__)
