"""Benchmarks: scripts that print numbers (never timed tests). ``dagcraft bench sim ...``"""

from __future__ import annotations

import dataclasses
import os
import platform
import time
from collections.abc import Sequence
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


def cpu_flags() -> dict[str, bool]:
    """The CPU features the learner's speed depends on (from /proc/cpuinfo; False elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        text = ""
    flags = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            break
    return {"avx2": "avx2" in flags, "avx512f": "avx512f" in flags,
            "avx512_bf16": "avx512_bf16" in flags, "amx_bf16": "amx_bf16" in flags}  # fmt: skip


def _linears(module) -> list[tuple[int, int]]:
    import torch.nn as nn

    return [(m.in_features, m.out_features) for m in module.modules() if isinstance(m, nn.Linear)]


def gemm_peak(learner, rows_actor: int, rows_critic: int, seconds: float = 2.0) -> float:
    """FLOP/s of the update's own matmuls alone (forward x @ W.T, backward g @ W and g.T @ x
    of every layer of the actor, at ``rows_actor`` rows, and the critic, at ``rows_critic``),
    in the update's dtype (bf16 under autocast), this process's torch threads."""
    import torch

    dtype = torch.bfloat16 if getattr(learner, "bf16", False) else torch.float32
    shapes = [(rows_actor, i, o) for i, o in _linears(learner.actor)]
    shapes += [(rows_critic, i, o) for i, o in _linears(learner.critic)]
    ops = []
    for m, i, o in shapes:
        x, w, g = (torch.randn(m, i, dtype=dtype), torch.randn(o, i, dtype=dtype),
                   torch.randn(m, o, dtype=dtype))  # fmt: skip
        ops += [(lambda x=x, w=w: x @ w.T), (lambda g=g, w=w: g @ w), (lambda g=g, x=x: g.T @ x)]
    flops_per_round = sum(3 * 2 * m * i * o for m, i, o in shapes)
    for op in ops:  # warm-up: kernels built, caches filled
        op()
    rounds, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for op in ops:
            op()
        rounds += 1
    return rounds * flops_per_round / (time.perf_counter() - t0)


def _fused_flop_formulas() -> dict:
    """FlopCounterMode's formula for oneDNN's fused linear (``ppo.fused``'s forward), which
    torch does not count: the matmul's 2 m k n, as for ``addmm`` (the epilogue counts none)."""
    import math

    import torch

    op = getattr(getattr(torch.ops, "mkldnn", None), "_linear_pointwise", None)
    if op is None:
        return {}

    def linear_pointwise(x_shape, w_shape, *args, out_shape=None, **kwargs) -> int:
        return 2 * math.prod(x_shape[:-1]) * x_shape[-1] * w_shape[0]

    return {op: linear_pointwise}  # keyed by the overload packet, as torch's own formulas


def update_profile(trainer, rollouts: list, gemm_seconds: float = 2.0) -> dict[str, Any]:
    """From the same run: the learner alone on the run's own last rollouts (a copy of it, so
    the run is untouched), the FLOPs those updates do (counted by torch's FlopCounterMode on
    an eager copy: forward and backward matmuls of every epoch), the sim alone collecting,
    and the matmul peak of the update's shapes. The copies run without the target-KL guard
    (see ``twin``), so every replayed update runs all its epochs."""
    import copy

    import torch
    from torch.utils.flop_counter import FlopCounterMode

    steps = sum(int(ro.real_steps()) for ro in rollouts)

    def twin(compile_: bool):
        # the run's last rollouts are 1-4 policy versions old by now: with the target-KL guard
        # on, the replayed updates would stop early, which a fresh rollout's update rarely does
        # (~1% of updates); so every replayed update runs all its epochs
        t = copy.deepcopy(trainer.learner)
        t.cfg = dataclasses.replace(t.cfg, target_kl=None)
        if not compile_:
            t._compiled_loss = None  # FLOPs are counted on eager ops (compiled kernels hide them)
        return t

    counted = twin(compile_=False)
    with FlopCounterMode(display=False, custom_mapping=_fused_flop_formulas()) as fc:
        for ro in rollouts:
            counted.update(ro)
    flops = fc.get_total_flops()
    timed = twin(compile_=True)
    timed.update(rollouts[0])  # warm-up (kernel caches of these shapes; a compile)
    t0 = time.perf_counter()
    for ro in rollouts:
        timed.update(ro)
    update_s = time.perf_counter() - t0
    sim = trainer.sim
    n = sim.num_envs
    t0 = time.perf_counter()
    collected = 0
    for _ in range(len(rollouts)):
        collected += int(sim.worker.collect().real_steps())
    rollout_s = time.perf_counter() - t0
    cfg = trainer.cfg
    mb = max(1, steps // len(rollouts) // cfg.ppo.num_minibatches)
    peak = gemm_peak(trainer.learner, mb * trainer.spec.n_agents, mb, gemm_seconds)
    return {
        "update_only_env_steps_per_s": round(steps / update_s),
        "rollout_only_env_steps_per_s": round(collected / rollout_s),
        "update_flops_per_step": round(flops / steps),
        "update_flops_per_s": round(flops / update_s),
        "gemm_peak_flops_per_s": round(peak),
        "update_flops_fraction_of_peak": round(flops / update_s / peak, 3),
        "profiled_rollouts": len(rollouts),
        "profiled_envs": n,
        "torch_threads": torch.get_num_threads(),
        "bf16": bool(getattr(trainer.learner, "bf16", False)),
    }


def bench_train(
    cfg, *, max_steps: int, eval_episodes: int = 1000, goal_rate: float = 0.9,
    overlap: bool | str = False, profile: bool = True, sinks: Sequence = (),
) -> dict[str, Any]:  # fmt: skip
    """Train in process until ``goal_rate`` of the last ``stats_window`` (1,000) finished
    episodes got the goal, or ``max_steps``; then freeze the policy and run ``eval_episodes``
    fresh episodes (one per env) to confirm it. ``overlap``: the next rollout is collected
    during each update (``dagcraft train --overlap``). ``profile``: also the learner
    alone and the sim alone on the run's last rollouts, their FLOPs and the matmul peak
    (:func:`update_profile`), all from this one run. ``sinks`` see every message besides
    (e.g. a ``RecordingSink``: ``bench train --record``)."""
    import collections
    import copy

    from dagcraft.train import evaluate, train
    from dagcraft.transport import Tap

    cfg = dataclasses.replace(
        cfg, total_steps=max_steps, stop_at_goal_rate=goal_rate, checkpoint_every=0
    )
    last: collections.deque = collections.deque(maxlen=4)
    tap = Tap(lambda topic, ro, parts: last.append(copy.deepcopy(ro)), "rollout")
    start = time.perf_counter()
    trainer = train(
        cfg, progress=False, overlap=overlap, sinks=[*([tap] if profile else []), *sinks]
    )
    wall = time.perf_counter() - start
    tr, hist = trainer.tracker, trainer.history
    goal = trainer.spec.goal_subtasks[0] if trainer.spec.goal_subtasks else None
    out: dict[str, Any] = {
        "benchmark": "train",
        "config": cfg.name,
        "mode": cfg.mode,
        "seed": cfg.seed,
        "max_steps": max_steps,
        "env_steps": trainer.learner_driver.env_steps,
        "updates": trainer.learner.updates,
        "goal": goal,
        "steps_to_first_goal": tr.first_reach.get(goal) if goal else None,
        "steps_to_goal90": tr.steps_to_goal90,
        "wall_s": round(wall, 1),
        "overlap": "process" if trainer.process is not None else trainer.overlap,
        "env_steps_per_s": round(trainer.learner_driver.env_steps / wall),
        "update_s_fraction": round(sum(h["update_seconds"] for h in hist) / max(wall, 1e-9), 3),
        "first_reach": {s: tr.first_reach.get(s) for s in trainer.spec.topo_order},
        "final_completion": hist[-1]["completion"] if hist else {},
        "kl_early_stops": trainer.learner.kl_early_stops,
        "commander_queries": trainer.worker.controller.counters["queries"],
        "staleness_resets": trainer.worker.controller.counters["stale"],
    }
    if trainer.commander is not None:
        out["commander_states_asked"] = trainer.commander.counters["states"]
    backend = trainer.commander_driver.backend
    if backend is not None and backend.counters:  # an LLM: calls, cache hits, fallbacks
        out["llm"] = dict(backend.counters)
        out.update(query_cost(out["llm"], out["env_steps"]))
    if trainer.board is not None:
        out["board"] = dict(trainer.board.counters)
        out["interventions"] = intervention_effects(trainer.board, hist, trainer.spec)
    if profile and last:
        out.update(update_profile(trainer, list(last)))
        out["overlap_efficiency"] = round(out["env_steps_per_s"] / min(
            out["update_only_env_steps_per_s"], out["rollout_only_env_steps_per_s"]), 3)  # fmt: skip
    out["cpu_flags"] = cpu_flags()
    if eval_episodes:
        t0 = time.perf_counter()
        ev = evaluate(trainer, episodes=eval_episodes)
        out["goal_eval_rate"] = ev["goal_rate"]
        out["eval_completion"] = ev["completion"]
        out["eval_s"] = round(time.perf_counter() - t0, 1)
    for old, new in OLD_KEYS.items():  # the names before the goal was the world's (one release)
        if new in out:
            out[old] = out[new]
    out["machine"] = machine()
    return out


def query_cost(llm: dict, env_steps: int) -> dict[str, Any]:
    """An LLM commander's cost per run: backend calls per 1M env steps, and the share of its
    answers that came from the prompt cache; ``decided_by_model``: the share of decisions its
    own replies made (not a fallback)."""
    calls, hits = int(llm.get("queries", 0)), int(llm.get("cache_hits", 0))
    decisions, fallbacks = int(llm.get("decisions", 0)), int(llm.get("fallbacks", 0))
    own, agree = int(llm.get("model_decisions", 0)), int(llm.get("oracle_agree", 0))
    out = {
        "llm_calls_per_1m_steps": round(calls / max(env_steps, 1) * 1e6, 2),
        "llm_cache_hit_rate": round(hits / (calls + hits), 4) if calls + hits else None,
        "llm_fallback_rate": round(fallbacks / decisions, 4) if decisions else None,
        "llm_oracle_agreement": round(agree / own, 4) if own else None,
    }
    renamed = int(llm.get("renamed_decisions", 0))
    if renamed:  # a semantic shift ran: the same shares under the new names alone
        r_own, r_agree = (
            int(llm.get("renamed_model_decisions", 0)),
            int(llm.get("renamed_oracle_agree", 0)),
        )
        out["llm_renamed_decisions"] = renamed
        out["llm_renamed_fallback_rate"] = round(int(llm.get("renamed_fallbacks", 0)) / renamed, 4)
        out["llm_renamed_oracle_agreement"] = round(r_agree / r_own, 4) if r_own else None
    return out


def intervention_effects(board, hist: list[dict], spec: WorldSpec, after: int = 5) -> list:
    """Each Mixing Board intervention (Table 10 / Figure 20): when, why, the weights before and
    after, and the completion rates, goal rate and mean episode return at its update and
    ``after`` updates later (or at the run's last update)."""
    by_update = {int(h["update"]): h for h in hist}
    names = [t.name for t in spec.targets]
    goal = spec.goal_subtasks[0] if spec.goal_subtasks else None

    def at(u: int) -> dict[str, Any] | None:
        h = by_update.get(u) or (hist[-1] if hist and u > int(hist[-1]["update"]) else None)
        if h is None:
            return None
        return {"update": int(h["update"]), "env_steps": int(h["env_steps"]),
                "completion": {k: round(float(v), 3) for k, v in h["completion"].items()},
                "goal_rate": round(float(h["goal_success_rate"]), 3),
                "mean_return": round(float(h["mean_episode_return"]), 3),
                "goal": goal}  # fmt: skip

    out = []
    for it in board.memory:
        out.append({
            "id": it.id, "update": it.update, "trigger": it.trigger, "stage": it.stage,
            "cached": bool(it.cached), "reasoning": it.reasoning[:200],
            "weights_before": dict(zip(names, np.round(it.previous, 3).tolist(), strict=True)),
            "weights_after": dict(zip(names, np.round(it.weights, 3).tolist(), strict=True)),
            "target": dict(zip(names, np.round(it.guarded, 3).tolist(), strict=True)),
            "before": at(it.update), "after": at(it.update + after),
        })  # fmt: skip
    return out


#: Output keys renamed when the goal stopped being the thesis's gold; kept as aliases for one
#: release (to be removed after 2027-03).
OLD_KEYS = {"steps_to_first_gold": "steps_to_first_goal", "steps_to_gold90": "steps_to_goal90",
            "gold_eval_rate": "goal_eval_rate"}  # fmt: skip


def world_files(directory) -> list:
    """The world files of a suite folder (``*.yaml``, sorted by name)."""
    from pathlib import Path

    files = sorted(Path(directory).glob("*.yaml"))
    if not files:
        raise ValueError(f"no world file (*.yaml) in {directory}")
    return files


def bench_suite(cfg, worlds: list, *, max_steps: int, eval_episodes: int = 200,
                goal_rate: float = 0.9, seeds: int = 1, run_dir: str | None = None) -> dict[str, Any]:  # fmt: skip
    """``cfg`` trained on every world of ``worlds`` (files), ``seeds`` seeds each, as
    :func:`bench_train` does: until ``goal_rate`` of the last 1,000 episodes reached the goal or
    ``max_steps``; then ``eval_episodes`` fresh episodes. One row per world and seed, a summary."""
    import logging
    from pathlib import Path

    from dagcraft.world import load_world

    log = logging.getLogger("dagcraft.bench")
    rows = []
    for path in worlds:
        spec = load_world(path)
        depth = (
            max(spec.subtask_depths[g] for g in spec.goal_subtasks) + 1 if spec.goal_subtasks else 0
        )
        for seed in range(seeds):
            out = Path(run_dir or "runs/bench_suite") / f"{cfg.name}-{spec.name}-s{seed}"
            c = dataclasses.replace(cfg, world=str(path), seed=seed, run_dir=str(out))
            r = bench_train(
                c, max_steps=max_steps, eval_episodes=eval_episodes, goal_rate=goal_rate
            )
            row = {"world": spec.name, "file": str(path), "seed": seed, "agents": spec.n_agents,
                   "depth": depth, "items": len(spec.items),
                   "traps": len(spec.subtasks) - len(spec.goal_relevant), "goal": r["goal"],
                   "steps_to_first_goal": r["steps_to_first_goal"],
                   "steps_to_goal90": r["steps_to_goal90"], "goal_eval_rate": r.get("goal_eval_rate"),
                   "env_steps": r["env_steps"], "wall_s": r["wall_s"],
                   "env_steps_per_s": r["env_steps_per_s"]}  # fmt: skip
            for key in ("llm", "llm_calls_per_1m_steps", "llm_cache_hit_rate",
                        "llm_fallback_rate", "llm_oracle_agreement", "llm_renamed_decisions",
                        "llm_renamed_fallback_rate", "llm_renamed_oracle_agreement", "board",
                        "interventions"):  # fmt: skip
                if key in r:
                    row[key] = r[key]
            log.info("%s seed %d: first goal %s, 90%% goal %s, fresh-episode goal %s, %.0f s",
                     spec.name, seed, row["steps_to_first_goal"], row["steps_to_goal90"],
                     row["goal_eval_rate"], row["wall_s"])  # fmt: skip
            rows.append(row)
    reached = [r for r in rows if r["steps_to_first_goal"] is not None]
    mastered = [r for r in rows if r["steps_to_goal90"] is not None]
    return {
        "benchmark": "suite",
        "config": cfg.name,
        "mode": cfg.mode,
        "backend": cfg.commander.backend,
        "max_steps": max_steps,
        "runs": rows,
        "summary": {
            "runs": len(rows),
            "goal_reached": len(reached),
            "goal90_reached": len(mastered),
            "goal90_fraction": round(len(mastered) / len(rows), 3) if rows else None,
            "median_steps_to_goal90": float(np.median([r["steps_to_goal90"] for r in mastered]))
            if mastered
            else None,
            "wall_s": round(sum(r["wall_s"] for r in rows), 1),
        },
        "machine": machine(),
    }


@dataclasses.dataclass
class SweepFile:
    """A sweep file (configs/sweeps/*.yaml), typed and checked like a config file."""

    config: str
    """The base config file; every variant is it plus the variant's overrides."""
    worlds: list[str]
    """World files; every variant runs on each."""
    variants: dict[str, Any]
    """Name -> dotted-key overrides (``{}``: the base itself); the first is the baseline."""
    seeds: int = 1
    """Seeds 0..N-1 on every world."""
    max_steps: int = 2_000_000
    """The env-step cap of a run (a run that never reaches 90% goal is scored at it)."""
    eval_episodes: int = 200
    """Fresh episodes after each run."""


def load_sweep(path, *, worlds: Sequence | None = None, seeds: int | None = None,
               max_steps: int | None = None, only: Sequence[str] | None = None) -> dict[str, Any]:  # fmt: skip
    """Read a sweep file (:class:`SweepFile`), with the command line's overrides on top
    (``worlds``, ``seeds``, ``max_steps``; ``only``: these variants, in this order). Every
    variant is checked as a config and every world file must exist before anything runs; any
    problem is a ConfigError naming the key."""
    from pathlib import Path

    from dagcraft.config import load_config
    from dagcraft.yamlpos import ConfigError, build_dataclass, load_file

    doc = load_file(path)
    spec = build_dataclass(doc, SweepFile)
    sweep = dataclasses.asdict(spec)
    for key, value in (("worlds", worlds), ("seeds", seeds), ("max_steps", max_steps)):
        if value is not None:
            sweep[key] = [str(w) for w in value] if key == "worlds" else value
    if only:
        unknown = [n for n in only if n not in spec.variants]
        if unknown:
            raise doc.error(("variants",), f"no variant {', '.join(unknown)} "
                            f"(the file has: {', '.join(spec.variants)})")  # fmt: skip
        sweep["variants"] = {n: spec.variants[n] for n in only}
    checks = [(sweep["worlds"], "worlds", "expected at least one world file"),
              (sweep["variants"], "variants", "expected at least one variant"),
              (sweep["seeds"] >= 1, "seeds", "must be >= 1"),
              (sweep["max_steps"] >= 1, "max_steps", "must be >= 1")]  # fmt: skip
    for ok, key, msg in checks:
        if not ok:
            raise doc.error((key,), msg)
    for w in sweep["worlds"]:
        if not Path(w).is_file():
            raise doc.error(("worlds",), f"no such world file: {w}")
    for name, overrides in sweep["variants"].items():
        if overrides is not None and not isinstance(overrides, dict):
            raise doc.error(("variants", name), "expected a mapping {dotted.key: value}")
        sweep["variants"][name] = dict(overrides or {})
        try:
            load_config(sweep["config"], sweep["variants"][name])
        except ConfigError as exc:
            raise doc.error(("variants", name), str(exc)) from None
    return sweep


def bench_sweep(sweep: dict[str, Any], *, run_dir: str | None = None, log_rows=None) -> dict:
    """Every variant of a sweep (:func:`load_sweep`) on every world and seed, as
    :func:`bench_train` runs (no profile). A variant's score is the mean over its runs of the
    steps to 90% goal, a run that never got there counted at ``max_steps`` (so the score is a
    lower bound where ``goal90_reached`` < runs); ``vs_first`` is the score over the first
    variant's (below 1: fewer env steps)."""
    from pathlib import Path

    from dagcraft.config import load_config
    from dagcraft.world import load_world

    rows, cap = [], sweep["max_steps"]
    for name, overrides in sweep["variants"].items():
        base = load_config(sweep["config"], overrides)
        for world in sweep["worlds"]:
            spec = load_world(world)
            for seed in range(sweep["seeds"]):
                out = Path(run_dir or "runs/bench_sweep") / f"{name}-{spec.name}-s{seed}"
                cfg = dataclasses.replace(base, world=str(world), seed=seed, run_dir=str(out))
                r = bench_train(cfg, max_steps=cap, eval_episodes=sweep["eval_episodes"],
                                profile=False)  # fmt: skip
                row = {"variant": name, "world": spec.name, "file": str(world), "seed": seed,
                       **{k: r.get(k) for k in ("steps_to_first_goal", "steps_to_goal90",
                          "goal_eval_rate", "env_steps", "updates", "kl_early_stops", "wall_s",
                          "env_steps_per_s")}}  # fmt: skip
                rows.append(row)
                if log_rows is not None:
                    log_rows(row)
    variants = []
    for name, overrides in sweep["variants"].items():
        mine = [r for r in rows if r["variant"] == name]
        to90 = [r["steps_to_goal90"] if r["steps_to_goal90"] is not None else cap for r in mine]
        evals = [r["goal_eval_rate"] for r in mine if r["goal_eval_rate"] is not None]
        variants.append({
            "variant": name, "overrides": overrides, "runs": len(mine),
            "goal90_reached": sum(r["steps_to_goal90"] is not None for r in mine),
            "score_steps_to_goal90": round(float(np.mean(to90))),
            "worst_steps_to_goal90": max(to90),
            "mean_goal_eval_rate": round(float(np.mean(evals)), 3) if evals else None,
            "wall_s": round(sum(r["wall_s"] for r in mine), 1),
        })  # fmt: skip
    first = variants[0]["score_steps_to_goal90"]
    for v in variants:
        v["vs_first"] = round(v["score_steps_to_goal90"] / first, 3)
    return {"benchmark": "sweep", "config": sweep["config"], "worlds": sweep["worlds"],
            "seeds": sweep["seeds"], "max_steps": cap, "variants": variants, "runs": rows,
            "machine": machine(), "cpu_flags": cpu_flags()}  # fmt: skip


def summarize_seeds(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean / min / max of the headline numbers over seeds (None where a run never got there)."""
    keys = ["steps_to_first_goal", "steps_to_goal90", "goal_eval_rate", "wall_s", "env_steps_per_s"]
    out: dict[str, Any] = {"seeds": [r["seed"] for r in runs]}
    for k in keys:
        vals = [r.get(k) for r in runs]
        got = [v for v in vals if v is not None]
        out[k] = {"values": vals, "mean": float(np.mean(got)) if got else None,
                  "min": min(got) if got else None, "max": max(got) if got else None}  # fmt: skip
    return out


def bench_services(
    cfg, *, max_steps: int, sim_workers: int = 1, config_path: str, bus_mode: str = "auto"
) -> dict[str, Any]:
    """In-process vs services (OS processes over Zenoh) on the same config, one after the other
    in one run: env-steps/s of each measured over the updates after the first two (warm-up).
    ``bus_mode``: the services' (``dagcraft up --bus-mode``; auto is peer on the embedded
    router)."""
    import json as _json
    import tempfile
    from pathlib import Path

    from dagcraft.launch import up
    from dagcraft.service import ServiceConfig, resolve_bus_mode
    from dagcraft.train import build_trainer

    cfg = dataclasses.replace(
        cfg, total_steps=max_steps, checkpoint_every=0, stop_at_goal_rate=None
    )
    with tempfile.TemporaryDirectory() as tmp:
        cfg.run_dir = str(Path(tmp) / "inproc")
        trainer = build_trainer(cfg)
        stamps = []
        while not trainer.learner_driver.done:
            trainer.step()
            stamps.append((time.perf_counter(), trainer.learner_driver.env_steps))
        trainer.learner_driver.finish()
        inproc = _rate(stamps)
        svc_cfg = ServiceConfig(config=config_path, run_id="bench", run_dir=str(Path(tmp) / "services"),
                                sim_workers=sim_workers, total_steps=max_steps,
                                bus_mode=bus_mode)  # fmt: skip
        rc = up(svc_cfg)
        lines = (Path(tmp) / "services" / "stats.jsonl").read_text().splitlines()
        stats = [_json.loads(x) for x in lines]
        services = _rate([(s["time"], s["env_steps"]) for s in stats])
    return {
        "benchmark": "train-services",
        "config": cfg.name,
        "max_steps": max_steps,
        "sim_workers": sim_workers,
        "bus_mode": resolve_bus_mode(svc_cfg).bus_mode if bus_mode == "auto" else bus_mode,
        "inprocess_env_steps_per_s": round(inproc),
        "services_env_steps_per_s": round(services),
        "ratio": round(services / inproc, 3) if inproc else None,
        "services_exit_code": rc,
        "updates": len(stats),
        "machine": machine(),
    }


def _rate(stamps: list[tuple[float, int]], skip: int = 2) -> float:
    if len(stamps) <= skip + 1:
        skip = 0
    (t0, s0), (t1, s1) = stamps[skip], stamps[-1]
    return (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0
