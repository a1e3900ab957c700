"""The Mixing Board's commander side (thesis chapter 5): from training statistics to weights.

Once per PPO update the learner hands the board its statistics (per-subtask completion rates,
per-agent TD-error mean and variance, mean environment reward). The board

1. applies a commander reply that became *pending* since the last update (5.7): the reply's
   JSON logits are parsed (5.4), clipped (5.5), turned into a budget-preserving weight vector by
   a temperature softmax (eq. 20), masked by the DAG guardrails (5.2), and blended into the
   active weights by an EMA (eq. 21);
2. checks the auto-rollback (eq. 22; off by default, as in the thesis's experiments);
3. runs the two-stage critic trigger (5.3: plateau gate, then TD-variance z-score, eqs. 18-19)
   and, when it fires, builds the situation report (5.4) and submits it to the backend through
   the asynchronous :class:`WeightBridge` (5.7): training goes on with the previous weights;
4. advances the shaping decay lambda_t (eq. 25).

The weight vector is indexed by ``spec.targets`` (one weight per target: in the default world
wood, stone, workbench, iron, bridge, enemy, gold) and always sums to the budget K.
Defaults are Table 3's values (:class:`MixingConfig`). Plain Python + NumPy: the commander
service (and an in-process trainer) call it; nothing here touches the bus or torch.

Choices where the thesis is silent (see the docstrings for details):

- **Sum clip** (W_bound = 15): after each logit is clipped to [-3, 3], if the sum exceeds 15
  the positive logits are scaled down together so the sum equals 15 (ranking and signs kept).
- **Guardrail**: a target is allowed when at least one of its subtasks has every (transitive)
  prerequisite subtask reached, i.e. completion >= ``guardrail_threshold`` (the completion-rate
  analogue of ``WorldSpec.feasible_targets``); disallowed weights are zeroed and the rest is
  rescaled to the budget.
- **rho** (the plateau gate's success rate) is the mean completion rate over all subtasks of
  the world, unless the caller supplies a success rate.
"""

from __future__ import annotations

import dataclasses
import json
import math
import queue
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dagcraft.config import MixingConfig
from dagcraft.world import WorldSpec

__all__ = [
    "INSTRUCTION",
    "CriticTrigger",
    "Intervention",
    "LambdaSchedule",
    "MixingBoard",
    "MixingConfig",
    "ParsedWeights",
    "Reply",
    "Rollback",
    "ScriptedWeights",
    "TriggerResult",
    "WeightBridge",
    "apply_guardrails",
    "clip_logits",
    "ema",
    "guardrail_mask",
    "parse_weights_reply",
    "situation_report",
    "softmax_budget",
    "target_depths",
    "weight_key",
    "weight_keys",
]

# The instruction of thesis 5.4, quoted verbatim in every situation report.
INSTRUCTION = (
    "Your output values represent unnormalized log-probabilities (logits). They will be "
    "processed via a temperature-scaled softmax function and scaled to maintain a constant total "
    "reward budget. Focus on the RELATIVE MAGNITUDE and PRIORITY RANKING of subtasks."
)


# =============================================================================================
# The safety layer: clip, softmax budget, EMA, guardrails (5.2, 5.5)
# =============================================================================================


def clip_logits(
    c: Sequence[float] | np.ndarray, clip: float = 3.0, sum_clip: float = 15.0
) -> np.ndarray:
    """Bound raw logits (5.5): NaN/inf become 0, each logit is clipped to [-clip, clip], and
    when the sum exceeds ``sum_clip`` the positive logits are scaled down by one common factor
    so the sum equals ``sum_clip`` exactly (negative logits and the ranking are kept; only an
    upper bound on the sum, as in the thesis). Counting the non-finite values is the caller's
    business (``np.count_nonzero(~np.isfinite(c))``). Returns a new float64 array."""
    x = np.array(c, dtype=np.float64, copy=True).reshape(-1)
    x[~np.isfinite(x)] = 0.0
    np.clip(x, -clip, clip, out=x)
    total = float(x.sum())
    if total > sum_clip:
        pos = x > 0
        p = float(x[pos].sum())
        n = total - p
        # total > sum_clip > 0 implies p > sum_clip - n >= 0, so the factor lies in [0, 1).
        x[pos] *= (sum_clip - n) / p
    return x


def softmax_budget(c: Sequence[float] | np.ndarray, tau: float = 0.5, K: float = 7.0) -> np.ndarray:
    """Eq. 20: ``K * softmax(c / tau)``, with the maximum subtracted before exponentiation, so
    the result is positive and sums to K (up to rounding) for any finite input, however large.
    Non-finite entries are treated as 0 (clip first; see :func:`clip_logits`)."""
    x = np.array(c, dtype=np.float64, copy=True).reshape(-1)
    if x.size == 0:
        return x
    x[~np.isfinite(x)] = 0.0
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        z = (x - x.max()) / tau  # <= 0; may be -inf for extreme spreads, exp(-inf) = 0
        e = np.exp(z)
    return K * e / e.sum()  # the max entry gives exp(0) = 1, so the sum is in [1, n]


