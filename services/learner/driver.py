"""The learner role's loop, written once for both transports.

A :class:`LearnerDriver` waits for one rollout from every sim worker, runs a MAPPO update on
them, and publishes the new policy (version + 1) and the update's statistics. It owns the run's
progress: env steps, completion rates over the last finished episodes, first-reach steps (exact
to the env step, from each rollout's ``first_gain``), ``stats.jsonl``, TensorBoard scalars, the
checkpoint and the end of the run (the env-step budget, or ``stop_at_goal_rate``), which it
announces with a Stop on the control topic.

Inbound: :meth:`on_rollout` (any thread), :meth:`on_weights` (Mixing runs: the weights in force,
for TensorBoard). Outbound: WORLD once, POLICY after every update (and again every
``republish_s`` while it waits, for sims that join late), STATS, CONTROL (Stop).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path

import torch

from dagcraft import topics
from dagcraft.config import CHECKPOINT, TrainConfig
from dagcraft.contracts import PolicyUpdate, Stop, WeightUpdate
from dagcraft.rollout import Rollout, concat_rollouts, first_gain_steps
from dagcraft.services.learner.mappo import MAPPOLearner
from dagcraft.services.learner.progress import EpisodeTracker, finish_stats, summary_line
from dagcraft.world import WorldSpec

log = logging.getLogger("dagcraft.learner")


class LearnerDriver:
    def __init__(self, spec: WorldSpec, cfg: TrainConfig, out, *, workers: int = 1,
                 run_dir: str | Path, tensorboard: str | Path | None = None,
                 republish_s: float = 2.0, extra_state: Callable[[], dict] | None = None,
                 counters: dict | None = None, history_limit: int | None = None):  # fmt: skip
        self.spec, self.cfg, self.out = spec, cfg, out
        self.name = "learner"
        self.workers = workers
        self.run_dir = Path(run_dir)
        self.republish_s = republish_s
        self.extra_state = extra_state
        self.counters = counters if counters is not None else {}
        obs_mode = "mixing" if cfg.mode == "mixing" else "hrl"
        self.learner = MAPPOLearner(spec, cfg.ppo, obs_mode=obs_mode, seed=cfg.seed)
        self.tracker = EpisodeTracker(spec, cfg.stats_window)
        self.env_steps = 0
        self.wall_s = 0.0
        # every update's stats (~4.4 KB each): all of them in process, where the caller reads
        # the run's history at the end; the last ``history_limit`` in a long-running service
        self.history: collections.deque[dict] = collections.deque(maxlen=history_limit)
        self.incarnation = secrets.randbits(63)
        self.inbox: dict[int, collections.deque[Rollout]] = {
            w: collections.deque() for w in range(workers)
        }
        self.cond = threading.Condition()
        self._last = time.perf_counter()
        self._saved_at = time.monotonic()  # (the start counts: the first timed save is later)
        self._stats_file = None
        self._board = None
        self.tensorboard = tensorboard

    # ---- lifecycle -------------------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / CHECKPOINT

    def start(self, *, resume: bool = False) -> dict | None:
        """Load the checkpoint when resuming (returned whole: the composition restores its
        other parts), open the stats file, publish the world and the current policy."""
        state = self.load() if resume else None
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._stats_file = (self.run_dir / "stats.jsonl").open("a" if resume else "w")
        if self.tensorboard is not None:
            from dagcraft.tensorboard import TensorBoardLogger

            self._board = TensorBoardLogger(self.tensorboard)
        self.out.publish(topics.WORLD, self.spec, sender=self.name)
        self.publish_policy()
        self._last = time.perf_counter()
        return state

    def publish_policy(self, waiting_for: tuple[int, ...] = ()) -> None:
        sd = {k: v.detach().clone() for k, v in self.learner.actor.state_dict().items()}
        upd = PolicyUpdate(self.learner.version, sd, self.incarnation, waiting_for)
        self.out.publish(topics.POLICY, upd, sender=self.name)

    @property
    def done(self) -> bool:
        """The env-step budget is spent, or the goal rate of ``stop_at_goal_rate`` reached."""
        rate = self.cfg.stop_at_goal_rate
        reached = rate is not None and self.tracker.full() and self.tracker.goal_rate() >= rate
        return self.env_steps >= self.cfg.total_steps or reached

    def finish(self) -> None:
        """Checkpoint, close the files; when the run is over, tell every role (Stop)."""
        self.save()
        for f in (self._stats_file, self._board):
            if f is not None:
                f.close()
        self._stats_file = self._board = None
        if self.done:
            log.info("training finished: %d env steps, %d updates", self.env_steps,
                     self.learner.updates)  # fmt: skip
            self.out.publish(topics.CONTROL, Stop("training finished"), sender=self.name)

    # ---- inbound -------------------------------------------------------------------------------
    def on_rollout(self, ro: Rollout) -> None:
        if ro.worker not in self.inbox:
            raise ValueError(f"worker {ro.worker} is not one of the {self.workers} expected")
        with self.cond:
            self.inbox[ro.worker].append(ro)
            self.cond.notify_all()

    def on_weights(self, w: WeightUpdate) -> None:
        if self._board is not None:
            self._board.log_weights(w, self.env_steps)

    @property
    def queued(self) -> int:
        with self.cond:
            return sum(len(q) for q in self.inbox.values())

    # ---- the loop ---------------------------------------------------------------------------------
    def _take_shards(self, stop: threading.Event | None, block: bool) -> list[Rollout] | None:
        last = time.monotonic()
        with self.cond:
            while True:
                if all(self.inbox.values()):
                    return [q.popleft() for q in self.inbox.values()]
                if not block or (stop is not None and stop.is_set()):
                    return None
                if time.monotonic() - last > self.republish_s:
                    # for sims that joined late or restarted, and those whose rollout was lost
                    missing = tuple(w for w, q in self.inbox.items() if not q)
                    self.publish_policy(waiting_for=missing)
                    last = time.monotonic()
                self.cond.wait(0.1)

    def step(self, stop: threading.Event | None = None, *, block: bool = True) -> dict | None:
        """One update, once a rollout from every worker is in (None: stopped or, with
        ``block=False``, not all in yet). Returns the update's statistics."""
        parts = self._take_shards(stop, block)
        if parts is None:
            return None
        ro = concat_rollouts(parts)
        lag = self.learner.version - ro.policy_version
        before = self.env_steps
        stats = self.learner.update(ro)
        self.env_steps += ro.real_steps()
        for item, step in zip(
            self.spec.items, first_gain_steps(ro.first_gain, ro.masks), strict=True
        ):
            if step >= 0:
                for s in self.spec.subtasks:
                    if s.produces == item:
                        self.tracker.first_reach.setdefault(s.name, before + int(step))
        now = time.perf_counter()
        dt, self._last = now - self._last, now
        self.wall_s += dt
        finish_stats(stats, self.tracker, ro, self.env_steps, dt, self.wall_s)
        real = ro.masks
        goal = self.spec.goal_subtasks[0] if self.spec.goal_subtasks else None
        stats.update(
            first_goal=self.tracker.first_reach.get(goal) if goal else None,
            steps_to_goal90=self.tracker.steps_to_goal90,
            policy_lag=lag,
            rollout_seconds=ro.collect_s,
            llm_queries=ro.commander_queries,
            staleness_resets=ro.staleness_resets,
            mean_env_reward=float(ro.env_rewards[real].mean()) if real.any() else 0.0,
            time=time.time(),
        )
        self.publish_policy()
        self.out.publish(topics.STATS, stats, sender=self.name)
        self.history.append(stats)
        if self._stats_file is not None:
            self._stats_file.write(json.dumps(stats) + "\n")
            self._stats_file.flush()
        if self._board is not None:
            self._board.log(stats)
        self.counters["updates"] = self.counters.get("updates", 0) + 1
        if stats["update"] % self.cfg.log_every == 0:
            log.info("%s | lag %d", summary_line(stats, self.spec), lag)
        every, every_s = self.cfg.checkpoint_every, self.cfg.checkpoint_every_s
        if every and (stats["update"] % every == 0
                      or (every_s and time.monotonic() - self._saved_at >= every_s)):  # fmt: skip
            self.save()
        return stats

    # ---- checkpointing ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"learner": self.learner.state_dict(), "tracker": self.tracker.state_dict(),
                "env_steps": self.env_steps, "wall_s": self.wall_s}  # fmt: skip

    def save(self) -> Path:
        """The run's one checkpoint (atomic): the learner's part, plus whatever the composition
        adds (in process: the sims' envs and the commander)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        state = {"config": dataclasses.asdict(self.cfg), "learner_driver": self.state_dict()}
        if self.extra_state is not None:
            state.update(self.extra_state())
        tmp = self.checkpoint_path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, self.checkpoint_path)  # a crash never leaves half a checkpoint
        self._saved_at = time.monotonic()
        return self.checkpoint_path

    def load(self) -> dict:
        if not self.checkpoint_path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {self.checkpoint_path}")
        state = torch.load(self.checkpoint_path, weights_only=False)
        own = state["learner_driver"]
        self.learner.load_state_dict(own["learner"])
        self.tracker.load_state_dict(own["tracker"])
        self.env_steps, self.wall_s = own["env_steps"], own["wall_s"]
        log.info("resumed at update %d (policy version %d, %d env steps) from %s",
                 self.learner.updates, self.learner.version, self.env_steps,
                 self.checkpoint_path)  # fmt: skip
        return state
