"""Experiment files (experiments/*.yaml) and `dagcraft experiment run`: every file loads, the
LLM ones are checked loosely, a bad file names its key, and a tiny run records MCAP."""

from __future__ import annotations

from pathlib import Path

import pytest

from dagcraft import experiments
from dagcraft.services.monitor.recorder import decode, read_messages
from dagcraft.yamlpos import ConfigError

REPO = Path(__file__).resolve().parents[1]
EXP_DIR = REPO / "experiments"

# the chapter-7 runs the issue asks for, by file name
REQUIRED = {
    "sparse", "mixing_scripted", "mixing_noema", "mixing_ollama_qwen", "mixing_hf_smollm2",
    "mixing_openai", "hrl_oracle", "hrl_smollm2_base_refl", "hrl_smollm2_base_norefl",
    "hrl_smollm2_adapter_refl", "hrl_smollm2_adapter_norefl", "hrl_qwen7b_refl",
    "hrl_qwen7b_norefl", "mixing_shift_furnace", "mixing_shift_zylorg", "mixing_shift_furnace_hf",
    "mixing_shift_zylorg_hf", "overhead_oracle", "overhead_hf", "overhead_ollama",
}  # fmt: skip


def short_world(tmp_path: Path) -> Path:
    """The default world with 100-step episodes, so a run of seconds finishes episodes."""
    text = (REPO / "worlds" / "thesis.yaml").read_text()
    assert "episode_length: 800" in text
    path = tmp_path / "short.yaml"
    path.write_text(text.replace("episode_length: 800", "episode_length: 100", 1))
    return path


def tiny_experiment(tmp_path: Path, name: str, base: str, seeds=(0,), extra: str = "") -> Path:
    """An experiment of 16 updates of 16 envs x 32 steps (a few seconds)."""
    world = short_world(tmp_path)
    path = tmp_path / f"{name}.yaml"
    path.write_text(
        f"name: {name}\nbase: {REPO / 'configs' / base}\n"
        f"overrides: {{world: {world}, num_envs: 16, num_steps: 32, stats_window: 50,"
        f" checkpoint_every: 0, ppo: {{num_epochs: 1, num_minibatches: 2, torch_threads: 1}}{extra}}}\n"
        f"seeds: {list(seeds)}\nbudget: 8192\n"
    )
    return path


def test_every_experiment_file_loads():
    exps = experiments.list_experiments(EXP_DIR)
    names = {e.name for e in exps}
    assert names >= REQUIRED, f"missing: {sorted(REQUIRED - names)}"
    for e in exps:
        assert e.description and e.thesis, f"{e.name}: say what it is and what it reproduces"
        llm = e.merged.get("commander", {}).get("backend") in experiments.LLM_BACKENDS
        if not llm:
            assert e.blocked is None, e.name
        if e.blocked is None:
            for seed in e.seeds:
                cfg = e.config(seed)
                assert cfg.seed == seed and cfg.name == e.name
                if e.budget is not None:
                    assert cfg.total_steps == e.budget
        else:
            assert llm and e.needs, f"{e.name}: a blocked experiment must say what it needs"
            with pytest.raises(ConfigError, match="cannot run yet"):
                e.config(e.seeds[0])


def test_shift_experiments_rename_at_update_500():
    for name in ("mixing_shift_furnace", "mixing_shift_zylorg"):
        cfg = experiments.find_experiment(name, EXP_DIR).config(0)
        assert cfg.shift.at_update == 500
        assert cfg.shift.aliases == {"workbench": name.rsplit("_", 1)[1].capitalize()}
        assert cfg.total_steps > 500 * cfg.batch_steps  # the budget reaches the shift


def test_reflection_flag_differs_between_the_hrl_pairs():
    for model in ("smollm2_base", "smollm2_adapter", "qwen7b"):
        on = experiments.find_experiment(f"hrl_{model}_refl", EXP_DIR).merged
        off = experiments.find_experiment(f"hrl_{model}_norefl", EXP_DIR).merged
        assert on["hrl"]["reflection"] is True and off["hrl"]["reflection"] is False
        assert on["commander"] == off["commander"]