def ema(
    new: Sequence[float] | np.ndarray, old: Sequence[float] | np.ndarray, alpha: float
) -> np.ndarray:
    """Eq. 21: ``alpha * new + (1 - alpha) * old``. A convex combination, so if both sum to K
    the result does too (the budget is kept)."""
    return alpha * np.asarray(new, np.float64) + (1.0 - alpha) * np.asarray(old, np.float64)


def guardrail_mask(
    spec: WorldSpec, completion: Mapping[str, float], threshold: float = 0.01
) -> np.ndarray:
    """The DAG guardrail (5.2, Step 1) on completion rates: one bool per ``spec.targets``.

    A subtask is *reached* when its completion rate is >= ``threshold`` (missing = 0); a
    subtask is *unlocked* when all its transitive prerequisites (``spec.prerequisites``) are
    reached. A target is allowed when at least one of its subtasks is unlocked: the workbench
    is allowed once wood and stone are reached (for the pickaxe), not only once iron is. This
    is the completion-rate analogue of ``WorldSpec.feasible_targets``; targets whose subtasks
    are mastered stay allowed (the planner masks done items per env by inventory). Root
    targets (a subtask with no prerequisites) are always allowed. Derived from the spec's DAG:
    another world gets its own mask."""

    def reached(name: str) -> bool:
        v = completion.get(name, 0.0)
        try:
            v = float(v)
        except (TypeError, ValueError):
            return False
        return math.isfinite(v) and v >= threshold

    unlocked = {s.name: all(reached(p) for p in spec.prerequisites(s.name)) for s in spec.subtasks}
    return np.array([any(unlocked[s] for s in t.subtasks) for t in spec.targets], dtype=bool)


def _root_mask(spec: WorldSpec) -> np.ndarray:
    roots = {s.name for s in spec.subtasks if not s.requires}
    return np.array([any(s in roots for s in t.subtasks) for t in spec.targets], dtype=bool)


def apply_guardrails(
    weights: Sequence[float] | np.ndarray,
    mask: Sequence[bool] | np.ndarray,
    spec: WorldSpec,
    budget: float | None = None,
) -> np.ndarray:
    """Zero the weights of disallowed targets and rescale the allowed ones to ``budget`` (the
    input's sum when None). If no target is allowed, the budget goes to the root targets; if
    the allowed weights sum to 0, the budget is spread evenly over them."""
    w = np.asarray(weights, np.float64).copy()
    m = np.asarray(mask, bool).copy()
    k = float(w.sum()) if budget is None else float(budget)
    if not m.any():
        m = _root_mask(spec)
        if not m.any():  # a DAG always has a root; guard against a malformed caller anyway
            m[:] = True
    w[~m] = 0.0
    s = float(w[m].sum())
    if s > 0 and math.isfinite(s):
        w[m] *= k / s
    else:
        w[m] = k / int(m.sum())
    return w


# =============================================================================================
# Shaping decay (eq. 25)
# =============================================================================================


class LambdaSchedule:
    """lambda_t of eq. 25: ``init`` until ``subtask``'s completion first reaches ``rate``, then
    linear to ``final`` over ``decay_updates`` updates, then ``final`` (the start is latched: a
    later drop of the subtask does not restart it). ``subtask=None`` starts at the first step.
    Each :meth:`step` is one update; the step that starts the decay still returns ``init``."""

    def __init__(
        self,
        subtask: str | None = "bridge",
        rate: float = 0.4,
        init: float = 1.0,
        final: float = 0.01,
        decay_updates: int = 500,
    ):
        self.subtask, self.rate = subtask, rate
        self.init, self.final, self.decay_updates = init, final, decay_updates
        self.steps = 0  # updates stepped so far
        self.started_at: int | None = None  # step index at which the decay began
        self.value = init

    @classmethod
    def from_config(cls, cfg: MixingConfig) -> LambdaSchedule:
        return cls(
            cfg.lambda_trigger_subtask,
            cfg.lambda_trigger_rate,
            cfg.lambda_init,
            cfg.lambda_final,
            cfg.lambda_decay_updates,
        )

    def step(self, completion: Mapping[str, float]) -> float:
        """Advance one update and return lambda_t for the next rollout."""
        i = self.steps
        self.steps += 1
        if self.started_at is None and (
            self.subtask is None or _finite(completion.get(self.subtask, 0.0)) >= self.rate
        ):
            self.started_at = i
        if self.started_at is None:
            self.value = self.init
        else:
            n = i - self.started_at
            frac = 1.0 if self.decay_updates == 0 else min(n / self.decay_updates, 1.0)
            self.value = self.init + (self.final - self.init) * frac
        return self.value


