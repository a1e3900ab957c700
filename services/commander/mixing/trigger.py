"""When the Mixing Board asks its commander (thesis 5.3: the two-stage critic trigger) and when
it undoes an intervention (5.5.2: the auto-rollback of eq. 22)."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from dagcraft.config import MixingConfig
from dagcraft.services.commander.mixing.budget import finite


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
        rates = np.array([finite(completion.get(s, 0.0)) for s in self.subtasks], np.float64)
        if rho is None:
            rho = float(rates.mean()) if rates.size else 0.0
        self.rho.append(finite(rho))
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
