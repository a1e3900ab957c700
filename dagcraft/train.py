"""In-process training: the one place the sim worker, the commander and the learner are wired
together for the fast path (``dagcraft train``). The services wire the same parts over the bus.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dagcraft.config import LLM_BACKENDS, TrainConfig
from dagcraft.services.commander.core import Commander, make_backend
from dagcraft.services.learner.mappo import MAPPOLearner
from dagcraft.services.learner.progress import EpisodeTracker, finish_stats
from dagcraft.services.sim.worker import SimWorker
from dagcraft.world import WorldSpec, load_world
from dagcraft.yamlpos import ConfigError

log = logging.getLogger("dagcraft.train")


@dataclasses.dataclass
class Trainer:
    """The components of an in-process run, wired."""

    cfg: TrainConfig
    spec: WorldSpec
    learner: MAPPOLearner
    worker: SimWorker
    commander: Commander | None
    tracker: EpisodeTracker
    run_dir: Path
    history: list[dict] = dataclasses.field(default_factory=list)
    wall_s: float = 0.0
    board: Any = None  # the Mixing Board (mode "mixing"): weights and lambda_t after each update

    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    def save(self) -> Path:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.checkpoint_path.with_suffix(".tmp")
        torch.save(
            {
                "config": dataclasses.asdict(self.cfg),
                "learner": self.learner.state_dict(),
                "worker": self.worker.state_dict(),
                "tracker": self.tracker.state_dict(),
                "commander": dict(self.commander.counters) if self.commander else {},
                "wall_s": self.wall_s,
                "history_len": len(self.history),
            },
            tmp,
        )
        os.replace(tmp, self.checkpoint_path)  # atomic: a crash never leaves half a checkpoint
        return self.checkpoint_path

    def load(self, path: Path | None = None) -> None:
        state = torch.load(path or self.checkpoint_path, weights_only=False)
        self.learner.load_state_dict(state["learner"])
        self.worker.load_state_dict(state["worker"])
        self.tracker.load_state_dict(state["tracker"])
        if self.commander is not None:
            self.commander.counters.update(state["commander"])
        self.wall_s = state["wall_s"]

    def _mixing_update(self, stats: dict, ro) -> dict:
        """After a PPO update: the Mixing Board sees the stats; its weights and lambda_t reach the
        planner and the shaping at this update boundary (thesis 5.7)."""
        real = ro.masks
        out = self.board.on_update(
            update=stats["update"],
            completion=stats["completion"],
            td_mean=[float(x) for x in stats["td_error_mean"]],
            td_var=float(np.mean(stats["td_error_var"])),
            mean_env_reward=float(ro.env_rewards[real].mean()) if real.any() else 0.0,
        )
        self.worker.set_weights(np.asarray(self.board.weights))
        self.worker.shaping_lambda = float(out["lambda"])
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in out.items()}

    def step(self) -> dict[str, Any]:
        """One update: collect a rollout, train on it, gather the statistics."""
        t0 = time.perf_counter()
        ro = self.worker.collect()
        t1 = time.perf_counter()
        stats = self.learner.update(ro)
        self.worker.policy_version = self.learner.version
        for name, step in self.worker.first_reach.items():
            self.tracker.first_reach.setdefault(name, step)
        dt = time.perf_counter() - t0
        self.wall_s += dt
        finish_stats(stats, self.tracker, ro, self.worker.env_steps, dt, self.wall_s)
        if self.board is not None:
            stats["mixing"] = self._mixing_update(stats, ro)
        stats.update(
            rollout_seconds=t1 - t0,
            llm_queries=self.worker.controller.counters["queries"],
            staleness_resets=self.worker.controller.counters["stale"],
        )
        if self.commander is not None and self.commander.backend.counters:
            stats["commander"] = dict(self.commander.backend.counters)  # LLM calls, not requests
        self.history.append(stats)
        return stats


def build_trainer(cfg: TrainConfig, spec: WorldSpec | None = None) -> Trainer:
    cfg.validate()
    spec = spec or load_world(cfg.world)
    torch.set_num_threads(cfg.ppo.torch_threads)
    obs_mode = "mixing" if cfg.mode == "mixing" else "hrl"
    learner = MAPPOLearner(spec, cfg.ppo, obs_mode=obs_mode, seed=cfg.seed)
    worker = SimWorker(spec, cfg, actor=learner.actor)  # in process: acts with the learner's actor
    commander = None
    if cfg.mode == "hrl" and cfg.commander.backend != "none":
        commander = Commander(spec, make_backend(cfg.commander.backend, spec, cfg))
        worker.answer = _direct_answer(commander)
    board = None
    if cfg.mode == "mixing":
        from dagcraft.services.commander.mixing import MixingBoard

        name = cfg.commander.backend
        backend = make_backend(name, spec, cfg) if name in ("scripted", *LLM_BACKENDS) else None
        board = MixingBoard(spec, cfg.mixing, backend=backend)
        try:
            board.schedule_shift(cfg.shift.at_update, cfg.shift.aliases, query=cfg.shift.query)
        except ValueError as exc:  # a typo fails now, not 500 updates into the run
            raise ConfigError(f"config: shift: {exc}") from None
        worker.set_weights(np.asarray(board.weights))
    run_dir = Path(cfg.run_dir or Path("runs") / cfg.name)
    tracker = EpisodeTracker(spec, cfg.stats_window)
    return Trainer(cfg, spec, learner, worker, commander, tracker, run_dir, board=board)


def _direct_answer(commander: Commander):
    def answer(req):
        ans = commander.answer(
            req.env_ids, req.request_ids, req.bits, req.options, req.triggers, req.ages
        )
        return ans.env_ids, ans.request_ids, ans.options

    return answer


def summary_line(s: dict, spec: WorldSpec) -> str:
    comp = " ".join(f"{name[:4]}:{s['completion'][name]:.0%}" for name in spec.topo_order)
    return (
        f"upd {s['update']:4d} | steps {s['env_steps'] / 1e6:6.2f}M | {s['env_steps_per_s'] / 1e3:5.1f}k sps | "
        f"{comp} | kl {s['approx_kl_max']:.4f}{' STOP' if s['early_stop'] else ''}"
    )


def train(
    cfg: TrainConfig,
    *,
    resume: bool = False,
    progress: bool = True,
    max_updates: int | None = None,
    callback: Callable[[Trainer, dict], bool | None] | None = None,
    setup: Callable[[Trainer], None] | None = None,
    tensorboard: str | Path | None = None,
) -> Trainer:
    """Train until ``cfg.total_steps`` env steps (or ``max_updates``, or the callback returns
    True). Writes ``stats.jsonl`` and checkpoints under the run directory. ``setup`` sees the
    wired trainer before the first update (the experiment runner hooks its MCAP recording in).
    ``tensorboard``: also write every update's statistics as TensorBoard scalars there."""
    trainer = build_trainer(cfg)
    if setup is not None:
        setup(trainer)
    if resume:
        if not trainer.checkpoint_path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {trainer.checkpoint_path}")
        trainer.load()
        log.info("resumed from %s at update %d (policy version %d, %d env steps)",
                 trainer.checkpoint_path, trainer.learner.updates, trainer.learner.version,
                 trainer.worker.env_steps)  # fmt: skip
    trainer.run_dir.mkdir(parents=True, exist_ok=True)
    stats_file = (trainer.run_dir / "stats.jsonl").open("a" if resume else "w")
    board = None
    if tensorboard is not None:
        from dagcraft.metrics import TensorBoardLogger

        board = TensorBoardLogger(tensorboard)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.total_steps, initial=trainer.worker.env_steps, unit="step", unit_scale=True,
                   dynamic_ncols=True, leave=False)  # fmt: skip
    done_updates = 0
    try:
        while trainer.worker.env_steps < cfg.total_steps:
            before = trainer.worker.env_steps
            s = trainer.step()
            done_updates += 1
            stats_file.write(json.dumps(s) + "\n")
            if board is not None:
                board.log(s)
            if bar is not None:
                bar.update(trainer.worker.env_steps - before)
            if s["update"] % cfg.log_every == 0:
                log.info("%s", summary_line(s, trainer.spec))
            if cfg.checkpoint_every and s["update"] % cfg.checkpoint_every == 0:
                trainer.save()
            if (
                cfg.stop_at_gold_rate is not None
                and trainer.tracker.full()
                and s["goal_success_rate"] >= cfg.stop_at_gold_rate
            ):
                break
            if callback is not None and callback(trainer, s):
                break
            if max_updates is not None and done_updates >= max_updates:
                break
    finally:
        stats_file.close()
        if board is not None:
            board.close()
        if bar is not None:
            bar.close()
    trainer.save()
    if trainer.commander is not None:  # an LLM backend persists its cache
        trainer.commander.backend.close()
    if trainer.board is not None:
        trainer.board.close()
    return trainer


