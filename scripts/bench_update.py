"""Where the MAPPO update's time goes, and what each change to it buys (issue 21).

Trains ``--warm`` updates of a config in process (so the rollouts are a real run's), keeps the
last ``--rollouts`` of them, then times ``MAPPOLearner.update`` on copies of the same learner
for each variant, interleaved ``--repeats`` times (ratios within one run, never across runs),
and prints one JSON object. The target-KL guard is off, so every update runs all its epochs,
as an update on a fresh rollout does (the guard fires on ~1-2% of updates in training).
Variants change one thing each (see ``VARIANTS``); a variant whose setting the installed torch
refuses is reported as such.

    python scripts/bench_update.py --config configs/hrl_oracle.yaml --json
"""

from __future__ import annotations

import argparse
import copy
import json
import time

import torch

from dagcraft.bench import machine
from dagcraft.config import load_config
from dagcraft.train import build_trainer

#: name -> PPO settings that differ from the config's (the learner reads them at construction)
VARIANTS: dict[str, dict] = {
    "default": {},
    "tanh_torch": {"activation": "tanh_torch"},  # torch.tanh instead of the sigmoid form
    "bf16_off": {"bf16": "off"},
    "adam_foreach": {"adam": "foreach"},  # multi-tensor Adam and clip
    "adam_fused": {"adam": "fused"},  # one fused Adam kernel, foreach clip
    "compile": {"compile": True},  # torch.compile of the minibatch loss (needs a C++ compiler)
    "compile_tanh_torch": {"compile": True, "activation": "tanh_torch"},  # Inductor's own tanh
    "fused": {"fused": True},  # one fused MLP node per network (oneDNN linear + tanh)
    "fused_bf16_off": {"fused": True, "bf16": "off"},
    "fused_adam_fused": {"fused": True, "adam": "fused"},  # one Adam kernel on the flat buffer
    "fused_adam_foreach": {"fused": True, "adam": "foreach"},
}


def _learner_with(trainer, settings: dict):
    cfg = copy.deepcopy(trainer.cfg.ppo)
    for k, v in settings.items():
        setattr(cfg, k, v)
    learner = type(trainer.learner)(trainer.spec, cfg, obs_mode=trainer.learner.obs_mode, seed=0)
    learner.load_state_dict(copy.deepcopy(trainer.learner.state_dict()))
    return learner


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/hrl_oracle.yaml")
    p.add_argument("--warm", type=int, default=20, help="updates trained first")
    p.add_argument("--rollouts", type=int, default=4)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: config)")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    cfg = load_config(args.config)
    cfg.run_dir = "runs/bench_update"
    cfg.stop_at_goal_rate = None
    # the timed updates replay the same rollouts, which grow stale: with the guard on, they
    # would stop at their first minibatch, not run the epochs a fresh rollout runs
    cfg.ppo.target_kl = None
    trainer = build_trainer(cfg)
    if args.threads:
        torch.set_num_threads(args.threads)
    rollouts = []
    for _ in range(args.warm):
        rollouts.append(trainer.sim.worker.collect())
        trainer.learner.update(rollouts[-1])
        rollouts = rollouts[-args.rollouts :]
    steps = sum(int(ro.real_steps()) for ro in rollouts)

    names = [v for v in args.variants.split(",") if v]
    learners, refused, warmup = {}, {}, {}
    for name in names:
        try:
            learners[name] = _learner_with(trainer, VARIANTS[name])
            t0 = time.perf_counter()
            learners[name].update(rollouts[0])  # warm-up: kernel caches, the compile
            warmup[name] = time.perf_counter() - t0
        except (RuntimeError, ValueError, TypeError) as exc:
            refused[name] = str(exc)
    seconds = {name: [] for name in learners}
    for _ in range(args.repeats):
        for name, learner in learners.items():
            t0 = time.perf_counter()
            for ro in rollouts:
                learner.update(ro)
            seconds[name].append(time.perf_counter() - t0)
    base = names[0] if names[0] in learners else None
    out = {
        "benchmark": "update_variants",
        "config": args.config,
        "torch_threads": torch.get_num_threads(),
        "rollouts": len(rollouts),
        "env_steps": steps,
        "variants": {
            name: {
                "update_only_env_steps_per_s": round(steps / min(s)),
                "best_s": round(min(s), 4),
                "all_s": [round(x, 4) for x in s],
                "first_update_s": round(warmup[name], 2),  # with the compile, where there is one
                **({"speedup_vs_" + base: round(min(seconds[base]) / min(s), 3)} if base else {}),
            }
            for name, s in seconds.items()
        },
        "refused": refused,
        "torch": torch.__version__,
        "machine": machine(),
    }
    print(json.dumps(out, indent=None if args.json else 2))
    return out


if __name__ == "__main__":
    main()
