"""The Mixing Board (thesis chapter 5), called once per PPO update, and its asynchronous bridge
to the commander backend (5.7)."""

from __future__ import annotations

import copy
import dataclasses
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dagcraft.config import MixingConfig
from dagcraft.services.commander.mixing.budget import (
    LambdaSchedule,
    apply_guardrails,
    clip_logits,
    ema,
    guardrail_mask,
    softmax_budget,
)
from dagcraft.services.commander.mixing.report import (
    Intervention,
    ParsedWeights,
    _agents,
    parse_weights_reply,
    situation_report,
    weight_keys,
)
from dagcraft.services.commander.mixing.trigger import CriticTrigger, Rollback, TriggerResult
from dagcraft.world import WorldSpec


@dataclass
class Reply:
    """A finished backend query: the reply ``text``, or ``error`` when every attempt failed."""

    prompt: str
    text: str | None
    tag: Any = None
    cached: bool = False
    attempts: int = 0
    latency_s: float = 0.0
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.text is not None


_STOP = object()


class WeightBridge:
    """The async bridge of 5.7: :meth:`submit` enqueues a prompt and returns at once; a daemon
    thread asks the backend (``backend.ask_weights(prompt)``) with retries (retry k waits
    ``2**k * backoff_base_s`` through the injectable ``sleep``, up to ``max_retries``; then the
    failure is counted and reported as a :class:`Reply` with ``error``). The backend owns the
    prompt cache (bounded), the circuit breaker and the query records, as for assignments; a
    reply that did not parse is dropped from its cache with :meth:`invalidate`. Results become
    pending and are taken with :meth:`take_pending` at the next update boundary.
    ``threaded=False`` runs each query inline in :meth:`submit` (for fast, local backends).
    :meth:`close` stops and joins the thread."""

    def __init__(
        self,
        backend,
        *,
        max_retries: int = 3,
        backoff_base_s: float = 1.0,
        sleep: Callable[[float], Any] = time.sleep,
        threaded: bool = True,
    ):
        self.backend = backend
        self.max_retries, self.backoff_base_s = max_retries, backoff_base_s
        self.sleep = sleep
        self.counters = {"submitted": 0, "calls": 0, "cache_hits": 0, "retries": 0, "failures": 0}
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._outstanding = 0
        self._pending: list[Reply] = []
        self._inflight: dict[int, tuple[str, Any]] = {}  # submitted, not finished: seq -> item
        self._seq = 0
        self._queue: queue.Queue = queue.Queue()
        self._closed = False
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="weight-bridge", daemon=True)
            self._thread.start()

    # ---- main-thread side ---------------------------------------------------------------------
    def submit(self, prompt: str, tag: Any = None) -> None:
        """Queue ``prompt`` (``tag`` travels with its reply); returns immediately."""
        if self._closed:
            raise RuntimeError("WeightBridge is closed")
        with self._lock:
            self.counters["submitted"] += 1
        self._enqueue(prompt, tag)

    def _enqueue(self, prompt: str, tag: Any) -> None:
        with self._lock:
            self._outstanding += 1
            seq, self._seq = self._seq, self._seq + 1
            self._inflight[seq] = (prompt, tag)
        if self._thread is None:
            self._process(seq, prompt, tag)
        else:
            self._queue.put((seq, prompt, tag))

    def take_pending(self) -> list[Reply]:
        """The replies finished since the last call, oldest first (and clear them)."""
        with self._lock:
            out, self._pending = self._pending, []
        return out

    @property
    def in_flight(self) -> int:
        """Queries submitted and not finished yet."""
        with self._lock:
            return self._outstanding

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until every submitted query finished; False on timeout."""
        with self._idle:
            return self._idle.wait_for(lambda: self._outstanding == 0, timeout)

    def state_dict(self) -> dict[str, Any]:
        """The counters, the finished replies not taken yet, and the queries still in flight
        (asked again by :meth:`load_state_dict`: a reply is never lost to a checkpoint)."""
        with self._lock:
            return copy.deepcopy({"counters": self.counters, "pending": self._pending,
                                  "inflight": [self._inflight[k] for k in sorted(self._inflight)]})  # fmt: skip

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` (on a fresh bridge): in-flight queries are submitted again."""
        state = copy.deepcopy(dict(state))
        with self._lock:
            self.counters.update(state["counters"])
            self._pending = list(state["pending"])
        for prompt, tag in state["inflight"]:
            self._enqueue(prompt, tag)

    def invalidate(self, prompt: str) -> None:
        """Forget the backend's cached reply to ``prompt`` (it did not parse)."""
        self.backend.forget_weights(prompt)

    def close(self, timeout: float | None = 10.0) -> None:
        """Stop the worker thread after the queued prompts and join it."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join(timeout)

    def __enter__(self) -> WeightBridge:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- worker side --------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            self._process(*item)

    def _process(self, seq: int, prompt: str, tag: Any) -> None:
        t0 = time.monotonic()
        reply = self._call(prompt, tag)
        reply.latency_s = time.monotonic() - t0
        with self._idle:
            self.counters["cache_hits"] += reply.cached
            self._pending.append(reply)
            self._inflight.pop(seq, None)
            self._outstanding -= 1
            self._idle.notify_all()

    def _call(self, prompt: str, tag: Any) -> Reply:
        error = ""
        for k in range(self.max_retries + 1):
            with self._lock:
                self.counters["calls"] += 1
            try:
                text, cached = self.backend.ask_weights(prompt)
                if not isinstance(text, str):
                    raise TypeError(f"the backend returned {type(text).__name__}, not str")
                return Reply(prompt, text, tag, cached=cached, attempts=k + 1)
            except Exception as e:  # a backend failure of any kind is retried, then counted
                error = f"{type(e).__name__}: {e}"
                if k < self.max_retries:
                    with self._lock:
                        self.counters["retries"] += 1
                    self.sleep(2**k * self.backoff_base_s)
        with self._lock:
            self.counters["failures"] += 1
        return Reply(prompt, None, tag, attempts=self.max_retries + 1, error=error)


# =============================================================================================
# The board
# =============================================================================================


class MixingBoard:
    """The commander side of the Mixing Board, called once per PPO update.

    ``backend`` answers the weight queries (a commander ``Backend`` with ``weights=True``: an
    LLM through the one cached, fault-tolerant LLM path, or the scripted hierarchy); a fast
    one (``backend.fast``) inline, any other on the :class:`WeightBridge`'s thread
    (``threaded`` overrides). ``backend=None`` runs the trigger with nobody to ask.
    ``weights`` start uniform (each K / n) and always sum to the budget K."""

    COUNTERS = (
        "interventions",
        "triggers",
        "queries",
        "parse_failures",
        "unknown_keys",
        "cache_hits",
        "backend_failures",
        "superseded",
        "rollbacks",
        "shift_queries",
    )

    def __init__(
        self,
        spec: WorldSpec,
        cfg: MixingConfig | None = None,
        backend=None,
        *,
        sleep: Callable[[float], Any] = time.sleep,
        threaded: bool | None = None,
    ):
        self.spec = spec
        self.cfg = cfg = cfg or MixingConfig()
        sub = cfg.lambda_trigger_subtask
        if sub is not None and sub not in spec.subtask_by_name:
            raise ValueError(
                f"lambda_trigger_subtask '{sub}' is not a subtask of world '{spec.name}' "
                f"(subtasks: {', '.join(spec.subtask_by_name)})"
            )
        if backend is not None and not backend.weights:
            raise ValueError(f"commander backend {backend.name!r} does not answer weight queries")
        self.K = cfg.budget_for(spec)
        n = len(spec.targets)
        self.weights = np.full(n, self.K / n, np.float64)
        # ema_mode per_update: the latest reply's vector (after the guardrails), which every
        # update blends the weights toward (None: no reply yet); the one before the armed
        # intervention comes back with a rollback
        self.target: np.ndarray | None = None
        self._armed_target: np.ndarray | None = None
        self.aliases: dict[str, str] = dict(spec.display_names)
        self._shift: tuple[int, dict[str, str], bool] | None = None
        self.backend = backend
        self.backend_name = backend.name if backend is not None else "none"
        self.bridge: WeightBridge | None = None
        if backend is not None:
            on_thread = not backend.fast if threaded is None else threaded
            self.bridge = WeightBridge(backend, sleep=sleep, threaded=on_thread,
                                       max_retries=cfg.max_retries, backoff_base_s=cfg.backoff_base_s)  # fmt: skip
        self.trigger = CriticTrigger([s.name for s in spec.subtasks], cfg)
        self.rollback = Rollback(cfg.rollback_window, cfg.rollback_drop)
        self.lam = LambdaSchedule.from_config(cfg, spec)
        self.lambda_value = cfg.lambda_init
        self.memory: list[Intervention] = []
        self.counters = dict.fromkeys(self.COUNTERS, 0)
        self._armed_for: Intervention | None = None
        self.last_prompt: str | None = None

    # ---- the prompt space -------------------------------------------------------------------
    def set_alias(self, target_name: str, new_display: str) -> None:
        """Rename a target in the prompt space only (semantic shift, thesis 7.4.3): reports and
        reply keys use ``new_display`` from now on; nothing else changes."""
        if target_name not in self.spec.target_index:
            raise ValueError(
                f"unknown target '{target_name}' (targets: {', '.join(self.spec.target_index)})"
            )
        if not isinstance(new_display, str) or not new_display.strip():
            raise ValueError("a display name must be a non-empty string")
        weight_keys(self.spec, {**self.aliases, target_name: new_display})  # no key collision
        self.aliases[target_name] = new_display
        if self.backend is not None:  # its own prompts and replies use the new name too
            self.backend.set_alias(target_name, new_display)

    def schedule_shift(
        self, at_update: int | None, aliases: Mapping[str, str], *, query: bool = False
    ) -> None:
        """Semantic shift at an update (thesis 7.4.3): the aliases are checked now (unknown
        target, empty name, key collision -> ValueError) and applied by ``on_update(at_update)``.
        ``query``: at that update also ask the commander once with the renamed report (a
        "Periodic check"), whether or not the critic trigger fires; a converged run keeps the
        trigger shut, so without it the LLM may never see the new names."""
        if at_update is None or not aliases:
            self._shift = None
            return
        for target, display in aliases.items():
            if target not in self.spec.target_index:
                raise ValueError(
                    f"shift: unknown target '{target}' (targets: {', '.join(self.spec.target_index)})"
                )
            if not isinstance(display, str) or not display.strip():
                raise ValueError(f"shift: target '{target}' needs a non-empty display name")
        weight_keys(self.spec, {**self.aliases, **aliases})
        self._shift = (int(at_update), dict(aliases), bool(query))

    def report(
        self,
        trigger: TriggerResult | str | None,
        completion: Mapping[str, float],
        td_mean: float | Sequence[float],
        td_var: float | Sequence[float],
    ) -> str:
        """The situation report for the current state (see :func:`situation_report`)."""
        return situation_report(
            self.spec,
            trigger=trigger,
            completion=completion,
            td_mean=td_mean,
            td_var=td_var,
            weights=self.weights,
            memory=self.memory,
            display_names=self.aliases,
            allowed=guardrail_mask(self.spec, completion, self.cfg.guardrail_threshold),
            budget=self.K,
            memory_size=self.cfg.memory_size,
            logit_clip=self.cfg.logit_clip,
        )

    # ---- one PPO update ----------------------------------------------------------------------
    def on_update(
        self,
        update: int,
        completion: Mapping[str, float],
        td_mean: float | Sequence[float],
        td_var: float | Sequence[float],
        mean_env_reward: float,
        success_rate: float | None = None,
    ) -> dict[str, Any]:
        """Process one update's statistics (completion: subtask -> rate in [0, 1]; TD stats per
        agent or already averaged). In order: replies that became pending are applied (the
        newest successful one; parse -> clip -> softmax -> guardrails -> EMA; with ``ema_mode:
        per_update`` an update that applies no reply moves the weights one more EMA step toward
        the latest reply's vector, 5.5.1), the rollback is checked, the trigger runs (a fire
        submits a query, answered at a later boundary), and lambda advances. Returns a dict:
        ``weights`` (list, sums to K), ``lambda``,
        ``budget_k``, ``subtasks`` (target names), ``intervention`` (the applied one as a dict,
        else None), ``weight_vector`` (WeightVector fields when the weights changed by an
        intervention or a rollback, else None), ``rolled_back``, ``trigger`` (the fired
        :class:`TriggerResult` as a dict, or None), ``parse_error`` and ``counters``. Every value is plain JSON-able Python."""
        shift = self._shift
        shifted = shift is not None and update == shift[0]
        if shifted:
            for target, display in shift[1].items():
                self.set_alias(target, display)
        tm, tv = _agents(td_mean), _agents(td_var)
        td_m = float(tm.mean()) if tm.size else math.nan
        td_v = float(tv.mean()) if tv.size else math.nan
        if self.memory:  # the TD-error delta of the latest intervention, measured so far
            self.memory[-1].td_mean_after, self.memory[-1].td_var_after = td_m, td_v

        out: dict[str, Any] = {
            "update": update,
            "intervention": None,
            "weight_vector": None,
            "rolled_back": False,
            "trigger": None,
            "parse_error": None,
        }

        # 1. the rollback test sees this update's reward (earned under the current weights)
        if self.cfg.rollback:
            restore = self.rollback.observe(mean_env_reward)
            if restore is not None and self._armed_for is not None:
                undone = self._armed_for
                undone.rolled_back = True
                self.weights = restore
                self.target = self._armed_target
                self.counters["rollbacks"] += 1
                out["rolled_back"] = True
                out["weight_vector"] = self._vector(undone, update, rolled_back=True)
            if not self.rollback.armed:
                self._armed_for = self._armed_target = None

        # 2. pending replies: apply the newest successful one
        replies = self.bridge.take_pending() if self.bridge is not None else []
        good = []
        for r in replies:
            if r.cached:
                self.counters["cache_hits"] += 1
            if r.ok:
                good.append(r)
            else:
                self.counters["backend_failures"] += 1
        self.counters["superseded"] += max(0, len(good) - 1)
        if good:
            reply = good[-1]
            try:
                parsed = parse_weights_reply(reply.text or "", self.spec, self.aliases)
            except ValueError as e:
                self.counters["parse_failures"] += 1
                out["parse_error"] = str(e)
                if self.bridge is not None:
                    self.bridge.invalidate(reply.prompt)
            else:
                it = self._apply(update, parsed, reply, completion, td_m, td_v)
                out["intervention"] = it.as_dict(self.spec)
                out["weight_vector"] = self._vector(it, update, rolled_back=False)

        # 2b. ema_mode per_update: an update that applied no reply and undid none moves the
        # weights one more EMA step toward the latest reply's vector (eq. 21 every update)
        if (
            self.cfg.ema
            and self.cfg.ema_mode == "per_update"
            and self.target is not None
            and out["intervention"] is None
            and not out["rolled_back"]
        ):
            self.weights = ema(self.target, self.weights, self.cfg.ema_alpha)

        # 3. the critic trigger
        res = self.trigger.update(completion, td_v, success_rate)
        if res is not None:
            self.counters["triggers"] += 1
            out["trigger"] = dataclasses.asdict(res)
            if self.bridge is not None:
                prompt = self.report(res, completion, tm, tv)
                self.last_prompt = prompt
                self.counters["queries"] += 1
                self.bridge.submit(prompt, tag=res)
        if shifted and shift[2] and res is None and self.bridge is not None:
            prompt = self.report(None, completion, tm, tv)  # "Periodic check (no trigger)."
            self.last_prompt = prompt
            self.counters["queries"] += 1
            self.counters["shift_queries"] += 1
            self.bridge.submit(prompt, tag="semantic shift")

        # 4. shaping decay
        self.lambda_value = self.lam.step(completion)
        out.update(
            weights=self.weights.tolist(),
            weights_by_target={t.name: float(self.weights[t.index]) for t in self.spec.targets},
            subtasks=[t.name for t in self.spec.targets],
            budget_k=self.K,
            counters=dict(self.counters),
        )
        out["lambda"] = self.lambda_value
        return out

    def _apply(
        self,
        update: int,
        parsed: ParsedWeights,
        reply: Reply,
        completion: Mapping[str, float],
        td_m: float,
        td_v: float,
    ) -> Intervention:
        cfg = self.cfg
        self.counters["unknown_keys"] += len(parsed.unknown_keys)
        clipped = clip_logits(parsed.logits, cfg.logit_clip, cfg.logit_sum_clip)
        soft = softmax_budget(clipped, cfg.tau, self.K)
        mask = guardrail_mask(self.spec, completion, cfg.guardrail_threshold)
        guarded = apply_guardrails(soft, mask, self.spec, self.K)
        previous = self.weights.copy()
        new = ema(guarded, previous, cfg.ema_alpha) if cfg.ema else guarded.copy()
        self.counters["interventions"] += 1
        tag = reply.tag
        trig = tag.reason if isinstance(tag, TriggerResult) else (str(tag) if tag else "")
        stage = tag.stage if isinstance(tag, TriggerResult) else ""
        it = Intervention(
            id=self.counters["interventions"],
            update=update,
            trigger=trig,
            stage=stage,
            reasoning=parsed.reasoning,
            raw_logits=parsed.logits.copy(),
            clipped_logits=clipped,
            softmax=soft,
            guarded=guarded,
            weights=new.copy(),
            previous=previous,
            td_mean_before=td_m,
            td_var_before=td_v,
            unknown_keys=list(parsed.unknown_keys),
            missing=list(parsed.missing),
            cached=reply.cached,
        )
        self.weights = new
        previous_target, self.target = self.target, guarded.copy()
        self.memory.append(it)
        del self.memory[: max(0, len(self.memory) - max(cfg.memory_size, 1) * 10)]  # bounded
        if cfg.rollback and self.rollback.arm(previous):
            self._armed_for, self._armed_target = it, previous_target
        return it

    def _vector(self, it: Intervention, update: int, rolled_back: bool) -> dict[str, Any]:
        """WeightVector fields (weights on the K scale: divide by budget_k for fractions;
        ``trigger`` is the short gate name, "plateau" / "failsafe", or "rollback")."""
        return {
            "intervention_id": it.id,
            "update": update,
            "subtasks": [t.name for t in self.spec.targets],
            "raw_logits": it.raw_logits.tolist(),
            "softmax_weights": it.softmax.tolist(),
            "ema_weights": self.weights.tolist(),
            "reasoning": it.reasoning,
            "trigger": "rollback" if rolled_back else it.stage,
            "rolled_back": rolled_back,
            "budget_k": self.K,
        }

    # ---- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs to go on as a straight one (a deep copy): the weights
        in force and the EMA's target, lambda_t and its schedule, the trigger's windows, eta and
        cooldown, the rollback's memory and what it is armed for, the episodic memory, the
        aliases and a scheduled shift, the counters, and the bridge's replies not applied yet
        (and queries still in flight). The backend's own state (caches) is its
        ``state_dict``: the commander driver saves it once, for both query kinds."""
        armed = None
        if self._armed_for is not None:
            armed = next((i for i, it in enumerate(self.memory) if it is self._armed_for), None)
        return copy.deepcopy({
            "weights": self.weights, "target": self.target, "armed_target": self._armed_target,
            "armed_for": armed, "armed_intervention": self._armed_for if armed is None else None,
            "memory": self.memory, "counters": self.counters, "aliases": self.aliases,
            "shift": self._shift, "lambda_value": self.lambda_value, "last_prompt": self.last_prompt,
            "trigger": _fields(self.trigger, _TRIGGER_STATE),
            "rollback": _fields(self.rollback, _ROLLBACK_STATE),
            "lambda_schedule": _fields(self.lam, _LAMBDA_STATE),
            "weight_queries": self.bridge.state_dict() if self.bridge is not None else None,
        })  # fmt: skip

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` into a board built with the same world and config."""
        state = copy.deepcopy(dict(state))
        weights = np.asarray(state["weights"], np.float64)
        if weights.shape != self.weights.shape:
            raise ValueError(
                f"Mixing Board checkpoint: {weights.size} weights for {self.weights.size} targets"
            )
        self.weights = weights
        self.target, self._armed_target = state["target"], state["armed_target"]
        self.memory = list(state["memory"])
        i = state["armed_for"]
        self._armed_for = self.memory[i] if i is not None else state["armed_intervention"]
        self.counters.update(state["counters"])
        for target, display in state["aliases"].items():
            if self.aliases.get(target) != display:
                self.set_alias(target, display)
        self._shift = state["shift"]
        self.lambda_value, self.last_prompt = state["lambda_value"], state["last_prompt"]
        for obj, key in ((self.trigger, "trigger"), (self.rollback, "rollback"),
                         (self.lam, "lambda_schedule")):  # fmt: skip
            for name, value in state[key].items():
                setattr(obj, name, value)
        if self.bridge is not None and state["weight_queries"] is not None:
            self.bridge.load_state_dict(state["weight_queries"])

    # ---- lifecycle --------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the bridge's thread."""
        if self.bridge is not None:
            self.bridge.close()

    def __enter__(self) -> MixingBoard:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# what of the trigger, the rollback and the lambda schedule changes as a run goes (their
# settings come from the config, which a resumed run has too)
_TRIGGER_STATE = ("rho", "per_subtask", "var", "eta", "cooldown_left", "updates", "fires",
                  "last_z", "last_gate")  # fmt: skip
_ROLLBACK_STATE = ("history", "pre_mean", "restore", "post", "last_drop")
_LAMBDA_STATE = ("steps", "started_at", "value")


def _fields(obj: Any, names: Sequence[str]) -> dict[str, Any]:
    return {name: getattr(obj, name) for name in names}
