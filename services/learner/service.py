"""The learner service: MAPPO over rollouts that arrive on the bus.

It publishes the world spec and the current policy weights (again every few seconds while it
waits, so a sim that joins late gets them), waits for one rollout from every sim worker,
updates, publishes the new weights (version + 1) and the training stats, checkpoints, and
when the env-step budget is spent publishes STOP and exits 0.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import threading
import time

import numpy as np
import torch

from dagcraft import codec, topics
from dagcraft.bus import warn_once
from dagcraft.metrics import TensorBoardLogger
from dagcraft.proto import pb
from dagcraft.service import ServiceConfig, ServiceContext, run_service, service_entry
from dagcraft.services.learner.mappo import MAPPOLearner
from dagcraft.services.learner.progress import EpisodeTracker, finish_stats
from dagcraft.world import load_world

log = logging.getLogger("dagcraft.learner")

REPUBLISH_S = 2.0


class LearnerService:
    def __init__(self, cfg: ServiceConfig, ctx: ServiceContext):
        self.cfg, self.ctx = cfg, ctx
        self.tc = tc = cfg.train_config()
        self.spec = load_world(tc.world)
        threads = cfg.learner_threads or max(1, (os.cpu_count() or 2) - cfg.sim_workers)
        torch.set_num_threads(threads)
        obs_mode = "mixing" if tc.mode == "mixing" else "hrl"
        self.learner = MAPPOLearner(self.spec, tc.ppo, obs_mode=obs_mode, seed=tc.seed)
        self.tracker = EpisodeTracker(self.spec, tc.stats_window)
        self.env_steps = 0
        self.wall_s = 0.0
        self.seen_bits = 0
        self.inbox: dict[int, collections.deque] = {
            w: collections.deque() for w in range(cfg.sim_workers)
        }
        self.cond = threading.Condition()
        self.policy_lags: list[int] = []
        if cfg.resume:
            self.load()
        ctx.bus.subscribe(topics.ROLLOUT.subscription(cfg.run_id), self._on_rollout)

    @property
    def checkpoint_path(self):
        return self.cfg.directory / "learner-checkpoint.pt"

    def save(self) -> None:
        self.cfg.directory.mkdir(parents=True, exist_ok=True)
        tmp = self.checkpoint_path.with_suffix(".tmp")
        torch.save({"learner": self.learner.state_dict(), "tracker": self.tracker.state_dict(),
                    "env_steps": self.env_steps, "wall_s": self.wall_s, "seen_bits": self.seen_bits,
                    "config": dataclasses.asdict(self.tc)}, tmp)  # fmt: skip
        os.replace(tmp, self.checkpoint_path)

    def load(self) -> None:
        if not self.checkpoint_path.exists():
            raise FileNotFoundError(f"--resume: no learner checkpoint at {self.checkpoint_path}")
        state = torch.load(self.checkpoint_path, weights_only=False)
        self.learner.load_state_dict(state["learner"])
        self.tracker.load_state_dict(state["tracker"])
        self.env_steps, self.wall_s, self.seen_bits = (
            state["env_steps"],
            state["wall_s"],
            state["seen_bits"],
        )
        log.info("resumed at update %d, policy version %d, %d env steps", self.learner.updates,
                 self.learner.version, self.env_steps)  # fmt: skip

    def _on_rollout(self, key: str, msg: pb.RolloutBatch) -> None:
        try:
            if msg.worker not in self.inbox:
                raise ValueError(
                    f"worker {msg.worker} is not one of the {self.cfg.sim_workers} expected"
                )
            ro = codec.rollout_from_msg(msg, self.spec)
        except ValueError as exc:
            self.ctx.count("rejected_rollouts")
            warn_once(log, ("learner", key, "rollout"), "rejected rollout on %s: %s", key, exc)
            return
        with self.cond:
            self.inbox[msg.worker].append(ro)
            self.cond.notify_all()

    def publish_policy(self) -> None:
        msg = codec.policy_to_msg(
            self.learner.actor.state_dict(), self.learner.version, self.cfg.run_id, self.ctx.name
        )
        self.ctx.publish(topics.POLICY, msg)
        self.ctx.policy_version = self.learner.version

    def _wait_for_shards(self):
        last = 0.0
        with self.cond:
            while not self.ctx.stop.is_set():
                if all(self.inbox.values()):
                    return [q.popleft() for q in self.inbox.values()]
                if time.monotonic() - last > REPUBLISH_S:
                    self.publish_policy()  # for sims that joined late or restarted
                    last = time.monotonic()
                self.ctx.queue_depth = sum(len(q) for q in self.inbox.values())
                self.cond.wait(0.1)
        return None

    def run(self) -> None:
        ctx, spec = self.ctx, self.spec
        ctx.publish(topics.WORLD, pb.WorldSpec(name=spec.name, source_yaml=spec.source_yaml, sha256=spec.sha256,
                                               width=spec.width, height=spec.height, n_agents=spec.n_agents,
                                               items=list(spec.items), options=[o.name for o in spec.options],
                                               episode_length=spec.episode_length))  # fmt: skip
        ctx.state = pb.Heartbeat.STATE_RUNNING
        stats_file = (self.cfg.directory / "stats.jsonl").open("a")
        board = TensorBoardLogger(self.cfg.tensorboard) if self.cfg.tensorboard else None
        try:
            while not ctx.stop.is_set() and self.env_steps < self.tc.total_steps:
                parts = self._wait_for_shards()
                if parts is None:
                    break
                t0 = time.perf_counter()
                ro = codec.concat_rollouts(parts)
                lag = self.learner.version - ro.policy_version
                stats = self.learner.update(ro)
                self.env_steps += ro.real_steps()
                self.seen_bits |= int(
                    np.bitwise_or.reduce(ro.raw["bits"].reshape(-1).astype(np.int64))
                )
                for s in spec.subtasks:
                    if self.seen_bits >> spec.item_index[s.produces] & 1:
                        self.tracker.first_reach.setdefault(s.name, self.env_steps)
                dt = time.perf_counter() - t0
                self.wall_s += dt
                finish_stats(stats, self.tracker, ro, self.env_steps, dt, self.wall_s)
                stats["policy_lag"] = lag
                stats["time"] = time.time()
                self.publish_policy()
                ctx.publish(
                    topics.STATS,
                    codec.stats_to_msg(stats, spec, run_id=self.cfg.run_id, sender=ctx.name),
                )
                stats_file.write(json.dumps(stats) + "\n")
                if board is not None:
                    board.log(stats)
                stats_file.flush()
                ctx.count("updates")
                if stats["update"] % self.tc.log_every == 0:
                    from dagcraft.train import summary_line

                    log.info("%s | lag %d", summary_line(stats, spec), lag)
                if self.tc.checkpoint_every and stats["update"] % self.tc.checkpoint_every == 0:
                    self.save()
        finally:
            stats_file.close()
            if board is not None:
                board.close()
            self.save()
        if self.env_steps >= self.tc.total_steps:
            log.info(
                "training finished: %d env steps, %d updates", self.env_steps, self.learner.updates
            )
            from dagcraft.service import control_token, send_control

            send_control(ctx.bus, self.cfg.run_id, pb.Control.COMMAND_STOP,
                         reason="training finished", token=control_token(self.cfg))  # fmt: skip


def main(cfg: ServiceConfig, stop: threading.Event | None = None) -> int:
    cfg.directory.mkdir(parents=True, exist_ok=True)
    return run_service("learner", cfg, LearnerService, stop)


if __name__ == "__main__":
    service_entry("learner", main, __doc__)
