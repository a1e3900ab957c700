"""TensorBoard scalars of the learner's statistics, under CleanRL's names
(``charts/episodic_return``, ``charts/SPS``, ``losses/value_loss``, ``losses/approx_kl``, ...),
for people who live in TensorBoard (``dagcraft train --tensorboard DIR``, the learner's
``--tensorboard DIR``)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np


def tensorboard_scalars(stats: Mapping[str, Any]) -> dict[str, float]:
    """CleanRL-style scalar names for one update's statistics (the learner's stats dict)."""
    out = {
        "charts/episodic_return": stats["mean_episode_return"],
        "charts/SPS": stats["env_steps_per_s"],
        "charts/goal_success_rate": stats["goal_success_rate"],
        "charts/episodes": stats["episodes"],
        "charts/policy_version": stats["policy_version"],
        "charts/kl_early_stops": stats["kl_early_stops_total"],
        "losses/policy_loss": stats["policy_loss"],
        "losses/value_loss": stats["value_loss"],
        "losses/entropy": stats["entropy"],
        "losses/approx_kl": stats["approx_kl_mean"],
        "losses/approx_kl_max": stats["approx_kl_max"],
        "losses/clipfrac": stats["clipfrac"],
        "losses/explained_variance": stats["explained_variance"],
        "perf/update_seconds": stats["update_seconds"],
    }
    if "policy_lag" in stats:
        out["charts/policy_lag"] = stats["policy_lag"]
    for name, rate in stats["completion"].items():
        out[f"completion/{name}"] = rate
    for agent, v in enumerate(stats["td_error_var"]):
        out[f"td_error/variance_agent_{agent}"] = v
    return {k: float(v) for k, v in out.items() if v is not None and np.isfinite(float(v))}


class TensorBoardLogger:
    """Event files under ``log_dir`` with one scalar per statistic per update (global step: env
    steps), for people who live in TensorBoard."""

    def __init__(self, log_dir: str | Path):
        from torch.utils.tensorboard import SummaryWriter  # imported only when asked for

        self.log_dir = Path(log_dir)
        self.writer = SummaryWriter(str(self.log_dir))

    def log(self, stats: Mapping[str, Any]) -> None:
        step = int(stats["env_steps"])
        for tag, value in tensorboard_scalars(stats).items():
            self.writer.add_scalar(tag, value, step)
        self.writer.flush()

    def log_weights(self, w, env_steps: int) -> None:
        """The Mixing Board's weights in force (a ``WeightUpdate``) and lambda_t."""
        for name, value in zip(w.subtasks, w.ema_weights, strict=False):
            self.writer.add_scalar(f"mixing/weight_{name}", float(value), int(env_steps))
        self.writer.add_scalar("mixing/shaping_lambda", float(w.shaping_lambda), int(env_steps))
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
