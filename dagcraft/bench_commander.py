"""``dagcraft bench commander``: how many LLM calls an HRL run needs, and how fast they are.

1. The request stream of an HRL run to 90% goal: read from an MCAP recording's inventory reports
   (``--recording``), or made by training HRL with the oracle commander in process, tapping every
   request batch the sims send (the run stops at 90% goal). Saved as ``requests.npz`` for reuse.
2. The stream replayed, batch by batch in order, through the commander (dedup per batch) and the
   chosen backend (its LRU cache across batches), as a training run would. Printed: decisions/s,
   backend-call latency p50/p99, cache hit rate, backend calls against the thesis's 12,752-14,036
   (Table 9), and the distinct canonical prompts (the calls a perfect cache needs).

The oracle-driven stream is the thesis's situation: the states an HRL run visits once its agents
are competent. An LLM in the loop visits other states too (its own mistakes); the HRL training
runs with the LLM commander (docs/benchmarks.md) count those.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

THESIS_QUERIES = (12_752, 14_036)


def record_requests(config: str, *, max_steps: int, out: Path, seed: int = 0) -> Path:
    """Train HRL + oracle to 90% Gold, saving every request batch the sims sent."""
    from dagcraft.config import load_config
    from dagcraft.train import train
    from dagcraft.transport import Tap

    cfg = load_config(config)
    cfg.seed, cfg.total_steps, cfg.stop_at_goal_rate = seed, max_steps, 0.9
    cfg.commander.backend = "oracle"
    cfg.run_dir = str(out.parent / "train")
    batches: list[dict] = []

    def keep(topic, report, parts) -> None:  # every inventory report the sims send
        r = report.requests
        batches.append({"bits": r.bits.copy(), "options": r.options.copy(),
                        "triggers": r.triggers.copy()})  # fmt: skip

    trainer = train(cfg, progress=False, sinks=[Tap(keep, "inventory")])
    goal = trainer.tracker.goal_rate()
    out.parent.mkdir(parents=True, exist_ok=True)
    sizes = np.array([len(b["bits"]) for b in batches])
    np.savez_compressed(
        out, sizes=sizes, env_steps=trainer.learner_driver.env_steps, goal=goal,
        bits=np.concatenate([b["bits"] for b in batches]),
        options=np.concatenate([b["options"] for b in batches]),
        triggers=np.concatenate([b["triggers"] for b in batches]),
    )  # fmt: skip
    return out


def requests_from_recording(path: str, spec) -> list[dict]:
    """Request batches from the inventory reports of an MCAP recording."""
    from dagcraft import codec, topics
    from dagcraft.services.monitor.recorder import decode, read_messages

    out = []
    for rec in read_messages(path):
        if rec.message_type == topics.INVENTORY.message:
            r = codec.report_from_msg(decode(rec), spec).requests
            out.append({"bits": r.bits, "options": r.options, "triggers": r.triggers})
    return out


def load_requests(path: Path) -> tuple[list[dict], dict]:
    z = np.load(path)
    ends = np.cumsum(z["sizes"])
    starts = ends - z["sizes"]
    batches = [{k: z[k][a:b] for k in ("bits", "options", "triggers")} for a, b in zip(starts, ends, strict=True)]  # fmt: skip
    rate = z["goal"] if "goal" in z.files else z["gold"]  # (files made before 2026-12-18)
    return batches, {"env_steps": int(z["env_steps"]), "goal_rate": float(rate)}


def bench_commander(
    cfg, batches: list[dict], *, max_seconds: float | None = None
) -> dict[str, Any]:
    """Replay ``batches`` through the commander with ``cfg.commander``'s backend."""
    from dagcraft.services.commander import prompts
    from dagcraft.services.commander.core import Commander, make_backend
    from dagcraft.services.commander.llm import PromptCache
    from dagcraft.world import load_world

    spec = load_world(cfg.world)
    backend = make_backend(cfg.commander.backend, spec, cfg)
    cmd = Commander(spec, backend)
    # distinct canonical prompts over the whole stream: the calls a perfect cache would need
    distinct: set[str] = set()
    for b in batches:
        for bits, opts, trig in zip(b["bits"], b["options"], b["triggers"], strict=True):
            ps = prompts.PromptState(
                int(bits), tuple(int(o) for o in opts), tuple(int(t) for t in trig)
            )
            msgs = prompts.messages(spec, ps, reflection=cfg.hrl.reflection and ps.stale,
                                    stale_steps=cfg.hrl.stale_steps)  # fmt: skip
            distinct.add(PromptCache.key("", msgs))
    requests = sum(len(b["bits"]) for b in batches)
    latencies: list[float] = []
    answered = 0
    t0 = time.perf_counter()
    finished = True
    for b in batches:
        n = len(b["bits"])
        cmd.answer(np.arange(n), np.arange(n), b["bits"], b["options"], b["triggers"])
        answered += n
        for rec in backend.drain_records():
            if not rec.cache_hit and (rec.raw_reply or rec.error.startswith("backend")):
                latencies.append(rec.latency_s)  # a real backend call
        if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
            finished = answered == requests
            break
    wall = time.perf_counter() - t0
    c = backend.counters
    calls = int(c.get("queries", cmd.counters["states"]))
    hits = int(c.get("cache_hits", 0))
    lat = np.array(latencies) if latencies else np.zeros(1)
    backend.close()
    return {
        "benchmark": "commander",
        "backend": cfg.commander.backend,
        "model": backend.model,
        "requests": requests,
        "requests_answered": answered,
        "finished": finished,
        "distinct_states_asked": cmd.counters["states"],
        "distinct_prompts_in_stream": len(distinct),
        "backend_calls": calls,
        "cache_hits": hits,
        "cache_hit_rate": hits / max(int(c.get("decisions", 0)), 1),
        "fallbacks": int(c.get("fallbacks", 0)),
        "parse_failures": int(c.get("parse_failures", 0)),
        "decisions_per_s": answered / wall if wall > 0 else float("inf"),
        "latency_p50_s": float(np.percentile(lat, 50)),
        "latency_p99_s": float(np.percentile(lat, 99)),
        "wall_s": wall,
        "thesis_queries": list(THESIS_QUERIES),
        "calls_vs_thesis_pct": 100.0 * calls / THESIS_QUERIES[0],
    }
