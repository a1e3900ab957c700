"""The commander role's loop, written once for both transports.

A :class:`CommanderDriver` holds the run's one backend (``commander.backend``) and uses it for
both query kinds:

- HRL: it answers each sim's inventory report (:meth:`on_report`) with option assignments,
  identical states asked once (``Commander``); a fast backend (the oracle) answers at once in
  one message, a slow one (an LLM) in parts, each published when decided, so an env waits for
  its own state's query only. Each answer part comes with its query records.
- Mixing Board: after every learner update (:meth:`on_stats`) the board may intervene; the
  weights and lambda_t in force are published every update, so a sim that (re)joins gets them
  within one update; every weight query lands in the query log.

Inbound: :meth:`on_report`, :meth:`on_stats`, :meth:`set_alias` (any thread). A slow backend's
reports queue up for :meth:`step` (the service's worker thread). Outbound: ASSIGNMENT (to the
reporting worker), QUERY_LOG, WEIGHTS.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time

import numpy as np

from dagcraft import topics
from dagcraft.config import TrainConfig
from dagcraft.contracts import Answer, QueryRecord, Report, WeightUpdate
from dagcraft.services.commander.core import Backend, Commander, make_backend
from dagcraft.services.commander.mixing import MixingBoard
from dagcraft.world import WorldSpec
from dagcraft.yamlpos import ConfigError

log = logging.getLogger("dagcraft.commander")


def backend_for(cfg: TrainConfig, spec: WorldSpec) -> Backend | None:
    """The run's backend: the configured one, or None when nothing is asked (sparse runs,
    ``none``, and a Mixing run whose backend answers no weight queries)."""
    name = cfg.commander.backend
    if cfg.mode == "sparse" or name == "none" or (cfg.mode == "mixing" and name == "oracle"):
        return None
    return make_backend(name, spec, cfg)


class CommanderDriver:
    def __init__(self, spec: WorldSpec, cfg: TrainConfig, out, *, backend: Backend | None = None,
                 inline: bool | None = None, counters: dict | None = None,
                 max_queued: int = 10_000):  # fmt: skip
        self.spec, self.cfg, self.out = spec, cfg, out
        self.name = "commander"
        self.counters = counters if counters is not None else {}
        self.backend = backend if backend is not None else backend_for(cfg, spec)
        self.commander: Commander | None = None
        self.board: MixingBoard | None = None
        if cfg.mode == "hrl" and self.backend is not None:
            self.commander = Commander(spec, self.backend)
        if cfg.mode == "mixing":
            weights = self.backend if self.backend is not None and self.backend.weights else None
            self.board = MixingBoard(spec, cfg.mixing, backend=weights)
            try:  # the config's semantic shift (7.4.3), validated now, not 500 updates in
                self.board.schedule_shift(
                    cfg.shift.at_update, cfg.shift.aliases, query=cfg.shift.query
                )
            except ValueError as exc:
                raise ConfigError(f"config: shift: {exc}") from None
        self._hrl_shift: tuple[int, dict[str, str]] | None = None
        if self.commander is not None and cfg.shift.at_update is not None and cfg.shift.aliases:
            self._hrl_shift = (int(cfg.shift.at_update), self._checked_aliases(cfg.shift.aliases))
        fast = self.backend is None or self.backend.fast
        self.inline = fast if inline is None else inline
        self.reports: queue.Queue[Report] = queue.Queue(maxsize=max_queued)
        self._lock = threading.Lock()  # one answer at a time (an inline backend on bus threads)

    def _checked_aliases(self, aliases: dict) -> dict[str, str]:
        """The HRL shift's aliases, checked now (unknown target, empty or taken display name:
        ConfigError), not hundreds of updates in."""
        taken = {d.lower(): t for t, d in self.spec.display_names.items()}
        out: dict[str, str] = {}
        for target, display in aliases.items():
            if target not in self.spec.display_names:
                raise ConfigError(f"config: shift: unknown target '{target}' (targets: "
                                  f"{', '.join(self.spec.display_names)})")  # fmt: skip
            if not isinstance(display, str) or not display.strip():
                raise ConfigError(
                    f"config: shift: target '{target}' needs a non-empty display name"
                )
            other = taken.get(display.strip().lower())
            if other is not None and other != target and other not in aliases:
                raise ConfigError(f"config: shift: '{display}' is already {other}'s display name")
            out[target] = display.strip()
        return out

    @property
    def wants_stats(self) -> bool:
        """Whether this commander reads the learner's STATS: the Mixing Board always, an HRL
        commander when a semantic shift is scheduled (it is applied at an update)."""
        return self.board is not None or self._hrl_shift is not None

    @property
    def backend_name(self) -> str:
        return self.backend.name if self.backend is not None else "none"

    # ---- HRL: option requests -------------------------------------------------------------------
    def on_report(self, report: Report) -> None:
        if self.commander is None:
            raise ValueError(f"this run (mode {self.cfg.mode}) asks no options")
        if self.inline:
            with self._lock:
                self.handle(report)
            return
        try:
            self.reports.put_nowait(report)
        except queue.Full:
            self.count("dropped_reports")  # the sims fall back on their timeout

    def step(self, timeout_s: float = 0.1) -> bool:
        """Answer one queued report (False: none came within ``timeout_s``)."""
        try:
            report = self.reports.get(timeout=timeout_s)
        except queue.Empty:
            return False
        try:
            self.handle(report)
        except Exception:  # a backend bug must not take the commander down
            self.count("errors")
            log.exception("failed to answer a report from worker %d", report.worker)
        return True

    def handle(self, report: Report) -> None:
        """Answer one report: a fast backend in one message, a slow one in parts."""
        r = report.requests
        args = (r.env_ids, r.request_ids, r.bits, r.options, r.triggers, r.ages)
        t0 = time.perf_counter()
        fast = self.backend.fast  # the oracle: one message; an LLM: one per state it queries
        for ans in [self.commander.answer(*args)] if fast else self.commander.answer_parts(*args):
            self._publish(report.worker, ans, time.perf_counter() - t0)
            t0 = time.perf_counter()

    def _publish(self, worker: int, ans: Answer, latency: float) -> None:
        ans.worker, ans.latency_s, ans.reasoning = worker, latency, self.backend.name
        self.out.publish(topics.ASSIGNMENT, ans, sender=self.name, worker=worker)
        first_id = int(ans.request_ids[0]) if len(ans.request_ids) else 0
        if self.backend.records_queries:  # an LLM: one entry per call, cache hit or fallback
            records = self.backend.drain_records()
            for rec in records:
                rec.request_id = first_id
        elif not self.out.wants(topics.QUERY_LOG):  # nobody records it (a bare local run)
            records = []
        else:  # one summary entry per answer
            plan = {self.spec.options[o].name for o in np.unique(ans.options).tolist() if o >= 0}
            records = [QueryRecord("assignment", self.backend.name, request_id=first_id,
                                   parsed_json=json.dumps(sorted(plan)), latency_s=latency,
                                   n_envs_served=len(ans.env_ids), n_states=ans.n_states)]  # fmt: skip
        for rec in records:
            self.out.publish(topics.QUERY_LOG, rec, sender=self.name)
        self.count("assignments", len(ans.env_ids))
        self.count("states_asked", ans.n_states)

    # ---- the Mixing Board -------------------------------------------------------------------------
    def on_stats(self, stats: dict) -> None:
        """One PPO update's statistics: the board may intervene; publish the weights in force."""
        board = self.board
        if board is None:
            self._maybe_shift(int(stats["update"]))
            return
        td_var = float(np.mean(stats["td_error_var"])) if len(stats["td_error_var"]) else 0.0
        out = board.on_update(update=int(stats["update"]), completion=stats["completion"],
                              td_mean=list(stats["td_error_mean"]) or [0.0], td_var=td_var,
                              mean_env_reward=float(stats["mean_env_reward"]))  # fmt: skip
        if board.backend is not None:  # every weight query lands in the recording
            for rec in board.backend.drain_records():
                self.out.publish(topics.QUERY_LOG, rec, sender=self.name)
        vec = out.get("weight_vector") or {}
        self.out.publish(topics.WEIGHTS, WeightUpdate(
            update=int(stats["update"]) + 1, subtasks=[t.name for t in self.spec.targets],
            ema_weights=[float(w) for w in board.weights], shaping_lambda=float(out["lambda"]),
            budget_k=float(board.K), intervention_id=int(vec.get("intervention_id", 0)),
            raw_logits=list(vec.get("raw_logits", [])), softmax_weights=list(vec.get("softmax_weights", [])),
            reasoning=vec.get("reasoning", ""), trigger=vec.get("trigger", ""),
            rolled_back=bool(vec.get("rolled_back", False)),
        ), sender=self.name)  # fmt: skip
        if out.get("intervention"):
            self.count("interventions")
            log.info("intervention at update %d: weights %s", stats["update"],
                     [round(float(w), 2) for w in board.weights])  # fmt: skip

    def _maybe_shift(self, update: int) -> None:
        """HRL semantic shift (thesis 7.4.3 on the Meta-Controller): from ``shift.at_update``
        on, the commander's prompts show the aliased subtasks under their new names (nothing in
        the world changes). Applied once; a resumed run has the names from its checkpoint."""
        shift = self._hrl_shift
        if shift is None or update < shift[0] or self.backend is None:
            return
        if all(self.backend.display_names.get(t) == d for t, d in shift[1].items()):
            return  # already applied (or restored by a resume)
        for target, display in shift[1].items():
            self.set_alias(target, display)
        self.count("shifts")
        log.info("semantic shift at update %d: %s", update, shift[1])

    # ---- semantic shift by message (Control ALIAS) ----------------------------------------------
    def set_alias(self, target: str, display: str) -> None:
        """Show ``target`` as ``display`` in every prompt from now on (ValueError: refused)."""
        if target not in self.spec.display_names:
            raise ValueError(f"no target {target!r} in world {self.spec.name!r}")
        if self.board is not None:
            self.board.set_alias(target, display)  # tells its backend too
        elif self.backend is not None:
            self.backend.set_alias(target, display)
        log.info("alias: %s is now shown as %r", target, display)

    def count(self, what: str, n: int = 1) -> None:
        self.counters[what] = self.counters.get(what, 0) + n

    # ---- lifecycle --------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The commander's part of an in-process checkpoint: the dedup's counters, the backend's
        state (counters, prompt cache), the Mixing Board's (weights in force, EMA target,
        trigger, rollback, lambda schedule, memory, replies not applied yet) and this driver's
        counters."""
        return {
            "counters": dict(self.commander.counters) if self.commander else {},
            "driver_counters": dict(self.counters),
            "backend": self.backend.state_dict() if self.backend is not None else None,
            "board": self.board.state_dict() if self.board is not None else None,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` (an older checkpoint without some part leaves it fresh)."""
        if self.commander is not None:
            self.commander.counters.update(state.get("counters", {}))
        self.counters.update(state.get("driver_counters", {}))
        if self.backend is not None and state.get("backend") is not None:
            self.backend.load_state_dict(state["backend"])
        if self.board is not None and state.get("board") is not None:
            self.board.load_state_dict(state["board"])

    def close(self) -> None:
        """Persist the LLM cache (when configured), close the backend's client, stop the board."""
        if self.backend is not None:
            self.backend.close()
        if self.board is not None:
            self.board.close()
