"""Potential-based reward shaping (thesis eq. 23-24 and 28), vectorized over envs and agents.

Phi(s, g) = D_max - ||p - z_g||_2 and F = gamma * Phi(s') - Phi(s), masked to zero where the
goal is inactive (no goal, IDLE) and on steps that ended an episode (the next state belongs to
a new episode after auto-reset, and Phi of a terminal state is taken as 0 so the shaping
stays policy-invariant).
"""

from __future__ import annotations

import numpy as np


def potential(
    x: np.ndarray, y: np.ndarray, tx: np.ndarray, ty: np.ndarray, d_max: float
) -> np.ndarray:
    """Phi = d_max - Euclidean distance from (x, y) to (tx, ty), in cells, float32."""
    dx = np.subtract(x, tx, dtype=np.float32)
    dy = np.subtract(y, ty, dtype=np.float32)
    return np.float32(d_max) - np.sqrt(dx * dx + dy * dy)


def pbrs(
    phi_prev: np.ndarray, phi_next: np.ndarray, gamma: float, active: np.ndarray
) -> np.ndarray:
    """F = gamma * Phi' - Phi where ``active``, else 0 (eq. 24 before its scale factor)."""
    return np.where(active, np.float32(gamma) * phi_next - phi_prev, np.float32(0.0))