def evaluate(trainer: Trainer, episodes: int = 1000, seed: int = 12345) -> dict[str, Any]:
    """Freeze the policy and run ``episodes`` fresh episodes, one per env, so that short
    (successful) episodes are not over-counted; returns the goal rate and per-subtask completion."""
    cfg = dataclasses.replace(trainer.cfg, num_envs=episodes, seed=seed)
    worker = SimWorker(trainer.spec, cfg, actor=trainer.learner.actor, seed=seed)
    if trainer.commander is not None:  # a commander of its own: the run's counters stay the run's
        worker.answer = _direct_answer(Commander(trainer.spec, trainer.commander.backend))
    if trainer.board is not None:  # the Mixing Board's current weights pick the goals
        worker.set_weights(np.asarray(trainer.board.weights))
    first = np.full(episodes, -1, np.int64)
    while (first < 0).any():
        ro = worker.collect(num_steps=64)
        # episodes are listed in (step, env) order of completion
        order = np.concatenate([np.flatnonzero(ro.dones[t]) for t in range(ro.num_steps)])
        for env, bits in zip(order, ro.episodes["final_bits"], strict=True):
            if first[env] < 0:
                first[env] = bits
    spec, goal = trainer.spec, trainer.tracker.goal_bit
    rates = {
        s.name: float(((first >> spec.item_index[s.produces]) & 1).mean()) for s in spec.subtasks
    }
    return {
        "episodes": episodes,
        "goal_rate": float(((first & goal) == goal).mean()),
        "completion": rates,
    }
