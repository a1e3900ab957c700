"""The observation and global-state layout: the one definition both the sim (which builds
observations every step) and the learner (which rebuilds them from a rollout's state) use.

Nothing here knows a world's names: sizes come from the ``WorldSpec``. Action ids are part of
the layout (the actor's output size is ``N_ACTIONS``).
"""

from __future__ import annotations

import functools

import numpy as np

from dagcraft.world import WorldSpec

# Action ids.
UP, DOWN, LEFT, RIGHT, INTERACT = range(5)
N_ACTIONS = 5

OBS_MODES = ("hrl", "mixing")


def goal_bits(n_targets: int) -> int:
    """Width of the Mixing Board's goal code: enough bits for every target plus "none", at
    least 3 (the thesis's 3-dim embedding, which holds 7 targets)."""
    return max(3, (n_targets).bit_length())


def goal_codes(n_targets: int) -> np.ndarray:
    """The Mixing Board's goal embedding, indexed by goal + 1: the binary code of (target index
    + 1) over :func:`goal_bits` bits, so it names which goal is active, never where it is; row 0
    (all zeros) is "no active goal". Every target of any world has its own code."""
    bits = goal_bits(n_targets)
    codes = (np.arange(n_targets + 1)[:, None] >> np.arange(bits)) & 1
    return codes.astype(np.float32)


def write_state(spec: WorldSpec, out, x, y, hp, ex, ey, ehp, bits, t) -> np.ndarray:
    """The global state (the critic's input, before options) into ``out`` (..., state_dim):
    [x_i, y_i for each agent | hp_i / agent_hp | enemy x, y, hp / enemy hp | inventory slots |
    t / episode_length]. Works on any leading shape: (N,) in the sim, (T+1, N) in the learner."""
    f32 = np.float32
    a, slots = spec.n_agents, spec.inventory_slots
    sx = f32(1.0 / (spec.width - 1)) if spec.normalize_positions else f32(1.0)
    sy = f32(1.0 / (spec.height - 1)) if spec.normalize_positions else f32(1.0)

    def scaled(src, scale, dst) -> None:  # dst = float32(src) * scale, in one call
        np.multiply(src, scale, out=dst, dtype=f32, casting="unsafe")

    scaled(x, sx, out[..., 0 : 2 * a : 2])
    scaled(y, sy, out[..., 1 : 2 * a : 2])
    scaled(hp, f32(1.0 / spec.agent_hp), out[..., 2 * a : 3 * a])
    o = 3 * a
    e_scale = f32(1.0 / spec.enemy.hp) if spec.enemy is not None else f32(0.0)
    scaled(ex, sx, out[..., o])
    scaled(ey, sy, out[..., o + 1])
    scaled(ehp, e_scale, out[..., o + 2])
    # take, not fancy indexing: ~2x faster at these sizes (docs/benchmarks.md, Simulator)
    out[..., o + 3 : o + 3 + slots] = spec.inventory_table.take(bits, axis=0)
    scaled(t, f32(1.0 / spec.episode_length), out[..., -1])
    return out


def write_obs(spec: WorldSpec, out, state, per_agent, mode: str) -> np.ndarray:
    """Local observations (..., A, obs_dim) from the global state and, per agent, the option
    index (``mode="hrl"``) or goal + 1 (``"mixing"``, 0 = no goal). The one definition of the
    observation layout: the sim and the learner both build observations with it."""
    a, slots = spec.n_agents, spec.inventory_slots
    o = 3 * a
    out[..., 0] = state[..., 0 : 2 * a : 2]
    out[..., 1] = state[..., 1 : 2 * a : 2]
    if mode == "hrl":
        out[..., 2:5] = state[..., None, o : o + 3]
        out[..., 5 : 5 + slots] = state[..., None, o + 3 : o + 3 + slots]
        out[..., 5 + slots :] = _eye(len(spec.options)).take(per_agent, axis=0)
    elif mode == "mixing":
        g = goal_bits(len(spec.targets))
        out[..., 2 : 2 + g] = goal_codes(len(spec.targets)).take(per_agent, axis=0)
        out[..., 2 + g : 2 + g + slots] = state[..., None, o + 3 : o + 3 + slots]
    else:
        raise ValueError(f"unknown obs mode {mode!r}")
    return out


@functools.cache
def _eye(n: int) -> np.ndarray:
    return np.eye(n, dtype=np.float32)


def obs_from_state(
    spec: WorldSpec, state: np.ndarray, options: np.ndarray, mode: str
) -> np.ndarray:
    """Rebuild the agents' local observations from the global state: (..., S) and (..., A)
    -> (..., A, obs_dim) float32 (the sim's own layout, ``write_obs``)."""
    dim = spec.obs_dim_hrl if mode == "hrl" else spec.obs_dim_mixing
    out = np.empty((*state.shape[:-1], spec.n_agents, dim), np.float32)
    return write_obs(spec, out, state, options, mode)


def state_from_raw(spec: WorldSpec, raw: dict[str, np.ndarray]) -> np.ndarray:
    """The float global state from the raw integer state arrays (``CraftSim.raw_state``)."""
    lead = raw["bits"].shape
    out = np.empty((*lead, spec.state_dim), np.float32)
    return write_state(
        spec, out, *(raw[k] for k in ("x", "y", "hp", "ex", "ey", "ehp", "bits", "t"))
    )
