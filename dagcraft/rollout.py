"""The rollout: what a sim worker hands the learner for one update (in process, or packed into a
``dagcraft.v1.RolloutBatch`` over the bus). Compact on purpose: the learner rebuilds the local
observations from the global state and the options (``layout.obs_from_state``), and computes
values itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Rollout:
    state: np.ndarray  # (T+1, N, S) float32 global state; row T is the bootstrap state
    options: np.ndarray  # (T+1, N, A) int8 option (HRL) or goal + 1 (mixing) each agent acted under
    actions: np.ndarray  # (T, N, A) int8
    logp: np.ndarray  # (T, N, A) float32 behaviour log-probabilities
    rewards: np.ndarray  # (T, N, A) float32 total reward per agent (env + shaping)
    env_rewards: np.ndarray  # (T, N) float32 the environment's own reward
    dones: np.ndarray  # (T, N) bool: the step ended its episode
    masks: np.ndarray  # (T, N) bool: a real transition (False: env paused, awaiting the commander)
    policy_version: int = 0
    worker: int = 0
    # finished episodes: final_bits, final_return, final_length, game_over (one entry each)
    episodes: dict[str, np.ndarray] = field(default_factory=dict)
    # the raw integer state (CraftSim.RAW), (T+1, N, ...): what a rollout ships over the bus
    raw: dict[str, np.ndarray] = field(default_factory=dict)
    env_offset: int = 0  # global id of this shard's first env
    # per item: the first step t of this rollout at which any env gained it (-1: none), so the
    # learner counts first-reach env steps exactly, whatever the transport
    first_gain: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    commander_queries: int = 0  # the worker's commander requests so far (cumulative)
    staleness_resets: int = 0  # the worker's staleness triggers so far (cumulative)
    collect_s: float = 0.0  # seconds the worker took to collect it

    @property
    def num_steps(self) -> int:
        return self.actions.shape[0]

    @property
    def num_envs(self) -> int:
        return self.actions.shape[1]

    def real_steps(self) -> int:
        """Env steps actually simulated (paused steps excluded)."""
        return int(self.masks.sum())


def first_gain_steps(first_gain: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """Per item, the real env steps of a rollout up to and including the step of its first gain
    (``first_gain`` -1: -1), counting every env of the rollout: what ``env_steps`` before the
    update plus this gives is the env step at which the item was first reached."""
    real_upto = np.cumsum(masks.sum(axis=1))
    out = np.full(len(first_gain), -1, np.int64)
    hit = first_gain >= 0
    out[hit] = real_upto[first_gain[hit]]
    return out


def concat_rollouts(parts: list[Rollout]) -> Rollout:
    """Join shards of one update along the env axis (the learner waits for all of them)."""
    if len(parts) == 1:
        return parts[0]
    parts = sorted(parts, key=lambda r: r.env_offset)
    cat = {k: np.concatenate([getattr(p, k) for p in parts], axis=1)
           for k in ("state", "options", "actions", "logp", "rewards", "env_rewards", "dones", "masks")}  # fmt: skip
    episodes = {k: np.concatenate([p.episodes[k] + (p.env_offset if k == "env_id" else 0) for p in parts])
                for k in parts[0].episodes}  # fmt: skip
    raw = {k: np.concatenate([p.raw[k] for p in parts], axis=1) for k in parts[0].raw}
    gains = np.stack([p.first_gain for p in parts])
    first = np.where((gains >= 0).any(axis=0), np.where(gains >= 0, gains, 1 << 30).min(axis=0), -1)
    return Rollout(
        **cat,
        policy_version=min(p.policy_version for p in parts),
        worker=-1,
        episodes=episodes,
        raw=raw,
        first_gain=first.astype(np.int32),
        commander_queries=sum(p.commander_queries for p in parts),
        staleness_resets=sum(p.staleness_resets for p in parts),
        collect_s=max(p.collect_s for p in parts),
    )
