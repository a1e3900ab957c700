"""Config overrides (`--set ppo.lr=1e-3`) and `dagcraft bench sweep` (a config's variants on
several worlds and seeds), on a tiny budget: the plumbing and the scoring, not the numbers."""

from __future__ import annotations

import json

import pytest

from dagcraft.bench import bench_sweep, load_sweep
from dagcraft.cli import _load_config, build_parser, main
from dagcraft.config import load_config, parse_override
from dagcraft.world import suite_path
from dagcraft.yamlpos import ConfigError

ROOT = suite_path().parents[1]
HRL = ROOT / "configs" / "hrl_oracle.yaml"


def test_an_override_sets_a_nested_key_and_reads_numbers_as_numbers():
    assert parse_override("ppo.lr=1e-3") == ("ppo.lr", 0.001)  # YAML 1.1 alone reads a string
    assert parse_override("num_envs=64") == ("num_envs", 64)
    assert parse_override("ppo.target_kl=null") == ("ppo.target_kl", None)
    assert parse_override("commander.backend=random") == ("commander.backend", "random")
    cfg = load_config(HRL, {"ppo.lr": 0.001, "num_steps": 64, "ppo.target_kl": None})
    assert (cfg.ppo.lr, cfg.num_steps, cfg.ppo.target_kl) == (0.001, 64, None)
    plain = load_config(HRL)
    assert (plain.ppo.lr, plain.num_steps, plain.ppo.target_kl) == (5e-4, 128, 0.015)


@pytest.mark.parametrize(("text", "named"), [
    ("ppo.lrr=1", "ppo.lrr: unknown key"),
    ("ppo.lr=fast", "ppo.lr: expected a number"),
    ("num_envs=0", "num_envs: must be >= 1"),
    ("num_envs.x=1", "num_envs is not a section"),
    ("lr", "expected KEY=VALUE"),
])  # fmt: skip
def test_a_bad_override_is_an_error_naming_its_key(text, named):
    with pytest.raises(ConfigError, match=named):
        load_config(HRL, dict([parse_override(text)]))


def test_the_cli_set_flag_reaches_the_config():
    args = build_parser().parse_args(
        ["train", "--config", str(HRL), "--set", "ppo.lr=2e-3", "--set", "ppo.num_epochs=8"]
    )
    cfg = _load_config(args)
    assert (cfg.ppo.lr, cfg.ppo.num_epochs) == (0.002, 8)


def _sweep_file(tmp_path, variants: str) -> object:
    base = tmp_path / "tiny.yaml"
    base.write_text(HRL.read_text() + "log_every: 1000\nppo:\n  num_epochs: 1\n")
    path = tmp_path / "sweep.yaml"
    path.write_text(
        f"config: {base}\nworlds: [{suite_path() / 'trio.yaml'}]\nseeds: 1\nmax_steps: 256\n"
        f"eval_episodes: 2\nvariants:\n{variants}"
    )
    return path


def test_a_sweep_runs_every_variant_and_scores_a_run_that_never_got_there_at_the_cap(tmp_path):
    path = _sweep_file(tmp_path, "  small: {num_envs: 4, num_steps: 16}\n"
                                 "  twice: {num_envs: 8, num_steps: 16}\n")  # fmt: skip
    result = bench_sweep(load_sweep(path), run_dir=str(tmp_path / "runs"))
    runs = {r["variant"]: r for r in result["runs"]}
    assert set(runs) == {"small", "twice"} and all(r["world"] == "trio" for r in runs.values())
    # the overrides took effect: 64 vs 128 env steps an update, to 256 steps
    assert (runs["small"]["updates"], runs["twice"]["updates"]) == (4, 2)
    by_name = {v["variant"]: v for v in result["variants"]}
    for v in by_name.values():  # no run got to 90% goal in 256 steps: counted at the cap
        assert (v["goal90_reached"], v["score_steps_to_goal90"], v["vs_first"]) == (0, 256, 1.0)
    assert by_name["twice"]["overrides"] == {"num_envs": 8, "num_steps": 16}


