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
    episodes: dict[str, np.ndarray] = field(
        default_factory=dict
    )  # final_bits/return/length/game_over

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
    """Rebuild the agents' local observations from the global state (the layout of
    ``CraftSim.build_obs``): (..., S) and (..., A) -> (..., A, obs_dim) float32."""
    a, slots = spec.n_agents, spec.inventory_slots
    lead = state.shape[:-1]
    pos = state[..., : 2 * a].reshape(*lead, a, 2)
    o = 3 * a
    inv = state[..., o + 3 : o + 3 + slots]
    if mode == "hrl":
        n_opt = len(spec.options)
        out = np.empty((*lead, a, 5 + slots + n_opt), np.float32)
        out[..., 0:2] = pos
        out[..., 2:5] = state[..., None, o : o + 3]
        out[..., 5 : 5 + slots] = inv[..., None, :]
        out[..., 5 + slots :] = np.eye(n_opt, dtype=np.float32)[options]
        return out
    if mode == "mixing":
        from dagcraft.services.sim.core import goal_codes

        out = np.empty((*lead, a, 5 + slots), np.float32)
        out[..., 0:2] = pos
        out[..., 2:5] = goal_codes(len(spec.targets))[options]
        out[..., 5:] = inv[..., None, :]
        return out
    raise ValueError(f"unknown obs mode {mode!r}")
