"""Generalized Advantage Estimation (Schulman et al. 2016) as a pure function."""

from __future__ import annotations

import numpy as np


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    gamma: float,
    lam: float,
    masks: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns for a time-major rollout.

    Shapes: ``rewards`` (T, ...), ``values`` (T + 1, ...) with the bootstrap value of the state
    after the last step at index T, ``dones`` (T, ...) broadcastable to ``rewards`` — True when
    step t ended its episode (the next state is a fresh episode, so nothing is bootstrapped
    across it). ``masks`` (T, ...) marks real transitions: a masked step (an env paused while
    its commander answers) is skipped, its advantage copied from the next real step without
    discount, so the recursion links the real steps on either side of a pause.

    ``A_t = delta_t + gamma * lam * (1 - done_t) * A_{t+1}``,
    ``delta_t = r_t + gamma * (1 - done_t) * V_{t+1} - V_t``; returns = A + V.
    """
    rewards = np.asarray(rewards, dtype=np.float32)
    values = np.asarray(values, dtype=np.float32)
    t_len = rewards.shape[0]
    if values.shape[0] != t_len + 1:
        raise ValueError(f"values needs T + 1 = {t_len + 1} rows, got {values.shape[0]}")
    not_done = 1.0 - np.broadcast_to(np.asarray(dones, dtype=np.float32), rewards.shape)
    real = None if masks is None else np.broadcast_to(np.asarray(masks, dtype=bool), rewards.shape)
    adv = np.zeros_like(rewards)
    last = np.zeros(rewards.shape[1:], np.float32)
    next_value = values[t_len].copy()
    for t in range(t_len - 1, -1, -1):
        delta = rewards[t] + gamma * next_value * not_done[t] - values[t]
        step = delta + gamma * lam * not_done[t] * last
        if real is None:
            last = step
            next_value = values[t]
        else:
            last = np.where(real[t], step, last)
            next_value = np.where(real[t], values[t], next_value)
        adv[t] = last
    return adv, adv + values[:t_len]
