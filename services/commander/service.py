"""The commander service: answers inventory reports with option assignments.

Reports from every sim worker go through a queue to one worker thread (so a slow backend
never blocks Zenoh's callback threads); identical states in a report are answered once
(``Commander``), an LLM's in parts as they are decided; each answer is logged as a
CommanderQueryLog message (and so recorded).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time

import numpy as np

from dagcraft import codec, topics
from dagcraft.bus import warn_once
from dagcraft.config import LLM_BACKENDS
from dagcraft.proto import pb
from dagcraft.service import ServiceConfig, ServiceContext, run_service, service_entry
from dagcraft.services.commander.core import Commander, make_backend
from dagcraft.world import load_world
from dagcraft.yamlpos import ConfigError

log = logging.getLogger("dagcraft.commander")


class CommanderService:
    def __init__(self, cfg: ServiceConfig, ctx: ServiceContext, backend=None):
        self.cfg, self.ctx = cfg, ctx
        tc = cfg.train_config()
        self.spec = load_world(tc.world)
        # the option backend (HRL); a Mixing Board run answers no option requests
        name = tc.commander.backend
        if tc.mode != "hrl" or name in ("scripted", "none"):
            name = "oracle"
        self.commander = Commander(self.spec, backend or make_backend(name, self.spec, tc))
        self.reports: queue.Queue = queue.Queue(maxsize=10_000)
        # a backend that answers in microseconds (the oracle) answers in the bus callback;
        # slow ones (LLMs) go through the queue to the worker thread
        self.inline = self.commander.backend.fast
        self._lock = threading.Lock()
        self.tc = tc
        self.board = None
        if tc.mode == "mixing":  # the Mixing Board: weights from training stats (chapter 5)
            from dagcraft.services.commander.mixing import MixingBoard

            wname = tc.commander.backend
            wb = (
                make_backend(wname, self.spec, tc) if wname in ("scripted", *LLM_BACKENDS) else None
            )
            self.board = MixingBoard(self.spec, tc.mixing, backend=wb)
            try:  # the config's semantic shift (7.4.3), validated now rather than at the update
                self.board.schedule_shift(
                    tc.shift.at_update, tc.shift.aliases, query=tc.shift.query
                )
            except ValueError as exc:
                raise ConfigError(f"config: shift: {exc}") from None
            ctx.bus.subscribe(ctx.key(topics.STATS), self._on_stats)
        ctx.control_handlers.append(self._on_control)
        ctx.bus.subscribe(topics.INVENTORY.subscription(cfg.run_id), self._on_report)

    def _on_control(self, msg: pb.Control) -> None:
        """ALIAS: rename targets in the prompt space now (semantic shift by message): the Mixing
        Board's weight keys, or the display names in an LLM's option prompts."""
        if msg.command != pb.Control.COMMAND_ALIAS:
            return
        for target, display in msg.aliases.items():
            try:
                if target not in self.spec.display_names:
                    raise ValueError(f"no target {target!r} in world {self.spec.name!r}")
                if self.board is not None:
                    self.board.set_alias(target, display)
                self.commander.backend.set_alias(target, display)
            except ValueError as exc:
                self.ctx.count("rejected_aliases")
                warn_once(log, ("commander", "alias", target), "alias %s -> %s refused: %s",
                          target, display, exc)  # fmt: skip
                continue
            log.info("alias: %s is now shown as %r", target, display)

    def _on_stats(self, key: str, msg: pb.TrainingStats) -> None:
        """One PPO update: the board may intervene; the weights and lambda_t in force are
        published every update, so a sim that (re)joins gets them within one update."""
        completion = dict(zip(msg.subtasks, msg.completion_rates, strict=False))
        if set(completion) != {s.name for s in self.spec.subtasks}:
            self.ctx.count("rejected_stats")
            warn_once(log, ("commander", key, "stats"),
                      "rejected training stats: subtasks %s are not the world's", sorted(completion))  # fmt: skip
            return
        td_var = float(np.mean(msg.td_error_var)) if msg.td_error_var else 0.0
        out = self.board.on_update(update=int(msg.update), completion=completion,
                                   td_mean=list(msg.td_error_mean) or [0.0], td_var=td_var,
                                   mean_env_reward=float(msg.mean_episode_return))  # fmt: skip
        if self.board.backend is not None:  # every weight query lands in the recording
            for rec in self.board.backend.drain_records():
                self.ctx.publish(topics.QUERY_LOG, query_log_msg(rec))
        vec = out.get("weight_vector") or {}
        weights = [float(w) for w in self.board.weights]
        msg_out = pb.WeightVector(
            intervention_id=int(vec.get("intervention_id", 0)), update=int(msg.update) + 1,
            subtasks=[t.name for t in self.spec.targets], raw_logits=vec.get("raw_logits", []),
            softmax_weights=vec.get("softmax_weights", []), ema_weights=weights,
            reasoning=vec.get("reasoning", ""), trigger=vec.get("trigger", ""),
            rolled_back=bool(vec.get("rolled_back", False)), budget_k=round(self.board.K),
            shaping_lambda=float(out["lambda"]),
        )  # fmt: skip
        self.ctx.publish(topics.WEIGHTS, msg_out)
        if out.get("intervention"):
            self.ctx.count("interventions")
            log.info(
                "intervention at update %d: weights %s", msg.update, [round(w, 2) for w in weights]
            )

    def _on_report(self, key: str, msg: pb.InventoryReport) -> None:
        try:
            report = codec.report_from_msg(msg, self.spec)
        except ValueError as exc:
            self.ctx.count("rejected_reports")
            warn_once(
                log, ("commander", key, "report"), "rejected inventory report on %s: %s", key, exc
            )
            return
        if self.inline:
            with self._lock:
                self.handle(int(msg.worker), report)
            return
        try:
            self.reports.put_nowait((int(msg.worker), report))
        except queue.Full:
            self.ctx.count("dropped_reports")  # the sims fall back on their timeout
        self.ctx.queue_depth = self.reports.qsize()

    def handle(self, worker: int, r: dict) -> None:
        """Answer one report. A fast backend (the oracle) answers it in one message; a slow one
        (an LLM) in parts, each published when decided (``Commander.answer_parts``): its cached
        states at once, then one message per state it queries."""
        args = (r["env_ids"], r["request_ids"], r["bits"], r["options"], r["triggers"], r["ages"])
        if self.inline:
            t0 = time.perf_counter()
            self._publish(worker, self.commander.answer(*args), time.perf_counter() - t0)
            return
        t0 = time.perf_counter()
        for ans in self.commander.answer_parts(*args):
            self._publish(worker, ans, time.perf_counter() - t0)
            t0 = time.perf_counter()

    def _publish(self, worker: int, ans, latency: float) -> None:
        first_id = int(ans.request_ids[0]) if len(ans.request_ids) else 0
        msg = codec.assignment_to_msg(ans, self.spec, run_id=self.cfg.run_id, sender=self.ctx.name,
                                      latency_s=latency, reasoning=self.commander.backend.name)  # fmt: skip
        self.ctx.publish(topics.ASSIGNMENT, msg, worker=worker)
        if self.commander.backend.records_queries:  # an LLM: one entry per call, hit or fallback
            for rec in self.commander.backend.drain_records():
                self.ctx.publish(topics.QUERY_LOG, query_log_msg(rec, request_id=first_id))
        else:
            plan = {self.spec.options[int(o)].name for row in ans.options for o in row}
            self.ctx.publish(topics.QUERY_LOG, pb.CommanderQueryLog(
                request_id=first_id, kind=pb.CommanderQueryLog.KIND_ASSIGNMENT,
                backend=self.commander.backend.name, parsed_json=json.dumps(sorted(plan)),
                latency_s=latency, n_envs_served=len(ans.env_ids), n_states=ans.n_states,
            ))  # fmt: skip
        self.ctx.count("assignments", len(ans.env_ids))
        self.ctx.count("states_asked", ans.n_states)

    def run(self) -> None:
        self.ctx.state = pb.Heartbeat.STATE_RUNNING
        while not self.ctx.stop.is_set():
            try:
                worker, report = self.reports.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.handle(worker, report)
            except Exception:  # a backend bug must not take the commander down
                self.ctx.count("errors")
                log.exception("failed to answer a report from worker %d", worker)

    def close(self) -> None:
        """Persist the LLM cache (when configured) and close the backend's client."""
        self.commander.backend.close()
        if self.board is not None:
            self.board.close()


_KINDS = {
    "assignment": pb.CommanderQueryLog.KIND_ASSIGNMENT,
    "repair": pb.CommanderQueryLog.KIND_REPAIR,
    "weights": pb.CommanderQueryLog.KIND_WEIGHTS,
}


def query_log_msg(rec, request_id: int = 0) -> pb.CommanderQueryLog:
    """A ``llm.QueryRecord`` as the CommanderQueryLog message that the recording keeps."""
    return pb.CommanderQueryLog(
        request_id=request_id, kind=_KINDS.get(rec.kind, 0), backend=rec.backend,
        model=rec.model, prompt=rec.prompt, raw_reply=rec.raw_reply, parsed_json=rec.parsed_json,
        latency_s=rec.latency_s, cache_hit=rec.cache_hit, error=rec.error, attempt=rec.attempt,
        fallback=rec.fallback, repaired=rec.repaired, reasoning=rec.reasoning, n_states=1,
    )  # fmt: skip


def main(cfg: ServiceConfig, stop: threading.Event | None = None) -> int:
    return run_service("commander", cfg, CommanderService, stop)


if __name__ == "__main__":
    service_entry("commander", main, __doc__)
