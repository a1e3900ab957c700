"""``dagcraft_v0``: the crafting world as a PettingZoo Parallel environment (one env).

| | |
|---|---|
| agents | ``agent_0`` (the lumberjack), ``agent_1`` (the miner); from the world spec |
| actions | ``Discrete(5)``: 0 up, 1 down, 2 left, 3 right, 4 interact |
| observations | ``Box(float32)``: 25 dims in ``obs_mode="hrl"`` (position 2, enemy x/y/hp 3, inventory 10, option one-hot 10), 15 in ``"mixing"`` (position 2, goal embedding 3, inventory 10) |
| reward | shared: -0.01 a step plus each milestone's reward once per episode (thesis Table 2) |
| termination | gold mined or an agent at 0 HP; truncation after ``episode_length`` (800) steps |
| arguments | ``world`` (a WorldSpec; the default world when None), ``obs_mode``, ``enemy_mode`` (``"dynamic"``/``"static"``; the spec's when None), ``render_mode`` (``"rgb_array"`` or None) |

The option (HRL) or goal (Mixing Board) an agent's observation carries is set with
``set_options`` / ``set_goals``; they start at the world's initial options and no goal.
For training, use the vectorized ``CraftSim`` directly: this wrapper steps one env at a time.

Version history: v0 — first release.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from dagcraft.services.sim.core import N_ACTIONS, CraftSim
from dagcraft.world import WorldSpec, load_world


class DagcraftParallelEnv(ParallelEnv):
    metadata: ClassVar[dict] = {
        "name": "dagcraft_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(
        self,
        world: WorldSpec | None = None,
        obs_mode: str = "hrl",
        enemy_mode: str | None = None,
        render_mode: str | None = None,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.world = world if world is not None else load_world()
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(self.world.n_agents)]
        self.agents: list[str] = []
        self.sim = CraftSim(
            self.world, 1, obs_mode=obs_mode, enemy_mode=enemy_mode, auto_reset=False
        )
        self._renderer = None

    @functools.cache  # noqa: B019 - PettingZoo's convention: spaces are memoized per agent
    def observation_space(self, agent: str) -> spaces.Box:
        high = 1.0
        if not self.world.normalize_positions:
            high = float(max(self.world.width, self.world.height) - 1)
        return spaces.Box(0.0, high, shape=(self.sim.obs.shape[2],), dtype=np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(N_ACTIONS)

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            a: self.sim.obs[0, i].copy()
            for i, a in enumerate(self.possible_agents)
            if a in self.agents
        }

    def _infos(self) -> dict[str, dict[str, Any]]:
        inv = self.world.inventory_dict(int(self.sim.bits[0]))
        out = {}
        for i, a in enumerate(self.possible_agents):
            if a in self.agents:
                option = self.world.options[int(self.sim.options[0, i])].name
                out[a] = {"inventory": inv, "option": option, "hp": float(self.sim.hp[0, i])}
        return out

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.agents = self.possible_agents[:]
        self.sim.reset(seed)
        return self._obs(), self._infos()

    def step(self, actions: dict[str, int]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise KeyError(f"no action for {missing}")
        for a, act in actions.items():
            if not self.action_space(a).contains(act):
                raise ValueError(f"invalid action {act!r} for {a}")
        row = np.array([[actions[a] for a in self.possible_agents]], np.intp)
        self.sim.step(row)
        reward = float(self.sim.rewards[0])
        term, trunc = bool(self.sim.terminated[0]), bool(self.sim.truncated[0])
        obs, infos = self._obs(), self._infos()
        rewards = {a: reward for a in self.agents}
        terminations = {a: term for a in self.agents}
        truncations = {a: trunc for a in self.agents}
        if term or trunc:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def set_options(self, options: dict[str, str]) -> None:
        """Set the option each named agent's observation carries (HRL mode)."""
        for a, name in options.items():
            self.sim.options[0, self.possible_agents.index(a)] = self.world.option_index[name]
        self.sim.build_obs()

    def set_goals(self, goals: dict[str, str | None]) -> None:
        """Set the active goal (a target name, or None) of each named agent (Mixing mode)."""
        for a, name in goals.items():
            idx = -1 if name is None else self.world.target_index[name]
            self.sim.goals[0, self.possible_agents.index(a)] = idx
        self.sim.build_obs()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            from dagcraft.render import Renderer

            self._renderer = Renderer(self.world)
        return self._renderer.draw(self.sim, 0)

    def close(self) -> None:
        self._renderer = None


def env(**kwargs) -> DagcraftParallelEnv:
    """PettingZoo-style constructor: ``dagcraft_v0.env()``."""
    return DagcraftParallelEnv(**kwargs)


parallel_env = env
