"""Health from heartbeats, for what cannot read the bus: a container's healthcheck.

A service given a health directory (``--health-dir`` or ``$DAGCRAFT_HEALTH_DIR``) writes
``<dir>/<service>.json`` each time it sends a heartbeat (every ``heartbeat_s``): the service's
name, pid, state and the wall time. The first heartbeat goes out once the service's
subscriptions are declared (``ServiceContext.ready``), so a file that exists says "subscribed";
one that stays fresh says "the heartbeat thread runs". ``dagcraft health --service NAME``
reads it: exit 0 when it is younger than ``--max-age`` seconds and the service is not
stopping, else 1 with the reason. docker-compose.yml's healthchecks run it, so ``depends_on:
{monitor: {condition: service_healthy}}`` waits for the monitor's subscriptions (the recording
then holds every message), as ``dagcraft up`` waits for the first heartbeat.

Plain files, no bus: a healthcheck runs every few seconds and must stay cheap (this module
imports nothing heavy).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

ENV = "DAGCRAFT_HEALTH_DIR"
STOPPING = "stopping"


def health_file(directory: str | os.PathLike[str], service: str) -> Path:
    return Path(directory) / f"{service}.json"


def write(directory: str | os.PathLike[str], service: str, *, state: str, pid: int,
          policy_version: int = 0, now: float | None = None) -> Path:  # fmt: skip
    """Write ``<directory>/<service>.json`` atomically (a reader never sees half a file)."""
    path = health_file(directory, service)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{pid}.tmp")
    record = {"service": service, "pid": pid, "state": state, "policy_version": policy_version,
              "time": time.time() if now is None else now}  # fmt: skip
    tmp.write_text(json.dumps(record) + "\n")
    os.replace(tmp, path)
    return path


def check(directory: str | os.PathLike[str], service: str, *, max_age_s: float = 10.0,
          now: float | None = None) -> tuple[bool, str]:  # fmt: skip
    """``(healthy, why)`` from the service's last heartbeat file."""
    path = health_file(directory, service)
    try:
        record = json.loads(path.read_text())
        stamp, state = float(record["time"]), str(record["state"])
    except FileNotFoundError:
        return False, f"{service}: no heartbeat yet ({path} does not exist)"
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return False, f"{service}: unreadable heartbeat file {path}: {exc}"
    age = (time.time() if now is None else now) - stamp
    if state == STOPPING:
        return False, f"{service}: stopping (heartbeat {age:.1f} s ago)"
    if age > max_age_s:
        return False, f"{service}: last heartbeat {age:.1f} s ago (more than {max_age_s:g} s)"
    return True, f"{service}: {state}, heartbeat {age:.1f} s ago (pid {record.get('pid')})"
