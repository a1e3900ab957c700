"""Soak benchmark: the full service stack (``dagcraft up``) for a bounded time, on 127.0.0.1.

Samples the resident memory (VmRSS) of every service process at intervals, stops the run
cleanly (SIGTERM to the launcher: services stop, the monitor last, after draining), then
compares, per reliable topic key, the messages each publisher says it sent (the
``published_<topic>`` counters of its last heartbeat, the STOPPING one sent after its
subscriptions closed and its last publish) with the messages in the MCAP recording. Returns
one JSON-able dict: minutes, messages published / recorded / lost per reliable topic, RSS
first / max / last per service, and the max of each half of the run (a plateau shows as
equal halves; a leak as a second half above the first).

    dagcraft bench soak --minutes 10 [--config configs/hrl_oracle.yaml] [--json]
    python scripts/soak.py --minutes 3            # the same

A benchmark, not a test: it prints numbers (docs/reliability.md records them).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from dagcraft import topics
from dagcraft.launch import terminate
from dagcraft.proto import pb
from dagcraft.service import rss_kib
from dagcraft.services.monitor.recorder import decode, info, read_messages, recover

_UP_PID = re.compile(r"dagcraft\.launch: (\S+) is up \(pid (\d+)\)")
RELIABLE = [t for t in topics.TOPICS if t.reliable and t.name not in ("control", "heartbeat")]


def run_stack(minutes: float, config: str, run_dir: Path, sample_s: float = 5.0,
              ready_timeout_s: float = 180.0) -> dict[str, Any]:  # fmt: skip
    """Run ``dagcraft up`` for ``minutes``, sampling every service's RSS; stop it cleanly."""
    cmd = [sys.executable, "-m", "dagcraft.cli", "up", "--config", config, "--run-dir",
           str(run_dir), "--run-id", "soak", "--total-steps", str(10**12)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    rss: dict[str, list[tuple[float, int]]] = collections.defaultdict(list)
    pids: dict[str, int] = {}
    crashed = None
    try:
        deadline = time.monotonic() + ready_timeout_s
        while "sim-0 is up" not in "".join(lines):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("the stack did not come up:\n" + "".join(lines)[-3000:])
            time.sleep(0.2)
        pids = {k: int(v) for k, v in _UP_PID.findall("".join(lines))}
        t0 = time.monotonic()
        end = t0 + minutes * 60
        while time.monotonic() < end and proc.poll() is None:
            for name, pid in pids.items():
                kib = rss_kib(pid)
                if kib is not None:
                    rss[name].append((time.monotonic() - t0, kib))
            time.sleep(sample_s)
        crashed = proc.poll()
    finally:
        terminate(proc, 90)
    return {"text": "".join(lines), "rss": dict(rss), "crashed": crashed, "pids": pids}


def count(run_dir: Path) -> dict[str, dict[str, int]]:
    """Per reliable topic: published (each process incarnation's last heartbeat counter, summed;
    one incarnation per service in a soak, several after restarts in `bench chaos`) vs
    recorded (a segment whose monitor was killed is recovered first). A SIGKILLed process's
    last heartbeat is up to ``heartbeat_s`` old, so what it published after it shows as
    ``extra``; what was in flight when it died, or published while no router was up, as
    ``lost``."""
    recorded: collections.Counter = collections.Counter()
    last_hb: dict[tuple[str, int], pb.Heartbeat] = {}
    for seg in sorted(run_dir.glob("segment-*.mcap")):
        if not info(seg)["indexed"]:  # its monitor was killed: what it flushed is read
            fixed = run_dir / "recovered" / seg.name
            fixed.parent.mkdir(exist_ok=True)
            recover(seg, fixed)
            seg = fixed
        for r in read_messages(seg):
            topic = topics.topic_of(r.key)
            if topic is None:
                continue
            msg = decode(r)
            if topic.name == "heartbeat":
                last_hb[(msg.service, msg.pid)] = msg
            elif topic.reliable:
                recorded[(msg.header.sender, topic.name)] += 1
    published: collections.Counter = collections.Counter()
    for (service, _pid), hb in last_hb.items():
        for t in RELIABLE:
            published[(service, t.name)] += hb.counters.get(f"published_{t.name}", 0)
    out = {}
    for key in sorted(set(published) | set(recorded)):
        sent, got = published[key], recorded[key]
        if sent or got:
            out[f"{key[0]}/{key[1]}"] = {"published": sent, "recorded": got,
                                         "lost": max(0, sent - got), "extra": max(0, got - sent)}  # fmt: skip
    return out


def slope_mib_per_h(points: list[tuple[float, int]]) -> float | None:
    """Least-squares slope of RSS (KiB samples at seconds) in MiB per hour; None if < 3."""
    if len(points) < 3:
        return None
    ts = [t for t, _ in points]
    ks = [k / 1024 for _, k in points]
    mt, mk = sum(ts) / len(ts), sum(ks) / len(ks)
    var = sum((t - mt) ** 2 for t in ts)
    if var == 0:
        return None
    return round(sum((t - mt) * (k - mk) for t, k in zip(ts, ks, strict=True)) / var * 3600, 2)


def memory_summary(samples: dict[str, list[tuple[float, int]]],
                   warmup_frac: float = 0.25) -> dict[str, dict[str, Any]]:  # fmt: skip
    """Per service: first/max/last RSS, the max of each half, and the slope after warm-up
    (the first ``warmup_frac`` of the run left out: caches, allocator arenas, the bf16 kernel
    cache fill then): flat memory is a slope near 0 MiB/h."""
    out = {}
    for name, v in samples.items():
        if not v:
            continue
        kib = [k for _, k in v]
        end_t = v[-1][0]
        after = [(t, k) for t, k in v if t >= warmup_frac * end_t]
        half = len(kib) // 2 or 1
        out[name] = {
            "first_mib": round(kib[0] / 1024, 1),
            "max_mib": round(max(kib) / 1024, 1),
            "last_mib": round(kib[-1] / 1024, 1),
            "growth_mib": round((kib[-1] - kib[0]) / 1024, 1),
            "max_first_half_mib": round(max(kib[:half]) / 1024, 1),
            "max_second_half_mib": round(max(kib[half:] or kib) / 1024, 1),
            "slope_after_warmup_mib_per_h": slope_mib_per_h(after),
            "warmup_s": round(warmup_frac * end_t),
            "samples": len(kib),
        }
    return out


def soak(minutes: float = 3.0, config: str = "configs/hrl_oracle.yaml", sample_s: float = 5.0,
         log_file: str | None = None) -> dict[str, Any]:  # fmt: skip
    """Run the soak in a temporary run directory; the figures docs/reliability.md records."""
    started = time.time()
    with tempfile.TemporaryDirectory(prefix="dagcraft-soak-") as tmp:
        run_dir = Path(tmp) / "run"
        r = run_stack(minutes, config, run_dir, sample_s)
        counts = count(run_dir)
        segs = [info(seg) for seg in sorted(run_dir.glob("segment-*.mcap"))]
    if log_file:
        Path(log_file).write_text(r["text"])
    return {
        "date": time.strftime("%Y-%m-%d %H:%M", time.localtime(started)),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "minutes": minutes,
        "config": config,
        "crashed_exit_code": r["crashed"],
        "updates_logged": len(re.findall(r"learner: .*\| lag", r["text"])),
        "tracebacks": r["text"].count("Traceback (most recent call last)"),
        "segments": len(segs),
        # what the monitor's MCAP writer indexes in memory until a segment closes: one entry
        # per chunk (docs/reliability.md, "One hour with one minibatch shape and rotating
        # segments")
        "recording": {
            "bytes": sum(i["file_size"] for i in segs),
            "chunks": sum(i["chunks"] for i in segs),
        },
        "messages": counts,
        "published_total": sum(c["published"] for c in counts.values()),
        "lost_total": sum(c["lost"] for c in counts.values()),
        "memory": memory_summary(r["rss"]),
        "rss_series_mib": {
            n: [[round(t), round(k / 1024)] for t, k in v] for n, v in r["rss"].items()
        },
    }


def ok(result: dict[str, Any]) -> bool:
    return result["lost_total"] == 0 and result["crashed_exit_code"] is None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, default=3.0)
    p.add_argument("--config", default="configs/hrl_oracle.yaml")
    p.add_argument("--sample-s", type=float, default=5.0, help="seconds between RSS samples")
    p.add_argument("--log", default=None, help="also write the stack's log here")


def run_from_args(args: argparse.Namespace, json_out: str | bool | None = None) -> int:
    """Run and print: JSON on one line when ``json_out is True``, indented otherwise; a path
    also gets the JSON written to it. Exit status 0 when nothing was lost and nothing crashed."""
    result = soak(args.minutes, args.config, args.sample_s, args.log)
    text = json.dumps(result) if json_out is True else json.dumps(result, indent=2)
    print(text)
    if isinstance(json_out, str):
        Path(json_out).write_text(json.dumps(result, indent=2) + "\n")
    return 0 if ok(result) else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    p.add_argument("--json", help="also write the result here")
    args = p.parse_args(argv)
    return run_from_args(args, args.json)


if __name__ == "__main__":
    sys.exit(main())
