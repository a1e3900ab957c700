"""Experiments: the runs of the thesis's chapter 7, one YAML file each under ``experiments/``.

An experiment file names a base training config (``configs/*.yaml``), overrides on top of it,
the seeds, the run mode and an env-step budget::

    name: hrl_oracle
    description: HRL Meta-Controller with the DAG oracle (the programmed commander)
    thesis: Table 8/9 reference; Figures 22-26
    base: configs/hrl_oracle.yaml
    overrides: {stop_at_goal_rate: null}
    seeds: [0, 1, 2]
    run: in-process          # or: services (every service an OS process, `dagcraft up`)
    budget: 3000000          # env steps per seed (overrides total_steps)
    needs: []                # what it needs beyond this CPU machine: gpu, 7b-model, ollama, ...

Every seed records an MCAP file, because ``dagcraft report`` reads nothing else:

* ``run: services`` goes through :func:`dagcraft.launch.up`; the monitor records the bus.
* ``run: in-process`` trains with :func:`dagcraft.train.train`: the same role drivers on the
  local transport, whose :class:`~dagcraft.transport.RecordingSink` writes the messages they
  publish (world, training stats, weight vectors, episode summaries, inventory reports,
  assignments, commander query logs, heartbeats, the final Stop) on the services' keys through
  the monitor's recorder. Rollouts, frames and policy weights are left out: the report needs
  none of them and they are 90% of a recording's size.

LLM commander settings (backends ``hf``, ``ollama``, ``openai``) are being added to
``CommanderConfig`` elsewhere; until the training config accepts them, such an experiment still
loads (its settings checked loosely here) and says why it cannot run yet.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from dagcraft.config import CommanderConfig, TrainConfig, config_from_text
from dagcraft.yamlpos import ConfigError, load_file

log = logging.getLogger("dagcraft.experiments")

RUN_MODES = ("in-process", "services")
LLM_BACKENDS = ("hf", "ollama", "openai")
"""Commander backends that need an LLM (their settings are validated loosely, see module doc)."""
KEYS = {"name", "description", "thesis", "base", "overrides", "seeds", "run", "budget", "needs"}

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Experiment:
    """One experiment file, loaded and checked."""

    name: str
    path: Path
    base: Path
    description: str = ""
    thesis: str = ""
    overrides: dict[str, Any] = field(default_factory=dict)
    seeds: list[int] = field(default_factory=lambda: [0])
    run: str = "in-process"
    budget: int | None = None
    needs: list[str] = field(default_factory=list)
    blocked: str | None = None
    """Why it cannot run with this build (e.g. an LLM backend the config does not know yet)."""
    merged: dict[str, Any] = field(default_factory=dict)
    """The base config with the overrides applied (plain YAML data)."""

    def config(self, seed: int, run_dir: Path | None = None) -> TrainConfig:
        """The training config of one seed (raises ConfigError when ``blocked``)."""
        if self.blocked:
            raise ConfigError(f"{self.path}: cannot run yet: {self.blocked}")
        data = copy.deepcopy(self.merged)
        data["seed"] = seed
        data["name"] = self.name
        if self.budget is not None:
            data["total_steps"] = self.budget
        if run_dir is not None:
            data["run_dir"] = str(run_dir)
        return config_from_text(yaml.safe_dump(data), source=f"{self.path} (seed {seed})")


def deep_merge(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``: mappings merge key by key, anything else replaces."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _resolve_base(base: str, exp_path: Path) -> Path:
    """A base config path is relative to the experiment file, or to the repository root."""
    for root in (exp_path.parent, exp_path.parent.parent, Path.cwd(), REPO):
        p = root / base
        if p.is_file():
            return p
    raise ConfigError(f"{exp_path}: base: no config file {base!r}")


def _check_llm_settings(doc, commander: dict) -> None:
    """Loose checks for LLM commander settings whose final field names are not fixed yet:
    strings where a model or adapter is named, booleans for switches, mappings for sections."""
    for key, value in commander.items():
        if key in ("model", "adapter", "base_url", "url", "host", "api_key_env", "staleness"):
            if value is not None and not isinstance(value, str):
                raise doc.error(
                    ("overrides", "commander", key), f"expected a string, got {value!r}"
                )
        elif key in LLM_BACKENDS:
            if not isinstance(value, dict):
                raise doc.error(("overrides", "commander", key), "expected a mapping of settings")
            _check_llm_settings(doc, value)


def load_experiment(path: str | Path) -> Experiment:
    """Load and check one experiment file; errors name the file, line and key."""
    path = Path(path)
    doc = load_file(path)
    d = doc.data
    if not isinstance(d, dict):
        raise doc.error((), "an experiment file is a mapping")
    for key in d:
        if key not in KEYS:
            raise doc.error((key,), f"unknown key (allowed: {', '.join(sorted(KEYS))})")
    for key in ("name", "base"):
        if not isinstance(d.get(key), str) or not d[key]:
            raise doc.error((key,), "required, a non-empty string")
    if d["name"] != path.stem:
        raise doc.error(("name",), f"must equal the file name {path.stem!r} (how `run` finds it)")
    run = d.get("run", "in-process")
    if run not in RUN_MODES:
        raise doc.error(("run",), f"must be one of {', '.join(RUN_MODES)}")
    seeds = d.get("seeds", [0])
    if not (
        isinstance(seeds, list)
        and seeds
        and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
    ):
        raise doc.error(("seeds",), "a non-empty list of integers")
    budget = d.get("budget")
    if budget is not None and (
        not isinstance(budget, int) or isinstance(budget, bool) or budget < 1
    ):
        raise doc.error(("budget",), "env steps: a positive integer")
    needs = d.get("needs") or []
    if not isinstance(needs, list) or not all(isinstance(n, str) for n in needs):
        raise doc.error(("needs",), "a list of strings")
    overrides = d.get("overrides") or {}
    if not isinstance(overrides, dict):
        raise doc.error(("overrides",), "a mapping of training-config keys")
    base = _resolve_base(d["base"], path)
    merged = deep_merge(load_file(base).data or {}, overrides)
    exp = Experiment(name=d["name"], path=path, base=base, description=str(d.get("description", "")),
                     thesis=str(d.get("thesis", "")), overrides=overrides, seeds=list(seeds), run=run,
                     budget=budget, needs=list(needs), merged=merged)  # fmt: skip
    commander = merged.get("commander") or {}
    if not isinstance(commander, dict):
        raise doc.error(("overrides", "commander"), "expected a mapping")
    try:
        exp.config(seeds[0])
    except ConfigError as exc:
        if commander.get("backend") not in LLM_BACKENDS:
            raise ConfigError(f"{path}: {exc}") from None
        # the LLM settings are not in this build's CommanderConfig yet: check them loosely, and
        # everything else strictly by validating the config without them
        _check_llm_settings(doc, commander)
        known = {f.name for f in dataclasses.fields(CommanderConfig)}
        stripped = copy.deepcopy(merged)
        stripped["commander"] = {k: v for k, v in commander.items() if k in known}
        stripped["commander"]["backend"] = "oracle" if merged.get("mode") == "hrl" else "scripted"
        probe = dataclasses.replace(exp, merged=stripped)
        try:
            probe.config(seeds[0])
        except ConfigError as exc2:
            raise ConfigError(f"{path}: {exc2}") from None
        exp.blocked = (
            f"commander backend {commander['backend']!r} and its settings are not accepted by "
            f"this build's training config yet ({exc})"
        )
    return exp


def experiments_dir(directory: str | Path | None = None) -> Path:
    """``experiments/`` in the working directory, else the repository's."""
    if directory is not None:
        return Path(directory)
    here = Path("experiments")
    return here if here.is_dir() else REPO / "experiments"


