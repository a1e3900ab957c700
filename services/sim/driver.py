"""The sim role's loop, written once for both transports.

A :class:`SimDriver` owns one shard of environments (a :class:`SimWorker`). Each :meth:`step`
collects one rollout with the newest policy it was given and publishes it (plus its finished
episodes and env 0's frames); meanwhile it publishes inventory reports for the envs that need
options and applies the assignments that come back (the waiting envs paused, or, with
``sync_answers``, each report answered before the next env step). It never runs more than
``max_policy_lag`` policy versions ahead of the learner (:meth:`ready`).

Inbound (from any thread; the transport calls them): :meth:`on_policy`, :meth:`on_answer`,
:meth:`on_weights`. Outbound: ``out.publish`` on ROLLOUT, INVENTORY, EPISODE, FRAME.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time

import numpy as np

from dagcraft import topics
from dagcraft.config import TrainConfig
from dagcraft.contracts import (
    Answer,
    Episodes,
    Frames,
    PolicyUpdate,
    Report,
    Requests,
    WeightUpdate,
)
from dagcraft.nets import check_state_dict
from dagcraft.rollout import Rollout
from dagcraft.services.sim.worker import SimWorker
from dagcraft.world import WorldSpec

log = logging.getLogger("dagcraft.sim")


def shard(num_envs: int, worker: int, workers: int) -> tuple[int, int]:
    """(envs, first global env id) of worker ``worker`` of ``workers``."""
    if not 0 <= worker < workers:
        raise ValueError(f"worker {worker} must be in [0, {workers})")
    per, extra = divmod(num_envs, workers)
    return per + (worker < extra), worker * per + min(worker, extra)


class SimDriver:
    def __init__(self, spec: WorldSpec, cfg: TrainConfig, out, *, worker: int = 0,
                 workers: int = 1, max_policy_lag: int = 1, commander_timeout_s: float = 30.0,
                 sync_answers: bool = False, counters: dict | None = None):  # fmt: skip
        self.spec, self.cfg, self.out = spec, cfg, out
        self.name = f"sim-{worker}"
        self.num_envs, self.env_offset = shard(cfg.num_envs, worker, workers)
        self.max_policy_lag = max_policy_lag
        self.commander_timeout_s = commander_timeout_s
        self.sync_answers = sync_answers
        self.counters = counters if counters is not None else {}
        self.worker = SimWorker(spec, cfg, worker=worker, num_envs=self.num_envs)
        self.worker.answer = self._send_requests
        self.worker.poll = self._poll
        self.answers: collections.deque[Answer] = collections.deque()  # appends are atomic
        self._answered = threading.Event()
        self.sent_at: dict[int, float] = {}  # request id -> when it was sent
        self._lock = threading.Lock()
        self._policy: PolicyUpdate | None = None  # the newest received, not yet loaded
        self._incarnation: int | None = None
        self._weights: WeightUpdate | None = None
        self._weights_update = -1  # the update the weights in force were made for
        self.changed = threading.Condition(self._lock)
        self.have_policy = False
        self.base = None  # policy version at the first rollout (of this learner incarnation)
        self.sent = 0  # rollouts sent since
        self.resynced = 0
        self.lost = 0  # rollouts the learner never got (resent after its republish said so)

    # ---- inbound ---------------------------------------------------------------------------------
    def on_policy(self, upd: PolicyUpdate) -> None:
        """Newer weights (or a restarted learner's, whatever their version)."""
        check_state_dict(upd.state_dict, self.worker.actor.state_dict())
        with self.changed:
            self.have_policy = True
            restarted = self._incarnation is not None and upd.incarnation != self._incarnation
            if restarted:
                # a learner that came back from its checkpoint: its version line is the truth
                # and the rollouts sent to the dead one are lost, so the lag count restarts
                self.base, self.sent = None, 0
                self.resynced += 1
            elif (
                self.worker.worker in upd.waiting_for
                and self.base is not None
                and upd.version >= self._newest_version()
                and not self._within_lag()
            ):
                # the learner still waits for our rollout while we wait for its next policy:
                # the rollout was lost on the way (a router outage); send a new one
                self.base, self.sent = None, 0
                self.lost += 1
                self.count("rollouts_lost")
            if restarted or self._policy is None or upd.version > self._newest_version():
                self._policy = upd
            self._incarnation = upd.incarnation
            self.changed.notify_all()

    def _newest_version(self) -> int:
        return self._policy.version if self._policy is not None else self.worker.policy_version

    @property
    def newest_policy_version(self) -> int:
        """The version of the newest policy received (the next rollout acts with it)."""
        with self._lock:
            return self._newest_version()

    def on_answer(self, ans: Answer) -> None:
        """An assignment for (some of) this shard's envs (global env ids)."""
        local = np.asarray(ans.env_ids) - self.env_offset
        ok = (local >= 0) & (local < self.num_envs)
        if ok.all():
            self.answers.append(
                Answer(local, np.asarray(ans.request_ids), np.asarray(ans.options), ans.sources)
            )
        else:  # an assignment meant for another shard's envs is not ours
            self.answers.append(Answer(local[ok], np.asarray(ans.request_ids)[ok], np.asarray(ans.options)[ok],
                                       np.asarray(ans.sources)[ok] if len(ans.sources) else ans.sources))  # fmt: skip
        self._answered.set()

    def on_weights(self, w: WeightUpdate) -> None:
        """The Mixing Board's weights and lambda_t: applied at the next rollout (5.7)."""
        if len(w.ema_weights) != len(self.spec.targets):
            raise ValueError(
                f"weights: {len(w.ema_weights)} weights for {len(self.spec.targets)} targets"
            )
        with self.changed:
            self._weights = w
            self.changed.notify_all()

    # ---- the loop --------------------------------------------------------------------------------
    def _within_lag(self) -> bool:
        """The next rollout stays within the policy lag (call with the lock held)."""
        version = self._newest_version()
        base = version if self.base is None else self.base
        return version >= base + self.sent - self.max_policy_lag

    def ready(self) -> bool:
        """A policy is in hand and the next rollout stays within the policy lag (and, with
        ``sync_answers``, a Mixing run has the weights made for the coming update)."""
        with self._lock:
            if not self.have_policy:
                return False
            version = self._newest_version()
            if not self._within_lag():
                return False
            if self.sync_answers and self.worker.mixing and version >= 1:
                # deterministic: the rollout acting with policy v waits for the weights the
                # board set after update v (they apply from update v + 1: the 5.7 boundary)
                newest = self._weights.update if self._weights is not None else self._weights_update
                return newest >= version + 1
            return True

    def wait_ready(self, stop: threading.Event | None = None, timeout_s: float = 0.1) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.ready():
            left = deadline - time.monotonic()
            if left <= 0 or (stop is not None and stop.is_set()):
                return False
            with self.changed:
                self.changed.wait(min(left, 0.05))
        return True

    def step(self) -> Rollout:
        """Collect one rollout with the newest policy (and weights) and publish it."""
        self._take_policy()
        if self.base is None:
            self.base = self.worker.policy_version
        if self.worker.mixing:
            self._take_weights()
        ro = self.worker.collect()
        ro.env_offset = self.env_offset
        out = self.out
        out.publish(topics.ROLLOUT, ro, sender=self.name, worker=self.worker.worker)
        if len(ro.episodes["final_bits"]) and out.wants(topics.EPISODE):
            out.publish(topics.EPISODE, Episodes(self.worker.worker, self.env_offset, ro.episodes),
                        sender=self.name, worker=self.worker.worker)  # fmt: skip
        if out.wants(topics.FRAME):
            frames = Frames(
                self.worker.worker, self.env_offset, ro.raw, ro.options, ro.env_rewards, ro.dones
            )
            out.publish(topics.FRAME, frames, sender=self.name, worker=self.worker.worker)
        self.sent += 1
        self.count("rollouts")
        self.count("env_steps", ro.real_steps())
        return ro

    def _take_policy(self) -> None:
        with self._lock:
            pol, self._policy = self._policy, None
        if pol is not None:
            self.worker.load_policy(pol.state_dict, pol.version)

    def _take_weights(self) -> None:
        with self._lock:
            w, self._weights = self._weights, None
        if w is not None:
            self.worker.set_weights(np.asarray(w.ema_weights))
            self.worker.shaping_lambda = w.shaping_lambda
            self._weights_update = w.update

    # ---- the commander link (called from inside collect) --------------------------------------
    def _send_requests(self, req: Requests):
        glob = Requests(req.env_ids + self.env_offset, req.request_ids, req.bits, req.options,
                        req.ages, req.triggers)  # fmt: skip
        report = Report(self.worker.worker, glob, self.worker.env_steps, self.worker.policy_version)
        now = time.monotonic()
        self.out.publish(topics.INVENTORY, report, sender=self.name, worker=self.worker.worker)
        if self.sync_answers or self.answers:  # (a local commander has answered already)
            self._drain(wait_for=req.request_ids if self.sync_answers else None)
        ctrl = self.worker.controller  # the requests still unanswered start their clocks
        waiting = ctrl.pending[req.env_ids] & (ctrl.request_id[req.env_ids] == req.request_ids)
        for rid in req.request_ids[waiting].tolist():
            self.sent_at[rid] = now
        return None  # applied by _drain (now, or before a later step)

    def _poll(self, all_paused: bool) -> None:
        """Before each env step: apply the answers that arrived (waiting briefly when every
        env awaits one), and let envs that waited too long keep their options."""
        self._drain(block_s=0.05 if all_paused else 0.0)
        self._fallback_stale_requests()

    def _drain(self, block_s: float = 0.0, wait_for=None) -> None:
        """Apply every queued answer; with ``block_s``, wait that long for a first one; with
        ``wait_for`` (request ids), until they are all answered or ``commander_timeout_s``."""
        idle = not self.answers and wait_for is None
        if idle and (block_s <= 0 or not self._answered.wait(block_s)):
            return  # the common case, every env step: nothing arrived
        waiting = set(wait_for.tolist()) if wait_for is not None else set()
        deadline = time.monotonic() + self.commander_timeout_s
        while True:
            self._answered.clear()
            while self.answers:
                ans = self.answers.popleft()
                self.worker.apply_answer(ans.env_ids, ans.request_ids, ans.options)
                if self.sent_at or waiting:
                    for rid in ans.request_ids.tolist():
                        self.sent_at.pop(rid, None)
                        waiting.discard(rid)
            if not waiting or time.monotonic() > deadline:
                return
            self._answered.wait(0.05)

    def _fallback_stale_requests(self) -> None:
        """An env never waits forever: past the timeout it keeps its options (counted)."""
        if not self.sent_at:
            return
        deadline = time.monotonic() - self.commander_timeout_s
        late = [rid for rid, t in self.sent_at.items() if t < deadline]
        if not late:
            return
        ctrl = self.worker.controller
        pending = np.flatnonzero(ctrl.pending)
        ids = pending[np.isin(ctrl.request_id[pending], np.array(late, np.uint64))]
        if len(ids):
            keep = np.full((len(ids), self.spec.n_agents), -1)
            self.worker.apply_answer(ids, ctrl.request_id[ids], keep)
            self.count("commander_fallbacks", len(ids))
            log.warning("no assignment for %d envs within %.1fs: keeping their options", len(ids),
                        self.commander_timeout_s)  # fmt: skip
        for rid in late:
            self.sent_at.pop(rid, None)

    def count(self, what: str, n: int = 1) -> None:
        self.counters[what] = self.counters.get(what, 0) + n

    # ---- checkpointing ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The worker's envs (and, Mixing, the weights and lambda_t in force), plus the Mixing
        weights received for the next rollout and not applied yet."""
        with self._lock:
            pending = dataclasses.asdict(self._weights) if self._weights is not None else None
        return {"worker": self.worker.state_dict(), "sent": self.sent, "base": self.base,
                "weights_pending": pending, "weights_update": self._weights_update}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.worker.load_state_dict(state["worker"])
        self._weights_update = state.get("weights_update", self._weights_update)
        if state.get("weights_pending") is not None:
            with self._lock:
                self._weights = WeightUpdate(**state["weights_pending"])
