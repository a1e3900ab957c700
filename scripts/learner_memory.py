"""The learner's memory when the number of paused transitions changes every update (issue 23).

In services mode an env pauses while its commander query is in flight, so every rollout has a
different count of real transitions. This replays one real rollout of ``--config`` through
``MAPPOLearner.update`` ``--updates`` times, pausing a random share (0 to ``--max-paused``) of
its transitions each time, and prints the process's RSS every ``--every`` updates and its slope
over the second half, as one JSON object (the target-KL guard is off, so every update runs all
its epochs on the stale rollout). A benchmark, not a test: it prints numbers
(docs/reliability.md records them). Run it once per code version to compare, one at a time.

    python scripts/learner_memory.py --updates 300 --json
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from dagcraft.config import load_config
from dagcraft.train import build_trainer


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/hrl_oracle.yaml")
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--every", type=int, default=10)
    p.add_argument("--max-paused", type=float, default=0.3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    cfg = load_config(args.config)
    cfg.run_dir = "runs/learner_memory"
    cfg.stop_at_goal_rate = None
    cfg.ppo.target_kl = None  # the replayed rollout grows stale: every epoch runs regardless
    trainer = build_trainer(cfg)
    trainer.step()  # one real rollout and update: the learner and the sim are warm
    ro = trainer.worker.collect()  # the rollout replayed below
    learner, rng = trainer.learner, np.random.default_rng(args.seed)
    series, t0 = [], time.perf_counter()
    for k in range(args.updates):
        ro.masks = rng.random(ro.masks.shape) >= rng.uniform(0.0, args.max_paused)
        learner.update(ro)
        if k % args.every == 0 or k == args.updates - 1:
            series.append((k, round(rss_mib(), 1)))
    half = [s for s in series if s[0] >= args.updates // 2]
    slope = np.polyfit([s[0] for s in half], [s[1] for s in half], 1)[0] if len(half) > 1 else 0
    out = {
        "config": args.config,
        "updates": args.updates,
        "max_paused": args.max_paused,
        "bf16": learner.bf16,
        "torch_threads": torch.get_num_threads(),
        "seconds": round(time.perf_counter() - t0, 1),
        "rss_first_mib": series[0][1],
        "rss_last_mib": series[-1][1],
        "rss_max_mib": max(s[1] for s in series),
        "slope_second_half_mib_per_100_updates": round(float(slope) * 100, 2),
        "rss_series_mib": series,
    }
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            if k != "rss_series_mib":
                print(f"{k:40s} {v}")
    return out


if __name__ == "__main__":
    main()
