"""The Mixing Board's safety layer and shaping decay (thesis 5.2, 5.5, eq. 20-21, 25): pure
functions of logits, weights and completion rates. Derived from the world's DAG; no world names."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dagcraft.config import MixingConfig
from dagcraft.world import WorldSpec


def finite(v: Any) -> float:
    """``v`` as a finite float; anything else (None, text, NaN, inf) is 0."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return 0.0
    return f if math.isfinite(f) else 0.0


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


class LambdaSchedule:
    """lambda_t of eq. 25: ``init`` until ``subtask``'s completion first reaches ``rate``, then
    linear to ``final`` over ``decay_updates`` updates, then ``final`` (the start is latched: a
    later drop of the subtask does not restart it). ``subtask=None`` starts at the first step.
    Each :meth:`step` is one update; the step that starts the decay still returns ``init``."""

    def __init__(
        self,
        subtask: str | None = None,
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
    def from_config(cls, cfg: MixingConfig, spec: WorldSpec) -> LambdaSchedule:
        """The schedule of ``cfg`` in world ``spec`` (no trigger subtask: the world's
        bottleneck)."""
        return cls(
            cfg.lambda_trigger_subtask or spec.bottleneck,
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
            self.subtask is None or finite(completion.get(self.subtask, 0.0)) >= self.rate
        ):
            self.started_at = i
        if self.started_at is None:
            self.value = self.init
        else:
            n = i - self.started_at
            frac = 1.0 if self.decay_updates == 0 else min(n / self.decay_updates, 1.0)
            self.value = self.init + (self.final - self.init) * frac
        return self.value