# =============================================================================================
# The two-stage critic trigger (5.3)
# =============================================================================================


@dataclass(frozen=True)
class TriggerResult:
    """A fire of the critic trigger: why (``reason``), at which call, and the numbers."""

    update: int  # the trigger's own update counter (0-based calls of update())
    stage: str  # which stage-1 gate opened: "plateau" or "failsafe" (stage 2 passed too)
    reason: str  # human-readable, for the situation report and logs
    z: float  # the TD-variance z-score of eq. 19
    threshold: float  # z_sigma / max(eta, 0.1) at the time of the fire
    rho_recent: float
    rho_older: float
    td_var: float


class CriticTrigger:
    """Two-stage gate of 5.3, evaluated once per PPO update.

    Stage 1 opens on a plateau (eq. 18: ``|mean(rho, last W) - mean(rho, W before)| < eps``,
    rho = the mean completion rate over ``subtasks`` or a supplied success rate) or on the
    failsafe (some subtask stayed within (stuck_low, stuck_high) and moved by at most eps over
    the last 2W updates); neither opens while every subtask stayed mastered (completion >=
    ``stuck_high``) over the last W updates: a plateau at the top is convergence, there is
    nothing to rescue. Stage 2 (eq. 19) fires when the TD-error variance ``var_t`` (mean
    over agents) has ``z = (var_t - mean(H)) / std(H) > z_sigma / max(eta, 0.1)``, H = the
    previous ``z_window`` variances (the current one excluded; std floored at
    1e-6 * max(1, |mean|)). A fire multiplies eta by ``eta_decay`` and closes the trigger for
    ``cooldown`` updates. Nothing fires before 2W updates of rho and
    ``min(min_history, z_window)`` earlier TD variances were seen. The history always advances
    (also during the cooldown); a non-finite td_var is left out of it and cannot fire."""

    def __init__(self, subtasks: Sequence[str], cfg: MixingConfig | None = None):
        self.cfg = cfg or MixingConfig()
        self.subtasks = tuple(subtasks)
        w = self.cfg.plateau_window
        self.rho: deque[float] = deque(maxlen=2 * w)
        self.per_subtask: deque[np.ndarray] = deque(maxlen=2 * w)
        self.var: deque[float] = deque(maxlen=self.cfg.z_window)
        self.eta = 1.0
        self.cooldown_left = 0
        self.updates = 0
        self.fires = 0
        self.last_z: float | None = None
        self.last_gate: str | None = None  # "plateau", "failsafe" or None (closed)

    @property
    def threshold(self) -> float:
        """The current z threshold ``z_sigma / max(eta, 0.1)``."""
        return self.cfg.z_sigma / max(self.eta, 0.1)

    def zscore(self, td_var: float) -> float | None:
        """z of eq. 19 for a candidate variance against the current history (None: too short)."""
        if len(self.var) < max(2, min(self.cfg.min_history, self.cfg.z_window)):
            return None
        h = np.asarray(self.var, np.float64)
        mean, std = float(h.mean()), float(h.std())
        std = max(std, 1e-6 * max(1.0, abs(mean)))
        return (float(td_var) - mean) / std

    def _gate(self) -> tuple[str | None, float, float, str]:
        w, eps = self.cfg.plateau_window, self.cfg.plateau_eps
        if len(self.rho) < 2 * w:
            return None, math.nan, math.nan, ""
        r = np.asarray(self.rho, np.float64)
        older, recent = float(r[:w].mean()), float(r[w:].mean())
        h = np.stack(self.per_subtask)  # (2W, subtasks)
        if self.subtasks and bool((h[w:] >= self.cfg.stuck_high).all()):
            # every subtask mastered over the last W updates: a flat rho at the top is
            # convergence, not stalled production (5.3.1); an intervention here can only
            # reorder the goals of a converged policy (docs/decisions.md, Mixing Board)
            return None, recent, older, ""
        if abs(recent - older) < eps:
            text = (
                f"plateau: mean success rate {recent:.3f} over the last {w} updates vs "
                f"{older:.3f} over the {w} before (|change| {abs(recent - older):.3f} < {eps:g})"
            )
            return "plateau", recent, older, text
        lo, hi = h.min(axis=0), h.max(axis=0)
        stuck = (lo > self.cfg.stuck_low) & (hi < self.cfg.stuck_high) & (hi - lo <= eps)
        if stuck.any():
            j = int(np.flatnonzero(stuck)[0])
            text = (
                f"failsafe: subtask '{self.subtasks[j]}' stuck at {h[-1, j]:.0%} completion "
                f"(range {hi[j] - lo[j]:.3f} <= {eps:g} over the last {2 * w} updates)"
            )
            return "failsafe", recent, older, text
        return None, recent, older, ""

    def update(
        self, completion: Mapping[str, float], td_var: float, rho: float | None = None
    ) -> TriggerResult | None:
        """Record one update's statistics; return a :class:`TriggerResult` when it fires."""
        t = self.updates
        self.updates += 1
        rates = np.array([_finite(completion.get(s, 0.0)) for s in self.subtasks], np.float64)
        if rho is None:
            rho = float(rates.mean()) if rates.size else 0.0
        self.rho.append(_finite(rho))
        self.per_subtask.append(rates)
        v = float(td_var) if td_var is not None else math.nan
        z = self.zscore(v) if math.isfinite(v) else None
        self.last_z = z
        gate, recent, older, text = self._gate()
        self.last_gate = gate
        if math.isfinite(v):
            self.var.append(v)
        if self.cooldown_left > 0:
            self.cooldown_left -= 1
            return None
        if gate is None or z is None:
            return None
        thr = self.threshold
        if not z > thr:
            return None
        self.fires += 1
        self.eta *= self.cfg.eta_decay
        self.cooldown_left = self.cfg.cooldown
        reason = f"{text}; TD-error variance {v:.4g} has z-score {z:.2f} > threshold {thr:.2f}"
        return TriggerResult(t, gate, reason, float(z), thr, recent, older, v)


