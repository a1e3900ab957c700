"""Soak benchmark: the full service stack (``dagcraft up``) for a bounded time, on 127.0.0.1.

Samples the resident memory (VmRSS) of every service process at intervals, stops the run
cleanly (SIGTERM to the launcher: services stop, the monitor last, after draining), then
compares, per reliable topic key, the messages each publisher says it sent (the ``published_<topic>``
counters of its last heartbeat, the STOPPING one sent after its last publish) with the messages
in the MCAP recording. Prints one JSON object: minutes, messages published / recorded / lost
per reliable topic, RSS first / max / last per service, memory growth.

    python scripts/soak.py --minutes 3 [--config configs/hrl_oracle.yaml] [--json out.json]

A benchmark, not a test: it prints numbers (docs/reliability.md records them).
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from dagcraft import topics
from dagcraft.proto import pb
from dagcraft.services.monitor.recorder import decode, read_messages

_UP_PID = re.compile(r"dagcraft\.launch: (\S+) is up \(pid (\d+)\)")
RELIABLE = [t for t in topics.TOPICS if t.reliable and t.name != "control"]


def rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def soak(minutes: float, config: str, run_dir: Path, sample_s: float = 5.0) -> dict:
    cmd = [sys.executable, "-m", "dagcraft.cli", "up", "--config", config, "--run-dir",
           str(run_dir), "--run-id", "soak", "--total-steps", str(10**12)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    rss: dict[str, list[int]] = collections.defaultdict(list)
    try:
        deadline = time.monotonic() + 120
        while "sim-0 is up" not in "".join(lines):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("the stack did not come up:\n" + "".join(lines)[-3000:])
            time.sleep(0.2)
        pids = {k: int(v) for k, v in _UP_PID.findall("".join(lines))}
        end = time.monotonic() + minutes * 60
        while time.monotonic() < end and proc.poll() is None:
            for name, pid in pids.items():
                kib = rss_kib(pid)
                if kib is not None:
                    rss[name].append(kib)
            time.sleep(sample_s)
        crashed = proc.poll()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(60)
    text = "".join(lines)
    return {"text": text, "rss": dict(rss), "crashed": crashed, "pids": pids}


def count(run_dir: Path) -> dict:
    """Published (last heartbeat counters of each sender) vs recorded, per reliable topic."""
    recorded: collections.Counter = collections.Counter()
    last_hb: dict[str, pb.Heartbeat] = {}
    for seg in sorted(run_dir.glob("segment-*.mcap")):
        for r in read_messages(seg):
            topic = topics.topic_of(r.key)
            if topic is None:
                continue
            msg = decode(r)
            if topic.name == "heartbeat":
                last_hb[msg.service] = msg
            elif topic.reliable:
                recorded[(msg.header.sender, topic.name)] += 1
    out = {}
    for service, hb in sorted(last_hb.items()):
        for t in RELIABLE:
            sent = hb.counters.get(f"published_{t.name}", 0)
            got = recorded.get((service, t.name), 0)
            if sent or got:
                out[f"{service}/{t.name}"] = {"published": sent, "recorded": got,
                                              "lost": sent - got}  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=3.0)
    p.add_argument("--config", default="configs/hrl_oracle.yaml")
    p.add_argument("--sample-s", type=float, default=5.0)
    p.add_argument("--json", help="also write the result here")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="dagcraft-soak-") as tmp:
        run_dir = Path(tmp) / "run"
        t0 = time.time()
        r = soak(args.minutes, args.config, run_dir, args.sample_s)
        counts = count(run_dir)
        updates = len(re.findall(r"learner: .*\| lag", r["text"]))
    memory = {
        name: {"first_mib": v[0] / 1024, "max_mib": max(v) / 1024, "last_mib": v[-1] / 1024,
               "growth_mib": (v[-1] - v[0]) / 1024, "samples": len(v)}
        for name, v in r["rss"].items() if v
    }  # fmt: skip
    result = {
        "date": time.strftime("%Y-%m-%d %H:%M", time.localtime(t0)),
        "minutes": args.minutes,
        "config": args.config,
        "crashed_exit_code": r["crashed"],
        "updates_logged": updates,
        "tracebacks": r["text"].count("Traceback (most recent call last)"),
        "messages": counts,
        "published_total": sum(c["published"] for c in counts.values()),
        "lost_total": sum(c["lost"] for c in counts.values()),
        "memory": memory,
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0 if result["lost_total"] == 0 and r["crashed"] is None else 1


if __name__ == "__main__":
    sys.exit(main())