def test_deep_merge_keeps_untouched_keys():
    base = {"a": 1, "ppo": {"lr": 1e-3, "num_epochs": 4}, "commander": {"backend": "oracle"}}
    out = experiments.deep_merge(base, {"ppo": {"lr": 5e-4}, "commander": {"backend": "hf"}})
    assert out == {"a": 1, "ppo": {"lr": 5e-4, "num_epochs": 4}, "commander": {"backend": "hf"}}
    assert base["ppo"]["lr"] == 1e-3  # the base is not modified


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("name: bad\nbase: configs/sparse.yaml\nseed: 3\n", "unknown key"),
        ("name: other\nbase: configs/sparse.yaml\n", "must equal the file name"),
        ("name: bad\nbase: configs/sparse.yaml\nrun: cluster\n", "run"),
        ("name: bad\nbase: configs/nope.yaml\n", "no config file"),
        ("name: bad\nbase: configs/sparse.yaml\noverrides: {num_envs: many}\n", "integer"),
        ("name: bad\nbase: configs/hrl_oracle.yaml\noverrides: {commander: {backend: hf, model: 7}}\n",
         "expected a string"),
        ("name: bad\nbase: configs/hrl_oracle.yaml\noverrides: {commander: {backend: gpt}}\n",
         "unknown backend"),
    ],
)  # fmt: skip
def test_a_bad_experiment_file_names_what_is_wrong(tmp_path, body, match):
    path = tmp_path / "bad.yaml"
    path.write_text(body.replace("configs/", f"{REPO}/configs/"))
    with pytest.raises(ConfigError, match=match):
        experiments.load_experiment(path)


def test_an_llm_experiment_with_an_unknown_key_elsewhere_still_fails(tmp_path):
    """Loose checks cover the commander's LLM settings only: the rest stays strict."""
    path = tmp_path / "bad.yaml"
    path.write_text(
        f"name: bad\nbase: {REPO}/configs/hrl_oracle.yaml\n"
        "overrides: {commander: {backend: ollama, model: qwen2.5:7b}, ppo: {lrr: 1}}\n"
    )
    with pytest.raises(ConfigError, match="lrr"):
        experiments.load_experiment(path)


def test_a_tiny_in_process_run_records_what_the_services_would(tmp_path):
    path = tiny_experiment(tmp_path, "tiny", "hrl_oracle.yaml")
    exp = experiments.load_experiment(path)
    (res,) = experiments.run_experiment(exp, out=tmp_path / "out")
    assert res.run_dir == tmp_path / "out" / "tiny" / "seed-0"
    (seg,) = res.recordings
    counts: dict[str, int] = {}
    stale = 0
    for rec in read_messages(seg):
        counts[rec.message_type] = counts.get(rec.message_type, 0) + 1
        if rec.message_type == "dagcraft.v1.InventoryReport":
            stale += list(decode(rec).triggers).count(2)
    assert counts["dagcraft.v1.WorldSpec"] == 1
    assert counts["dagcraft.v1.TrainingStats"] == res.updates == 16
    assert counts["dagcraft.v1.InventoryReport"] == counts["dagcraft.v1.OptionAssignment"] > 0
    assert counts["dagcraft.v1.CommanderQueryLog"] == counts["dagcraft.v1.OptionAssignment"]
    assert counts["dagcraft.v1.EpisodeSummary"] > 0  # 100-step episodes finished
    assert (res.run_dir / "config.yaml").is_file() and (res.run_dir / "run.json").is_file()
    with pytest.raises(FileExistsError):  # a second run never mixes into the first's folder
        experiments.run_experiment(exp, out=tmp_path / "out")


def test_the_cli_lists_and_runs_an_experiment(tmp_path, capsys):
    from dagcraft.cli import main

    assert main(["experiment", "list", "--dir", str(EXP_DIR), "--json"]) == 0
    assert "hrl_oracle" in capsys.readouterr().out
    folder = tmp_path / "x"
    folder.mkdir()
    tiny_experiment(folder, "t", "sparse.yaml")
    assert main(["experiment", "run", "t", "--dir", str(tmp_path / "x"),
                 "--out", str(tmp_path / "out"), "--no-progress", "--budget", "2048"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert '"env_steps": 2048' in out
    assert list((tmp_path / "out" / "t" / "seed-0").glob("segment-*.mcap"))