def _finite(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return 0.0
    return f if math.isfinite(f) else 0.0


# =============================================================================================
# Auto-rollback (5.5.2, eq. 22)
# =============================================================================================


class Rollback:
    """Eq. 22's failsafe. :meth:`observe` every update's mean env reward; :meth:`arm` at an
    intervention with the weights active before it: the pre mean is the mean of the last
    ``window`` observed rewards (fewer if fewer were seen). After ``window`` further
    observations the post mean is compared: it fires (returns the weights to restore) when
    ``(pre - post) / |pre| > drop``. With pre == 0 the denominator is floored at 1e-12, so
    any decrease from a zero baseline counts as a drop. Each arming is evaluated once; a new
    arming replaces a pending one."""

    def __init__(self, window: int = 25, drop: float = 0.20):
        self.window, self.drop = window, drop
        self.history: deque[float] = deque(maxlen=window)
        self.pre_mean: float | None = None
        self.restore: np.ndarray | None = None
        self.post: list[float] = []
        self.last_drop: float | None = None

    @property
    def armed(self) -> bool:
        return self.restore is not None

    def arm(self, restore: Sequence[float] | np.ndarray) -> bool:
        """Start watching an intervention; False (not armed) when no reward was observed yet."""
        if not self.history:
            self.restore = None
            return False
        self.pre_mean = float(np.mean(self.history))
        self.restore = np.asarray(restore, np.float64).copy()
        self.post = []
        return True

    def disarm(self) -> None:
        self.restore, self.pre_mean, self.post = None, None, []

    def observe(self, reward: float) -> np.ndarray | None:
        """Record one update's mean env reward; the weights to restore when the rollback fires."""
        r = float(reward)
        if not math.isfinite(r):
            return None
        self.history.append(r)
        if self.restore is None or self.pre_mean is None:
            return None
        self.post.append(r)
        if len(self.post) < self.window:
            return None
        pre, post = self.pre_mean, float(np.mean(self.post))
        self.last_drop = (pre - post) / max(abs(pre), 1e-12)
        restore = self.restore
        self.disarm()
        return restore if self.last_drop > self.drop else None


# =============================================================================================
# The prompt space: display names, the situation report, reply parsing (5.4)
# =============================================================================================

_NON_ALNUM = re.compile(r"[^0-9a-z]")


def weight_key(display: str) -> str:
    """The JSON key of a target: ``w_`` + its display name lowercased, every character that is
    not an ASCII letter or digit replaced by ``_`` ("Furnace" -> ``w_furnace``)."""
    return "w_" + _NON_ALNUM.sub("_", display.lower())


def weight_keys(spec: WorldSpec, display_names: Mapping[str, str] | None = None) -> dict[str, int]:
    """JSON key -> target index under the given display names (a target name missing from
    ``display_names`` keeps the spec's display). ValueError when two targets share a key."""
    names = {**spec.display_names, **(display_names or {})}
    out: dict[str, int] = {}
    for t in spec.targets:
        key = weight_key(names[t.name])
        if key in out:
            other = spec.targets[out[key]].name
            raise ValueError(f"targets '{other}' and '{t.name}' share the weight key '{key}'")
        out[key] = t.index
    return out


def target_depths(spec: WorldSpec) -> np.ndarray:
    """Depth of each target in the DAG: the least depth of its subtasks, a subtask's depth being
    the longest chain of prerequisites below it (roots 0)."""
    depth: dict[str, int] = {}
    for name in spec.topo_order:
        sub = spec.subtask_by_name[name]
        depth[name] = max((depth[spec.producer[r].name] + 1 for r in sub.requires), default=0)
    return np.array([min(depth[s] for s in t.subtasks) for t in spec.targets], dtype=np.int64)


@dataclass
class Intervention:
    """One applied commander reply (the episodic memory of 5.4 and the WeightVector record)."""

    id: int
    update: int
    trigger: str  # the trigger's reason text ("" when none)
    stage: str  # "plateau" / "failsafe" (the trigger's gate), or "" when none
    reasoning: str
    raw_logits: np.ndarray  # as parsed (missing targets 0)
    clipped_logits: np.ndarray
    softmax: np.ndarray  # eq. 20 on the clipped logits, sums to K
    guarded: np.ndarray  # after the DAG guardrails, sums to K
    weights: np.ndarray  # applied (after the EMA when enabled), sums to K
    previous: np.ndarray  # the weights active before
    td_mean_before: float
    td_var_before: float
    td_mean_after: float | None = None  # the latest TD stats while this was the last one
    td_var_after: float | None = None
    unknown_keys: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    cached: bool = False
    rolled_back: bool = False

    def as_dict(self, spec: WorldSpec) -> dict[str, Any]:
        return {
            "intervention_id": self.id,
            "update": self.update,
            "subtasks": [t.name for t in spec.targets],
            "raw_logits": self.raw_logits.tolist(),
            "clipped_logits": self.clipped_logits.tolist(),
            "softmax_weights": self.softmax.tolist(),
            "guarded_weights": self.guarded.tolist(),
            "ema_weights": self.weights.tolist(),
            "previous_weights": self.previous.tolist(),
            "reasoning": self.reasoning,
            "trigger": self.trigger,
            "stage": self.stage,
            "unknown_keys": list(self.unknown_keys),
            "missing": list(self.missing),
            "cached": self.cached,
            "rolled_back": self.rolled_back,
        }


def _agents(x: float | Sequence[float] | np.ndarray) -> np.ndarray:
    return np.atleast_1d(np.asarray(x, np.float64)).reshape(-1)


def situation_report(
    spec: WorldSpec,
    *,
    trigger: TriggerResult | str | None,
    completion: Mapping[str, float],
    td_mean: float | Sequence[float],
    td_var: float | Sequence[float],
    weights: Sequence[float] | np.ndarray,
    memory: Sequence[Intervention],
    display_names: Mapping[str, str] | None = None,
    allowed: Sequence[bool] | np.ndarray | None = None,
    budget: float | None = None,
    memory_size: int = 3,
    logit_clip: float = 3.0,
) -> str:
    """The prompt of thesis 5.4: (1) the trigger reason with its z-score, (2) completion per
    target's subtasks noting mastered (>= 95%) ones, (3) per-agent TD-error statistics, (4) the
    current weights, (5) the last ``memory_size`` interventions with their TD-error deltas; then
    the logit instruction and the JSON schema, keyed ``w_<display>`` under the *current*
    display names (aliases), so the original name of an aliased target never appears."""
    names = {**spec.display_names, **(display_names or {})}
    keys = {t.index: weight_key(names[t.name]) for t in spec.targets}
    w = np.asarray(weights, np.float64)
    k = float(w.sum()) if budget is None else float(budget)
    lines = [
        f"You are the Commander of {spec.n_agents} cooperative agents in a crafting grid-world. "
        "Each target below is a place where subtasks are done; a planner sends the agents to the "
        "feasible target with the highest base reward x weight. You set the weights.",
        "",
        "## 1. Why you are asked",
    ]
    if isinstance(trigger, TriggerResult):
        lines.append(f"{trigger.reason} (stage: {trigger.stage}, z = {trigger.z:.2f}).")
    else:
        lines.append(str(trigger) if trigger else "Periodic check (no trigger).")
    lines += ["", "## 2. Subtask completion rates (fraction of episodes; >= 95% = mastered)"]
    for t in spec.targets:
        parts = []
        for s in t.subtasks:
            rate = _finite(completion.get(s, 0.0))
            tag = " (mastered)" if rate >= 0.95 else ""
            parts.append(f"{rate:.1%}{tag}" if t.subtasks == (t.name,) else f"{s} {rate:.1%}{tag}")
        locked = allowed is not None and not bool(allowed[t.index])
        suffix = " [locked: prerequisites not reached yet]" if locked else ""
        lines.append(f"- {names[t.name]}: {', '.join(parts)}{suffix}")
    tm, tv = _agents(td_mean), _agents(td_var)
    lines += ["", "## 3. Critic TD-error statistics"]
    lines.append(f"mean {float(tm.mean()):.4g}, variance {float(tv.mean()):.4g} (over agents)")
    for a in range(max(tm.size, tv.size)):
        m = f"{tm[a]:.4g}" if a < tm.size else "n/a"
        v = f"{tv[a]:.4g}" if a < tv.size else "n/a"
        lines.append(f"- agent {a}: mean {m}, variance {v}")
    lines += ["", f"## 4. Current weights (sum = budget {k:g})"]
    lines += [f"- {keys[t.index]}: {w[t.index]:.3f}" for t in spec.targets]
    lines += ["", f"## 5. Your last {memory_size} interventions"]
    recent = list(memory)[-memory_size:] if memory_size > 0 else []
    if not recent:
        lines.append("None yet.")
    for it in recent:
        top = sorted(spec.targets, key=lambda t: -it.weights[t.index])[:3]
        applied = ", ".join(f"{keys[t.index]} {it.weights[t.index]:.2f}" for t in top)
        if it.td_var_after is None:
            delta = "TD-error change not measured yet"
        else:
            dv = it.td_var_after - it.td_var_before
            dm = (it.td_mean_after or 0.0) - it.td_mean_before
            delta = (
                f"TD-error variance {it.td_var_before:.4g} -> {it.td_var_after:.4g} "
                f"(delta {dv:+.4g}), mean delta {dm:+.4g}"
            )
        flag = " [rolled back]" if it.rolled_back else ""
        lines.append(f"- #{it.id} at update {it.update}: top weights {applied}; {delta}{flag}")
        if it.reasoning:
            lines.append(f"  reasoning: {it.reasoning}")
    lines += [
        "",
        "## Your answer",
        INSTRUCTION,
        f"Values outside [-{logit_clip:g}, {logit_clip:g}] are clipped. Locked targets get no "
        "weight whatever you answer. Reply with exactly one JSON object:",
        "{",
        '  "reasoning": "<1-2 sentences>",',
    ]
    body = [f'  "{keys[t.index]}": <float, logit>' for t in spec.targets]
    lines += [b + ("," if i < len(body) - 1 else "") for i, b in enumerate(body)]
    lines.append("}")
    return "\n".join(lines)


@dataclass
class ParsedWeights:
    """A parsed commander reply: one logit per ``spec.targets`` (missing ones 0)."""

    logits: np.ndarray
    reasoning: str
    unknown_keys: list[str]
    missing: list[str]  # target names the reply gave no value for


def _keep_constant(name: str) -> str:
    return name  # NaN / Infinity / -Infinity stay strings: non-numeric, so an error if used


_DECODER = json.JSONDecoder(parse_constant=_keep_constant)
_TRAILING_COMMA = re.compile(r",(\s*[}\]])")
_MAX_BRACES = 1000  # bound the scan of pathological text


def _json_objects(text: str):
    """Yield the top-level JSON objects embedded in ``text``, in order."""
    i, tried = 0, 0
    while tried < _MAX_BRACES:
        i = text.find("{", i)
        if i < 0:
            return
        tried += 1
        try:
            obj, end = _DECODER.raw_decode(text, i)
        except (ValueError, RecursionError):
            i += 1
            continue
        if isinstance(obj, dict):
            yield obj
            i = end
        else:
            i += 1


def _number(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float | str):
        raise ValueError(f"'{key}' has a non-numeric value (a {type(v).__name__})")
    try:
        f = float(v)  # numeric strings ("1.5") are accepted
    except (ValueError, OverflowError):
        raise ValueError(f"'{key}' has a non-numeric value: {str(v)[:60]!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"'{key}' has a non-finite value: {str(v)[:60]!r}")
    return f


def parse_weights_reply(
    text: str, spec: WorldSpec, display_names: Mapping[str, str] | None = None
) -> ParsedWeights:
    """Parse a commander reply (5.4) into one logit per target.

    Takes the first JSON object in ``text`` that holds a known key (code fences and prose
    around it are fine; a trailing comma is forgiven; if the object nests the weights one
    level down, e.g. under "weights", they are used). Keys match ``w_<display>`` of the
    *current* display names case-insensitively; other keys (but "reasoning") are ignored
    and reported in ``unknown_keys``; targets without a key get logit 0 and are listed in
    ``missing``. A known key with a non-numeric or non-finite value is an error. Raises
    ``ValueError`` (and nothing else) when there is no JSON object, no known key, or a bad
    value; the logits returned are always finite."""
    if not isinstance(text, str):
        raise ValueError(f"the reply is not text but {type(text).__name__}")
    key_map = weight_keys(spec, display_names)
    try:
        return _parse(text, spec, key_map)
    except RecursionError:
        raise ValueError("the reply's JSON is nested too deeply") from None


def _parse(text: str, spec: WorldSpec, key_map: dict[str, int]) -> ParsedWeights:
    def known(d: dict) -> bool:
        return any(k.strip().lower() in key_map for k in d)

    chosen: dict | None = None
    found = False
    for candidate in (text, _TRAILING_COMMA.sub(r"\1", text)):
        for obj in _json_objects(candidate):
            found = True
            if known(obj):
                chosen = obj
                break
            inner = next((v for v in obj.values() if isinstance(v, dict) and known(v)), None)
            if inner is not None:
                chosen = {**obj, **inner}
                break
        if chosen is not None:
            break
    if not found:
        raise ValueError("no JSON object found in the reply")
    if chosen is None:
        expected = ", ".join(key_map)
        raise ValueError(f"the reply's JSON has no known weight key (expected {expected})")
    logits = np.zeros(len(spec.targets), np.float64)
    seen: set[int] = set()
    unknown: list[str] = []
    reasoning = ""
    for raw_key, v in chosen.items():
        key = raw_key.strip().lower()
        if key == "reasoning":
            reasoning = v if isinstance(v, str) else json.dumps(v)
        elif key in key_map:
            j = key_map[key]
            logits[j] = _number(raw_key, v)
            seen.add(j)
        elif not isinstance(v, dict) or not known(v):
            unknown.append(raw_key)
    missing = [t.name for t in spec.targets if t.index not in seen]
    return ParsedWeights(logits, reasoning, unknown, missing)


# =============================================================================================
# Backends and the asynchronous bridge (5.7)
# =============================================================================================


class ScriptedWeights:
    """A fixed priority hierarchy from the DAG, so the loop runs with no LLM: a target's logit
    is ``top - step * depth`` (:func:`target_depths`), so deeper targets get lower logits than
    their prerequisites. In the default world (top 3, step 0.5, tau 0.5) the softmax weights
    are about wood 2.42, stone 2.42, workbench 0.89, bridge 0.89, iron 0.33, enemy 0.04,
    gold 0.02: the thesis's Qwen profile (wood = stone 2.33, workbench 1.51, iron 0.38, 7.2).
    :meth:`ask` renders it as a JSON reply under the current display names (pass a live dict,
    e.g. the board's aliases), so it goes through the same parsing as an LLM's reply."""

    name = "scripted"

    def __init__(
        self,
        spec: WorldSpec,
        display_names: Mapping[str, str] | None = None,
        top: float = 3.0,
        step: float = 0.5,
    ):
        self.spec = spec
        self.display_names = display_names if display_names is not None else spec.display_names
        self.logits = top - step * target_depths(spec).astype(np.float64)
        self.calls = 0

    def weights(self, report: str) -> tuple[np.ndarray, str]:
        """The fixed logits (one per target) and a reasoning line; the report is not read."""
        self.calls += 1
        return self.logits.copy(), "Scripted DAG hierarchy: prerequisites before what they unlock."

    def ask(self, prompt: str) -> str:
        logits, reasoning = self.weights(prompt)
        names = {**self.spec.display_names, **self.display_names}
        reply: dict[str, Any] = {"reasoning": reasoning}
        for t in self.spec.targets:
            reply[weight_key(names[t.name])] = round(float(logits[t.index]), 6)
        return json.dumps(reply)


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
    thread calls ``ask(prompt) -> str`` with retries (retry k waits ``2**k * backoff_base_s``
    through the injectable ``sleep``, up to ``max_retries``; then the failure is counted and
    reported as a :class:`Reply` with ``error``). Replies are cached by prompt text (a hit
    reuses the reply without calling the backend; :meth:`invalidate` drops a bad one). Results
    become pending and are taken with :meth:`take_pending` at the next update boundary.
    ``threaded=False`` runs each query inline in :meth:`submit` (for fast, local backends).
    :meth:`close` stops and joins the thread."""

    def __init__(
        self,
        ask: Callable[[str], str],
        *,
        max_retries: int = 3,
        backoff_base_s: float = 1.0,
        sleep: Callable[[float], Any] = time.sleep,
        cache: bool = True,
        threaded: bool = True,
    ):
        self.ask = ask
        self.max_retries, self.backoff_base_s = max_retries, backoff_base_s
        self.sleep = sleep
        self.use_cache = cache
        self.cache: dict[str, str] = {}
        self.counters = {"submitted": 0, "calls": 0, "cache_hits": 0, "retries": 0, "failures": 0}
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._outstanding = 0
        self._pending: list[Reply] = []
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
            self._outstanding += 1
        if self._thread is None:
            self._process(prompt, tag)
        else:
            self._queue.put((prompt, tag))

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

    def invalidate(self, prompt: str) -> None:
        """Forget the cached reply of ``prompt`` (e.g. it did not parse)."""
        with self._lock:
            self.cache.pop(prompt, None)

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

    def _process(self, prompt: str, tag: Any) -> None:
        t0 = time.monotonic()
        with self._lock:
            hit = self.cache.get(prompt) if self.use_cache else None
            if hit is not None:
                self.counters["cache_hits"] += 1
        if hit is not None:
            reply = Reply(prompt, hit, tag, cached=True, attempts=0)
        else:
            reply = self._call(prompt, tag)
        reply.latency_s = time.monotonic() - t0
        with self._idle:
            if reply.ok and self.use_cache and not reply.cached:
                self.cache[prompt] = reply.text  # type: ignore[assignment]
            self._pending.append(reply)
            self._outstanding -= 1
            self._idle.notify_all()

    def _call(self, prompt: str, tag: Any) -> Reply:
        error = ""
        for k in range(self.max_retries + 1):
            with self._lock:
                self.counters["calls"] += 1
            try:
                text = self.ask(prompt)
                if not isinstance(text, str):
                    raise TypeError(f"the backend returned {type(text).__name__}, not str")
                return Reply(prompt, text, tag, attempts=k + 1)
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

    ``ask`` is an LLM backend ``prompt -> reply text`` (run in the :class:`WeightBridge`'s
    thread); with ``ask=None`` the :class:`ScriptedWeights` backend answers inline (``scripted``
    defaults to ``ask is None``; ``scripted=False`` without ``ask`` runs the trigger with no
    backend). ``weights`` start uniform (each K / n) and always sum to the budget K."""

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
        ask: Callable[[str], str] | None = None,
        scripted: bool | None = None,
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
        if scripted is None:
            scripted = ask is None
        if scripted and ask is not None:
            raise ValueError("give either an ask backend or scripted=True, not both")
        self.K = cfg.budget_for(spec)
        n = len(spec.targets)
        self.weights = np.full(n, self.K / n, np.float64)
        self.aliases: dict[str, str] = dict(spec.display_names)
        self._shift: tuple[int, dict[str, str], bool] | None = None
        self.scripted: ScriptedWeights | None = None
        self.bridge: WeightBridge | None = None
        common = {"max_retries": cfg.max_retries, "backoff_base_s": cfg.backoff_base_s}
        if scripted:
            self.scripted = ScriptedWeights(spec, self.aliases)
            self.backend_name = self.scripted.name
            inline = True if threaded is None else not threaded
            self.bridge = WeightBridge(
                self.scripted.ask, sleep=sleep, threaded=not inline, **common
            )
        elif ask is not None:
            self.backend_name = getattr(ask, "name", "llm")
            on_thread = True if threaded is None else threaded
            self.bridge = WeightBridge(ask, sleep=sleep, threaded=on_thread, **common)
        else:
            self.backend_name = "none"
        self.trigger = CriticTrigger([s.name for s in spec.subtasks], cfg)
        self.rollback = Rollback(cfg.rollback_window, cfg.rollback_drop)
        self.lam = LambdaSchedule.from_config(cfg)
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
        self.aliases[target_name] = new_display  # in place: the scripted backend reads it live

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
        newest successful one; parse -> clip -> softmax -> guardrails -> EMA), the rollback is
        checked, the trigger runs (a fire submits a query, answered at a later boundary), and
        lambda advances. Returns a dict: ``weights`` (list, sums to K), ``lambda``,
        ``budget_k``, ``subtasks`` (target names), ``intervention`` (the applied one as a dict,
        else None), ``weight_vector`` (WeightVector fields when the weights changed by an
        intervention or a rollback, else None), ``rolled_back``, ``trigger`` (the fired
        :class:`TriggerResult` as a dict, or None), ``queries`` (the replies taken, for query
        logs), ``parse_error`` and ``counters``. Every value is plain JSON-able Python."""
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
            "queries": [],
            "parse_error": None,
        }

        # 1. the rollback test sees this update's reward (earned under the current weights)
        if self.cfg.rollback:
            restore = self.rollback.observe(mean_env_reward)
            if restore is not None and self._armed_for is not None:
                undone = self._armed_for
                undone.rolled_back = True
                self.weights = restore
                self.counters["rollbacks"] += 1
                out["rolled_back"] = True
                out["weight_vector"] = self._vector(undone, update, rolled_back=True)
            if not self.rollback.armed:
                self._armed_for = None

        # 2. pending replies: apply the newest successful one
        replies = self.bridge.take_pending() if self.bridge is not None else []
        good = []
        for r in replies:
            out["queries"].append(
                {
                    "prompt": r.prompt,
                    "raw_reply": r.text or "",
                    "error": r.error or "",
                    "cache_hit": r.cached,
                    "attempt": r.attempts,
                    "latency_s": r.latency_s,
                    "backend": self.backend_name,
                }
            )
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
        self.memory.append(it)
        del self.memory[: max(0, len(self.memory) - max(cfg.memory_size, 1) * 10)]  # bounded
        if cfg.rollback and self.rollback.arm(previous):
            self._armed_for = it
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

    # ---- lifecycle --------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the bridge's thread."""
        if self.bridge is not None:
            self.bridge.close()

    def __enter__(self) -> MixingBoard:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
