"""Step the simulator of another revision and this checkout's with the same actions: every state
and output array must be equal at every step (for optimizations that must not change a run).

    python scripts/sim_equivalence.py HEAD~1            # exit 0: identical; 1: the first diff

Covers several worlds (K 2-4, with and without an enemy, static and dynamic), both observation
modes, paused envs (every 7th step) and fights (some envs are armed and put on the enemy every
25 steps, which random actions alone almost never do). The revision's ``services/sim/core.py``
and ``dagcraft/layout.py`` are taken with ``git show``.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from dagcraft.services.sim.core import CraftSim
from dagcraft.world import load_world

WORLDS = ("worlds/thesis.yaml", "worlds/suite/gen-k3-d4-t2-enemy.yaml", "worlds/suite/relay.yaml",
          "worlds/suite/trio.yaml", "worlds/suite/gen-k4-d5-t0.yaml")  # fmt: skip
KEYS = ("x", "y", "hp", "ex", "ey", "ehp", "bits", "t", "ep_return", "options", "goals",
        "rewards", "terminated", "truncated", "game_over", "gained", "obs", "state", "done_ids",
        "final_bits", "final_return", "final_length", "final_game_over")  # fmt: skip


def _module(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def reference_sim(rev: str, tmp: Path) -> type:
    """The revision's CraftSim, with the revision's observation layout."""
    for src, dst in (
        ("services/sim/core.py", "core_ref.py"),
        ("dagcraft/layout.py", "layout_ref.py"),
    ):
        text = subprocess.run(["git", "show", f"{rev}:{src}"], check=True, capture_output=True,
                              text=True).stdout  # fmt: skip
        (tmp / dst).write_text(text)
    layout = _module("layout_ref", tmp / "layout_ref.py")
    core = _module("core_ref", tmp / "core_ref.py")
    core.write_obs, core.write_state = layout.write_obs, layout.write_state
    return core.CraftSim


def compare(ref: type, steps: int = 3000, envs: int = 256) -> int:
    bad = 0
    for world in WORLDS:
        spec = load_world(world)
        for obs_mode in ("hrl", "mixing"):
            for enemy_mode in (None, "static", "dynamic") if spec.enemy else (None,):
                a = ref(spec, envs, obs_mode=obs_mode, enemy_mode=enemy_mode, seed=1)
                b = CraftSim(spec, envs, obs_mode=obs_mode, enemy_mode=enemy_mode, seed=1)
                a.reset(1)
                b.reset(1)
                rng = np.random.default_rng(2)
                diff = None
                for t in range(steps):
                    act = np.where(rng.random((envs, spec.n_agents)) < 0.35, 4,
                                   rng.integers(0, 4, (envs, spec.n_agents)))  # fmt: skip
                    active = rng.random(envs) > 0.1 if t % 7 == 0 else None
                    if t % 25 == 0 and spec.enemy is not None:  # arm some envs and start fights
                        for sim in (a, b):
                            sim.bits[: envs // 3] |= b._enemy_req if b._enemy_req > 0 else 0
                            sim.bits[: envs // 3] |= b._armor_bit
                            sim.x[: envs // 6] = sim.ex[: envs // 6, None]
                            sim.y[: envs // 6] = sim.ey[: envs // 6, None]
                    a.step(act, active)
                    b.step(act, active)
                    diff = next(
                        (k for k in KEYS if not np.array_equal(getattr(a, k), getattr(b, k))), None
                    )
                    if diff:
                        break
                what = f"{world} obs={obs_mode} enemy={enemy_mode or 'spec'}"
                print(
                    f"{what}: "
                    + (f"DIFF in {diff} at step {t}" if diff else f"identical, {steps} steps")
                )
                bad += diff is not None
    return bad


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("rev", help="the git revision to compare with (e.g. HEAD, main~3)")
    p.add_argument("--steps", type=int, default=3000)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        return 1 if compare(reference_sim(args.rev, Path(tmp)), args.steps) else 0


if __name__ == "__main__":
    sys.exit(main())
