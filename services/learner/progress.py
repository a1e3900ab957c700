"""Training progress: completion rates over the last finished episodes, first-reach steps, the
90%-goal crossing, and the per-update statistics dict (what TrainingStats carries)."""

from __future__ import annotations

from collections import deque

import numpy as np

from dagcraft.rollout import Rollout
from dagcraft.world import WorldSpec


class EpisodeTracker:
    """Completion rates over the last ``window`` finished episodes (truncated ones included),
    first-reach env steps of every subtask, and the 90%-goal crossing."""

    def __init__(self, spec: WorldSpec, window: int = 1000):
        self.spec = spec
        self.bits: deque[int] = deque(maxlen=window)
        self.returns: deque[float] = deque(maxlen=window)
        self.lengths: deque[int] = deque(maxlen=window)
        self.episodes = 0
        self.first_reach: dict[str, int] = {}
        self.goal_bit = spec.bits(spec.goal_subtasks) if spec.goal_subtasks else 0
        self.steps_to_goal90: int | None = None

    def add(self, episodes: dict[str, np.ndarray], env_steps: int) -> None:
        self.bits.extend(int(b) for b in episodes["final_bits"])
        self.returns.extend(float(r) for r in episodes["final_return"])
        self.lengths.extend(int(n) for n in episodes["final_length"])
        self.episodes += len(episodes["final_bits"])

    def rates(self) -> dict[str, float]:
        if not self.bits:
            return {s.name: 0.0 for s in self.spec.subtasks}
        arr = np.fromiter(self.bits, np.int64)
        return {
            s.name: float(((arr >> self.spec.item_index[s.produces]) & 1).mean())
            for s in self.spec.subtasks
        }

    def goal_rate(self) -> float:
        if not self.bits or not self.goal_bit:
            return 0.0
        arr = np.fromiter(self.bits, np.int64)
        return float(((arr & self.goal_bit) == self.goal_bit).mean())

    def full(self) -> bool:
        return len(self.bits) == self.bits.maxlen

    def state_dict(self) -> dict:
        return {
            k: getattr(self, k)
            for k in ("bits", "returns", "lengths", "episodes", "first_reach", "steps_to_goal90")
        }

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            setattr(self, k, v)


def finish_stats(stats: dict, tracker: EpisodeTracker, ro: Rollout, env_steps: int, dt: float,
                 wall_s: float) -> dict:  # fmt: skip
    """Fold a rollout's finished episodes into the tracker and complete the learner's stats."""
    tracker.add(ro.episodes, env_steps)
    goal = tracker.goal_rate()
    if tracker.steps_to_goal90 is None and tracker.full() and goal >= 0.9:
        tracker.steps_to_goal90 = env_steps
    stats.update(
        env_steps=env_steps,
        episodes=tracker.episodes,
        completion=tracker.rates(),
        goal_success_rate=goal,
        mean_episode_return=float(np.mean(tracker.returns)) if tracker.returns else 0.0,
        env_steps_per_s=ro.real_steps() / dt if dt > 0 else 0.0,
        policy_lag=stats["policy_version"] - 1 - ro.policy_version,
        wall_s=wall_s,
    )
    return stats


def summary_line(s: dict, spec: WorldSpec) -> str:
    comp = " ".join(f"{name[:4]}:{s['completion'][name]:.0%}" for name in spec.topo_order)
    return (
        f"upd {s['update']:4d} | steps {s['env_steps'] / 1e6:6.2f}M | {s['env_steps_per_s'] / 1e3:5.1f}k sps | "
        f"{comp} | kl {s['approx_kl_max']:.4f}{' STOP' if s['early_stop'] else ''}"
    )
