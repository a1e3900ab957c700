"""The rollout: what a sim worker hands the learner for one update (in process, or packed into a
``dagcraft.v1.RolloutBatch`` over the bus). Compact on purpose: the learner rebuilds the local
observations from the global state and the options (``obs_from_state``), and computes values
itself.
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

    @property
    def num_steps(self) -> int:
        return self.actions.shape[0]

    @property
    def num_envs(self) -> int:
        return self.actions.shape[1]

    def real_steps(self) -> int:
        """Env steps actually simulated (paused steps excluded)."""
        return int(self.masks.sum())
