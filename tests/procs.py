"""Process helpers shared by the tests that start `dagcraft up` as a subprocess."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

from dagcraft.launch import terminate


def services_of(run_dir: Path) -> list[int]:
    """Pids of the dagcraft service processes of this test's run: their command line names the
    test's own (unique) run directory, so nobody else's process is ever touched."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if any(a.startswith(b"dagcraft.services.") for a in argv) and str(run_dir).encode() in argv:
            pids.append(int(entry.name))
    return pids


def reap(proc: subprocess.Popen, run_dir: Path, grace_s: float = 20.0) -> None:
    """Stop a launcher that is still running (SIGTERM: it stops its services first). Only when
    it had to be killed may its services outlive it (they run in sessions of their own): those
    are killed by pid."""
    terminate(proc, grace_s)
    for pid in services_of(run_dir):
        os.kill(pid, signal.SIGKILL)
