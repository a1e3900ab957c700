"""The sim service: one shard of environments (``--worker i`` of ``--sim-workers N``).

Loop: wait for policy weights; collect a rollout (publishing inventory reports for envs that
need new options and applying the assignments that come back, the waiting envs paused);
publish the rollout, its finished episodes and env 0's frames; repeat, never running more
than ``max_policy_lag`` policy versions ahead of the learner.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np
import torch

from dagcraft import codec, topics
from dagcraft.bus import warn_once
from dagcraft.proto import pb
from dagcraft.service import ServiceConfig, ServiceContext, run_service, service_entry
from dagcraft.services.sim.options import Requests
from dagcraft.services.sim.worker import SimWorker
from dagcraft.world import load_world

log = logging.getLogger("dagcraft.sim")


class SimService:
    def __init__(self, cfg: ServiceConfig, ctx: ServiceContext):
        self.cfg, self.ctx = cfg, ctx
        self.train_cfg = tc = cfg.train_config()
        self.spec = load_world(tc.world)
        if not 0 <= cfg.worker < cfg.sim_workers:
            raise ValueError(f"--worker {cfg.worker} must be in [0, {cfg.sim_workers})")
        per, extra = divmod(tc.num_envs, cfg.sim_workers)
        self.num_envs = per + (cfg.worker < extra)
        self.env_offset = cfg.worker * per + min(cfg.worker, extra)
        # one thread: the actor's forward pass on ~128x2 observations gains nothing from more,
        # and the learner's threads need the other cores
        torch.set_num_threads(1)
        self.worker = SimWorker(self.spec, tc, worker=cfg.worker, num_envs=self.num_envs)
        self.worker.answer = self._send_requests
        self.worker.poll = self._poll
        self.answers: queue.Queue = queue.Queue()
        self.sent_at: dict[int, float] = {}  # request id -> wall time it was published
        self._policy_lock = threading.Lock()
        self._policy: tuple[int, dict] | None = None
        self._learner_seq = 0  # Header.seq of the last policy: a smaller one = a new learner
        self._resync: int | None = None  # the restarted learner's version, to re-sync the lag
        self.policy_event = threading.Event()
        self.fallbacks = 0
        ctx.bus.subscribe(ctx.key(topics.POLICY), self._on_policy)
        ctx.bus.subscribe(ctx.key(topics.ASSIGNMENT, worker=cfg.worker), self._on_assignment)
        self._weights: tuple[list[float], float] | None = None  # Mixing Board: (weights, lambda_t)
        if self.worker.mixing:
            ctx.bus.subscribe(ctx.key(topics.WEIGHTS), self._on_weights)

    # ---- bus callbacks (zenoh threads) ---------------------------------------------------------
    def _on_policy(self, key: str, msg: pb.PolicyWeights) -> None:
        try:
            weights = codec.policy_from_msg(msg, self.worker.actor.state_dict())
        except ValueError as exc:
            self.ctx.count("rejected_policy")
            warn_once(log, (self.ctx.name, key, "policy"), "rejected policy weights: %s", exc)
            return
        with self._policy_lock:
            restarted = msg.header.seq < self._learner_seq  # its process-wide counter restarted
            self._learner_seq = msg.header.seq
            if restarted:
                # a learner that came back from its checkpoint: its version line is the truth
                # and the rollouts sent to the dead one are lost, so the lag count restarts
                self._policy = (int(msg.version), weights)
                self._resync = int(msg.version)
            elif self._policy is None or msg.version > self._policy[0]:
                self._policy = (int(msg.version), weights)
        self.policy_event.set()

    def _on_assignment(self, key: str, msg: pb.OptionAssignment) -> None:
        try:
            env_ids, request_ids, options = codec.assignment_from_msg(msg, self.spec)
        except ValueError as exc:
            self.ctx.count("rejected_assignment")
            warn_once(log, (self.ctx.name, key, "assignment"), "rejected assignment: %s", exc)
            return
        local = env_ids - self.env_offset
        ok = (local >= 0) & (local < self.num_envs)
        self.answers.put((local[ok], request_ids[ok], options[ok]))

    def _on_weights(self, key: str, msg: pb.WeightVector) -> None:
        n = len(self.spec.targets)
        w = list(msg.ema_weights)
        if (
            len(w) != n
            or not all(np.isfinite(w))
            or min(w) < 0
            or not 0.0 <= msg.shaping_lambda <= 1.0
        ):
            self.ctx.count("rejected_weights")
            warn_once(
                log,
                (self.ctx.name, key, "weights"),
                "rejected weight vector: %d weights (want %d), lambda %s",
                len(w),
                n,
                msg.shaping_lambda,
            )
            return
        self._weights = (w, float(msg.shaping_lambda))

    def _take_weights(self) -> None:
        """The newest weights apply at the next rollout (an update boundary, thesis 5.7)."""
        if self._weights is not None:
            w, lam = self._weights
            self._weights = None
            self.worker.set_weights(np.asarray(w))
            self.worker.shaping_lambda = lam

    # ---- commander link (called from the rollout loop) -------------------------------------------
    def _send_requests(self, req: Requests):
        msg = codec.requests_to_msg(
            req, self.spec, worker=self.cfg.worker, env_offset=self.env_offset,
            env_step=self.worker.env_steps, policy_version=self.worker.policy_version,
            run_id=self.cfg.run_id, sender=self.ctx.name,
        )  # fmt: skip
        self.ctx.publish(topics.INVENTORY, msg, worker=self.cfg.worker)
        now = time.monotonic()
        for rid in req.request_ids:
            self.sent_at[int(rid)] = now
        return None  # the answer comes later, through _on_assignment

    def _poll(self, all_paused: bool) -> None:
        timeout = 0.05 if all_paused else 0.0
        try:
            while True:
                env_ids, rids, options = (
                    self.answers.get(timeout=timeout) if timeout else self.answers.get_nowait()
                )
                self.worker.apply_answer(env_ids, rids, options)
                for rid in rids:
                    self.sent_at.pop(int(rid), None)
                timeout = 0.0
        except queue.Empty:
            pass
        self._fallback_stale_requests()

    def _fallback_stale_requests(self) -> None:
        """An env never waits forever: past the timeout it keeps its options (counted)."""
        if not self.sent_at:
            return
        deadline = time.monotonic() - self.cfg.commander_timeout_s
        late = [rid for rid, t in self.sent_at.items() if t < deadline]
        if not late:
            return
        ctrl = self.worker.controller
        pending = np.flatnonzero(ctrl.pending)
        rid_of = ctrl.request_id[pending]
        mask = np.isin(rid_of, np.array(late, np.uint64))
        ids = pending[mask]
        if len(ids):
            keep = np.full((len(ids), self.spec.n_agents), -1)
            self.worker.apply_answer(ids, ctrl.request_id[ids], keep)
            self.fallbacks += len(ids)
            self.ctx.count("commander_fallbacks", len(ids))
            log.warning("no assignment for %d envs within %.1fs: keeping their options", len(ids),
                        self.cfg.commander_timeout_s)  # fmt: skip
        for rid in late:
            self.sent_at.pop(rid, None)

    # ---- main loop ---------------------------------------------------------------------------------
    def _take_policy(self) -> None:
        with self._policy_lock:
            pol = self._policy
        if pol is not None and pol[0] != self.worker.policy_version:
            self.worker.load_policy(pol[1], pol[0])
            self.ctx.policy_version = pol[0]

    def run(self) -> None:
        ctx = self.ctx
        log.info("worker %d: envs %d..%d of %d; waiting for policy weights", self.cfg.worker,
                 self.env_offset, self.env_offset + self.num_envs - 1, self.train_cfg.num_envs)  # fmt: skip
        while not ctx.stop.is_set() and not self.policy_event.wait(0.1):
            pass
        ctx.state = pb.Heartbeat.STATE_RUNNING
        base = None
        sent = 0
        while not ctx.stop.is_set():
            self._take_policy()
            if self._resync is not None:
                log.info("learner restarted at policy v%d: re-joining", self._resync)
                base, sent, self._resync = None, 0, None
            if base is None:
                base = self.worker.policy_version
            # stay within max_policy_lag versions of the learner
            while (
                not ctx.stop.is_set()
                and self.worker.policy_version < base + sent - self.cfg.max_policy_lag
            ):
                self.policy_event.clear()
                self._take_policy()
                if self._resync is not None:
                    break
                if self.worker.policy_version >= base + sent - self.cfg.max_policy_lag:
                    break
                self.policy_event.wait(0.1)
            if ctx.stop.is_set():
                break
            if self.worker.mixing:
                self._take_weights()
            t0 = time.perf_counter()
            ro = self.worker.collect()
            t1 = time.perf_counter()
            ro.env_offset = self.env_offset
            msg = codec.rollout_to_msg(ro, self.cfg.run_id, ctx.name)
            ctx.publish(topics.ROLLOUT, msg, worker=self.cfg.worker)
            self._publish_frames(ro)
            for ep in codec.episodes_to_msgs(ro, self.spec, worker=self.cfg.worker):
                ctx.publish(topics.EPISODE, ep, worker=self.cfg.worker)
            sent += 1
            ctx.count("rollouts")
            ctx.count("env_steps", ro.real_steps())
            if sent % 10 == 0:
                log.info("rollout %d: %d of %d env steps real, %.3fs collecting, %.3fs publishing, policy v%d",
                         sent, ro.real_steps(), ro.masks.size, t1 - t0, time.perf_counter() - t1,
                         ro.policy_version)  # fmt: skip

    def _publish_frames(self, ro) -> None:
        """Env 0 of the shard, every step of the rollout, from the rollout's raw state."""
        raw, spec = ro.raw, self.spec
        crossing = 1 << spec.item_index[spec.crossing_item] if spec.crossing_item else 0
        for t in range(ro.num_steps):
            bits = int(raw["bits"][t, 0])
            msg = pb.Frame(
                env_id=self.env_offset, step=int(raw["t"][t, 0]),
                agent_x=raw["x"][t, 0].tolist(), agent_y=raw["y"][t, 0].tolist(),
                agent_hp=[int(h) for h in raw["hp"][t, 0]],
                enemy_x=[int(raw["ex"][t, 0])], enemy_y=[int(raw["ey"][t, 0])],
                enemy_hp=[int(raw["ehp"][t, 0])], enemy_alive=[bool(raw["ehp"][t, 0] > 0)],
                inventory=[bits >> i & 1 for i in range(len(spec.items))],
                options=ro.options[t, 0].tolist(), reward=float(ro.env_rewards[t, 0]),
                done=bool(ro.dones[t, 0]), bridge_built=bool(bits & crossing) if crossing else True,
            )  # fmt: skip
            self.ctx.publish(topics.FRAME, msg, worker=self.cfg.worker)


def main(cfg: ServiceConfig, stop: threading.Event | None = None) -> int:
    return run_service(f"sim-{cfg.worker}", cfg, SimService, stop)


if __name__ == "__main__":
    service_entry("sim", main, __doc__)