def test_a_sweep_file_with_a_bad_variant_is_refused_before_anything_runs(tmp_path):
    path = _sweep_file(tmp_path, "  ok: {}\n  broken: {ppo.lrr: 1}\n")
    with pytest.raises(ConfigError, match=r"variants\.broken.*ppo\.lrr: unknown key"):
        load_sweep(path)
    path = _sweep_file(tmp_path, "  ok: {}\n")
    path.write_text(path.read_text().replace("trio.yaml", "no-such-world.yaml"))
    with pytest.raises(ConfigError, match="no such world file"):
        load_sweep(path)


@pytest.mark.parametrize(("edit", "named"), [
    (("seeds: 1", "seeds: many"), "seeds: expected an integer"),
    (("seeds: 1", "seeds: 0"), "seeds: must be >= 1"),
    (("seeds: 1", "sedes: 1"), "sedes: unknown key"),
    (("worlds: [", "worldz: ["), "worldz: unknown key"),
])  # fmt: skip
def test_a_bad_sweep_file_is_an_error_naming_its_key(tmp_path, edit, named):
    path = _sweep_file(tmp_path, "  ok: {}\n")
    path.write_text(path.read_text().replace(*edit))
    with pytest.raises(ConfigError, match=named):
        load_sweep(path)


def test_the_command_lines_overrides_are_checked_like_the_files_keys(tmp_path):
    path = _sweep_file(tmp_path, "  a: {}\n  b: {num_envs: 4}\n")
    sweep = load_sweep(path, seeds=2, max_steps=99, only=["b", "a"])
    assert (sweep["seeds"], sweep["max_steps"], list(sweep["variants"])) == (2, 99, ["b", "a"])
    with pytest.raises(ConfigError, match="no variant c"):
        load_sweep(path, only=["c"])
    with pytest.raises(ConfigError, match="no such world file"):
        load_sweep(path, worlds=[tmp_path / "nowhere.yaml"])


def test_an_override_on_a_config_that_is_not_a_mapping_is_the_files_error(tmp_path):
    bad = tmp_path / "list.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_config(bad, {"ppo.lr": 0.001})


def test_the_sweep_command_writes_its_runs_as_they_end_and_the_result(tmp_path, capsys):
    path = _sweep_file(tmp_path, "  small: {num_envs: 4, num_steps: 16}\n  other: {}\n")
    out = tmp_path / "out" / "sweep.json"
    assert main(["bench", "sweep", str(path), "--only", "small", "--out", str(out),
                 "--run-dir", str(tmp_path / "runs")]) == 0  # fmt: skip
    lines = [json.loads(x) for x in out.with_suffix(".jsonl").read_text().splitlines()]
    assert [r["variant"] for r in lines] == ["small"]
    assert [v["variant"] for v in json.loads(out.read_text())["variants"]] == ["small"]
    assert "small" in capsys.readouterr().out
    assert main(["bench", "sweep", str(path), "--only", "nope"]) == 2


@pytest.mark.parametrize("name", ["hrl_fast", "mixing_fast"])
def test_the_committed_sweeps_load_and_start_from_the_table_7_config(name, monkeypatch):
    monkeypatch.chdir(ROOT)  # a sweep's paths are relative to the repository root, as run
    sweep = load_sweep(ROOT / "configs" / "sweeps" / f"{name}.yaml")
    assert sweep["variants"]["default"] == {} and len(sweep["worlds"]) >= 3
    assert "worlds/thesis.yaml" in sweep["worlds"]  # one of several, never alone
    preset = load_config(ROOT / "configs" / f"{name}.yaml")
    base = load_config(ROOT / sweep["config"])
    assert preset.mode == base.mode and preset.commander.backend == base.commander.backend


COMMITTED_CONFIGS = sorted(
    p.relative_to(ROOT).as_posix()
    for p in (ROOT / "configs").rglob("*.yaml")
    if "sweeps" not in p.parts
)


@pytest.mark.parametrize("path", COMMITTED_CONFIGS)
def test_every_committed_config_loads_and_names_a_world_that_loads(path) -> None:
    """A config in configs/ (presets, soaks) that no test trains on still has to load: its
    keys and types are checked, and its world file exists and is valid."""
    from dagcraft.world import load_world

    cfg = load_config(ROOT / path)
    cfg.validate()
    assert load_world(cfg.world).n_agents >= 1
