"""Disk full / read-only on the MCAP recorder: the monitor logs one clear error, counts it in
its heartbeat, keeps running and opens a new segment once the disk takes writes again.

In process, on a real bus (an embedded router on 127.0.0.1), the recorder's write or fsync
monkeypatched to raise ``OSError(ENOSPC)`` / ``OSError(EROFS)``. Bounded: a few seconds.
"""

from __future__ import annotations

import errno
import logging
import threading
from pathlib import Path

import pytest

from dagcraft import topics
from dagcraft.bus import Router, wait_for
from dagcraft.proto import pb
from dagcraft.service import ServiceConfig, ServiceContext
from dagcraft.services.monitor import recorder as recorder_mod
from dagcraft.services.monitor import service as monitor_mod
from dagcraft.services.monitor.recorder import SegmentedRecorder, read_messages

HB_KEY = topics.HEARTBEAT.key("disk", service="sim-0")
HB_TYPE = "dagcraft.v1.Heartbeat"


def _hb(i: int) -> bytes:
    return pb.Heartbeat(service="sim-0", pid=1, uptime_s=float(i)).SerializeToString()


@pytest.fixture
def monitor(tmp_path: Path):
    with Router() as router:
        cfg = ServiceConfig(connect=router.endpoint, run_id="disk", run_dir=str(tmp_path),
                            metrics_port=-1, dashboard_port=-1)  # fmt: skip
        ctx = ServiceContext("monitor", cfg, obeys_broadcast_stop=False)
        svc = monitor_mod.MonitorService(cfg, ctx)
        try:
            yield svc
        finally:
            svc.close(quiet_s=0.0, max_wait_s=0.1)
            ctx.close()


def _errors(caplog: pytest.LogCaptureFixture) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_enospc_on_write_is_logged_once_counted_and_recording_resumes(
    monitor, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc, ctx = monitor, monitor.ctx
    for i in range(3):
        svc._on_sample(HB_KEY, _hb(i), HB_TYPE, 0)
    first = svc.recorder.path

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(svc.recorder.recorder._writer, "add_message", full)
    with caplog.at_level(logging.INFO, logger="dagcraft.monitor"):
        for i in range(5):
            svc._on_sample(HB_KEY, _hb(i), HB_TYPE, 0)  # never raises into the bus
    errors = _errors(caplog)
    assert len(errors) == 1, [r.getMessage() for r in errors]
    assert "ENOSPC" in errors[0].getMessage() and str(first) in errors[0].getMessage()
    assert ctx.counters["mcap_disk_errors"] == 1
    assert ctx.counters["mcap_dropped"] == 5
    # the monitor is alive: it tracks heartbeats, and its own carry the counters
    assert svc.last_seen["sim-0"] > 0
    assert ctx._all_counters()["mcap_disk_errors"] == 1

    # still full: opening the next segment fails (counted, no new error line)
    def still_full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(SegmentedRecorder, "_open_next", still_full)
    with caplog.at_level(logging.INFO, logger="dagcraft.monitor"):
        assert not svc.retry_recording(force=True)
    assert ctx.counters["mcap_reopen_failures"] == 1
    assert len(_errors(caplog)) == 1
    # space again: a new segment opens and records
    monkeypatch.undo()
    assert svc.retry_recording(force=True)
    assert svc.recorder.path != first and svc.recorder.path.name == "segment-001.mcap"
    for i in range(2):
        svc._on_sample(HB_KEY, _hb(10 + i), HB_TYPE, 0)
    assert ctx.counters["mcap_dropped"] == 5
    svc.recorder.close()
    assert len(list(read_messages(svc.recorder.path))) == 2
    assert len(_errors(caplog)) == 1


def test_erofs_in_a_background_flush_is_caught_and_retried(
    monitor, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The failing fsync happens on the recorder's flush thread (no message in flight): the
    monitor's loop notices, logs once, and its periodic retry opens a new segment."""
    svc, ctx = monitor, monitor.ctx
    monkeypatch.setattr(monitor_mod, "RETRY_S", 0.2)
    rec = svc.recorder.recorder
    rec.flush_interval_s = 0.05
    failing = threading.Event()

    def read_only(fd: int) -> None:
        failing.set()
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(recorder_mod.os, "fsync", read_only)
    runner = threading.Thread(target=svc.run, daemon=True)
    with caplog.at_level(logging.INFO, logger="dagcraft.monitor"):
        svc.recorder.recorder.write(HB_KEY, HB_TYPE, _hb(0))  # raw write: the flush fails later
        runner.start()
        assert wait_for(lambda: ctx.counters.get("mcap_disk_errors") == 1, 10.0, 0.05)
        assert ctx.state == pb.Heartbeat.STATE_DEGRADED
        monkeypatch.setattr(recorder_mod.os, "fsync", lambda fd: None)  # writable again
        assert wait_for(lambda: svc.disk_error is None, 10.0, 0.05)
        ctx.stop.set()
        runner.join(5.0)
    assert failing.is_set() and not runner.is_alive()
    errors = _errors(caplog)
    assert len(errors) == 1 and "EROFS" in errors[0].getMessage()
    assert svc.recorder.path.name == "segment-001.mcap"
    assert "recording resumed" in caplog.text
