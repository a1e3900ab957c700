"""Record an episode of the simulator as a GIF (``dagcraft render``), with the world renderer
of :mod:`dagcraft.render`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dagcraft.render import Renderer, write_gif
from dagcraft.services.sim.core import N_ACTIONS, CraftSim
from dagcraft.world import WorldSpec

__all__ = ["POLICIES", "Renderer", "render_episode", "write_gif"]

POLICIES = ("random",)


def render_episode(
    spec: WorldSpec,
    path: str | Path,
    *,
    steps: int = 200,
    seed: int = 0,
    policy: str = "random",
    every: int = 1,
    cell: int = 8,
) -> dict[str, Any]:
    """Run a 1-environment simulator for ``steps`` steps and record it as a GIF at ``path``.

    The first frame is the state after ``reset(seed)``; then every ``every``-th step is drawn.
    Episodes that end are auto-reset by the simulator and recording goes on. Actions come from
    ``np.random.default_rng(seed)`` (``policy="random"``, the only one so far).
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r} (known: {', '.join(POLICIES)})")
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    sim = CraftSim(spec, 1, obs_mode="hrl")
    sim.reset(seed)
    rng = np.random.default_rng(seed)
    renderer = Renderer(spec, cell=cell)
    frames = [renderer.draw(sim, 0)]
    finished = 0
    for i in range(1, steps + 1):
        actions = rng.integers(0, N_ACTIONS, size=(1, spec.n_agents))
        sim.step(actions)
        finished += len(sim.done_ids)
        if i % every == 0:
            frames.append(renderer.draw(sim, 0))
    out = write_gif(frames, path)
    return {
        "path": str(out),
        "frames": len(frames),
        "steps": steps,
        "episodes_finished": finished,
        "items": spec.names(int(sim.bits[0])),
    }
