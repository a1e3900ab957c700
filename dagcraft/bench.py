"""Benchmarks: scripts that print numbers (never timed tests). ``dagcraft bench sim ...``"""

from __future__ import annotations

import os
import platform
import time
from datetime import UTC, datetime
from typing import Any

import numpy as np

from dagcraft.world import WorldSpec


def machine() -> dict[str, Any]:
    return {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "processor": platform.processor() or platform.machine(),
        "date": datetime.now(UTC).strftime("%Y-%m-%d"),
    }


def bench_sim(
    spec: WorldSpec,
    *,
    envs: int = 1024,
    seconds: float = 5.0,
    obs_mode: str = "hrl",
    enemy_mode: str | None = None,
    seed: int = 0,
    pettingzoo_seconds: float | None = None,
) -> dict[str, Any]:
    """Step ``envs`` environments with uniformly random actions for ``seconds``.

    ``env_steps_per_s`` counts environment steps (each moves both agents and includes the
    observation and global-state building). Actions are drawn up front (a block of 256 steps,
    cycled) so the figure measures the simulator, not the random generator. Also steps the
    PettingZoo wrapper one env at a time for comparison.
    """
    from dagcraft.services.sim.core import N_ACTIONS, CraftSim

    sim = CraftSim(spec, envs, obs_mode=obs_mode, enemy_mode=enemy_mode, seed=seed)
    sim.reset(seed)
    rng = np.random.default_rng(seed)
    block = rng.integers(0, N_ACTIONS, size=(256, envs, spec.n_agents))
    for i in range(20):  # warm-up
        sim.step(block[i])
    steps = episodes = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for i in range(len(block)):
            sim.step(block[i])
            episodes += len(sim.done_ids)
        steps += len(block)
    wall = time.perf_counter() - start
    out: dict[str, Any] = {
        "benchmark": "sim",
        "world": spec.name,
        "envs": envs,
        "obs_mode": obs_mode,
        "enemy_mode": sim.enemy_mode,
        "steps": steps,
        "seconds": round(wall, 3),
        "env_steps_per_s": round(steps * envs / wall),
        "us_per_step_call": round(wall / steps * 1e6, 1),
        "episodes_finished": episodes,
    }
    pz = _bench_pettingzoo(spec, obs_mode, seed, pettingzoo_seconds or min(seconds, 3.0))
    out.update(pz)
    out["machine"] = machine()
    return out


def _bench_pettingzoo(spec: WorldSpec, obs_mode: str, seed: int, seconds: float) -> dict[str, Any]:
    from dagcraft.services.sim.pettingzoo_env import DagcraftParallelEnv

    env = DagcraftParallelEnv(spec, obs_mode=obs_mode)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 5, size=(4096, spec.n_agents)).tolist()
    agents = env.possible_agents
    steps = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for row in actions:
            if not env.agents:
                env.reset()
            env.step(dict(zip(agents, row, strict=True)))
        steps += len(actions)
    wall = time.perf_counter() - start
    return {"pettingzoo_env_steps_per_s": round(steps / wall)}
