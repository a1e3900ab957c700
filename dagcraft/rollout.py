"""The rollout: what a sim worker hands the learner for one update (in process, or packed into a
``dagcraft.v1.RolloutBatch`` over the bus). Compact on purpose: the learner rebuilds the local
observations from the global state and the options (``obs_from_state``), and computes values
itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dagcraft.world import WorldSpec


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


def obs_from_state(
    spec: WorldSpec, state: np.ndarray, options: np.ndarray, mode: str
) -> np.ndarray:
    """Rebuild the agents' local observations from the global state: (..., S) and (..., A)
    -> (..., A, obs_dim) float32 (the sim's own layout, ``write_obs``)."""
    from dagcraft.services.sim.core import write_obs

    dim = spec.obs_dim_hrl if mode == "hrl" else spec.obs_dim_mixing
    out = np.empty((*state.shape[:-1], spec.n_agents, dim), np.float32)
    return write_obs(spec, out, state, options, mode)


def state_from_raw(spec: WorldSpec, raw: dict[str, np.ndarray]) -> np.ndarray:
    """The float global state from the raw integer state arrays (``CraftSim.raw_state``)."""
    from dagcraft.services.sim.core import write_state

    lead = raw["bits"].shape
    out = np.empty((*lead, spec.state_dim), np.float32)
    return write_state(
        spec, out, *(raw[k] for k in ("x", "y", "hp", "ex", "ey", "ehp", "bits", "t"))
    )