def list_experiments(directory: str | Path | None = None) -> list[Experiment]:
    return [load_experiment(p) for p in sorted(experiments_dir(directory).glob("*.yaml"))]


def find_experiment(name: str, directory: str | Path | None = None) -> Experiment:
    path = Path(name)
    if path.suffix in (".yaml", ".yml") and path.is_file():
        return load_experiment(path)
    path = experiments_dir(directory) / f"{name}.yaml"
    if not path.is_file():
        names = ", ".join(p.stem for p in sorted(experiments_dir(directory).glob("*.yaml")))
        raise ConfigError(f"no experiment {name!r} (known: {names})")
    return load_experiment(path)


# ---- running ---------------------------------------------------------------------------------------
@dataclass
class SeedRun:
    """What one seed of an experiment produced."""

    experiment: str
    seed: int
    run_dir: Path
    recordings: list[Path]
    wall_s: float
    env_steps: int | None = None
    updates: int | None = None


def _prepare(run_dir: Path, overwrite: bool) -> None:
    if run_dir.exists() and any(run_dir.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{run_dir} is not empty (pass --overwrite to replace it)")
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)


def run_seed(exp: Experiment, seed: int, out: Path, *, overwrite: bool = False,
             progress: bool = False, budget: int | None = None) -> SeedRun:  # fmt: skip
    """Run one seed of ``exp`` into ``out/<name>/seed-<seed>/`` (its MCAP recording, the
    merged config, ``stats.jsonl`` and the checkpoint)."""
    run_dir = Path(out) / exp.name / f"seed-{seed}"
    if budget is not None:
        exp = dataclasses.replace(exp, budget=budget)
    cfg = exp.config(seed, run_dir)
    _prepare(run_dir, overwrite)
    cfg_path = run_dir / "config.yaml"
    cfg_path.write_text(yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False))
    run_id = f"{exp.name}-s{seed}"
    t0 = time.perf_counter()
    if exp.run == "services":
        from dagcraft.launch import up
        from dagcraft.service import ServiceConfig

        rc = up(ServiceConfig(config=str(cfg_path), run_id=run_id, run_dir=str(run_dir)))
        if rc != 0:
            raise RuntimeError(f"{exp.name} seed {seed}: the services exited with {rc}")
        result = SeedRun(exp.name, seed, run_dir, [], time.perf_counter() - t0)
    else:
        from dagcraft.train import train
        from dagcraft.transport import RecordingSink
        from dagcraft.world import load_world

        rec = RecordingSink(load_world(cfg.world), run_dir, run_id,
                            metadata={"experiment": exp.name, "seed": str(seed), "run": exp.run})  # fmt: skip
        try:
            trainer = train(cfg, progress=progress, sinks=[rec])
        finally:
            rec.close()
        result = SeedRun(exp.name, seed, run_dir, [], time.perf_counter() - t0,
                         env_steps=trainer.learner_driver.env_steps, updates=trainer.learner.updates)  # fmt: skip
    result.recordings = sorted(run_dir.glob("*.mcap"))
    (run_dir / "run.json").write_text(json.dumps({
        "experiment": exp.name, "seed": seed, "run": exp.run, "wall_s": result.wall_s,
        "env_steps": result.env_steps, "updates": result.updates,
        "recordings": [p.name for p in result.recordings],
    }, indent=2))  # fmt: skip
    return result


def run_experiment(exp: Experiment, *, seeds: list[int] | None = None, out: str | Path = "runs/experiments",
                   overwrite: bool = False, progress: bool = False, budget: int | None = None) -> list[SeedRun]:  # fmt: skip
    """Every seed of ``exp``, one after the other (the machine's cores go to one run at a time)."""
    results = []
    for seed in seeds if seeds is not None else exp.seeds:
        log.info("%s: seed %d (%s)", exp.name, seed, exp.run)
        r = run_seed(exp, seed, Path(out), overwrite=overwrite, progress=progress, budget=budget)
        log.info("%s seed %d: %.0f s, recorded %s", exp.name, seed, r.wall_s,
                 ", ".join(str(p) for p in r.recordings))  # fmt: skip
        results.append(r)
    return results
