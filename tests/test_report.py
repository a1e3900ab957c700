"""`dagcraft report`: tables and figures computed from MCAP recordings of tiny runs, checked
against numbers computed here independently from the same recordings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_experiments import tiny_experiment

from dagcraft import experiments, report
from dagcraft.proto import pb
from dagcraft.services.monitor.recorder import decode, read_messages

MIN_EP = 20  # the tiny runs' window is 50 episodes: Table 10 counts crossings after 20


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two seeds of a tiny HRL+oracle run and one of a tiny Mixing Board run (seconds)."""
    tmp = tmp_path_factory.mktemp("report")
    out = tmp / "runs"
    for name, base, seeds in (
        ("hrl", "hrl_oracle.yaml", (0, 1)),
        ("mix", "mixing_scripted.yaml", (0,)),
    ):
        exp = experiments.load_experiment(tiny_experiment(tmp, name, base, seeds))
        experiments.run_experiment(exp, out=out)
    rep = report.build_report([out], tmp / "report", min_episodes=MIN_EP)
    return out, rep


def stats_of(seed_dir: Path) -> list[pb.TrainingStats]:
    (seg,) = seed_dir.glob("*.mcap")
    return [decode(r) for r in read_messages(seg, ["dagcraft/*/learner/stats"])]


def test_runs_are_found_and_grouped_by_experiment(recorded):
    out, _ = recorded
    dirs = report.find_runs([out])
    assert sorted((d.parent.name, d.name) for d in dirs) == [
        ("hrl", "seed-0"), ("hrl", "seed-1"), ("mix", "seed-0")]  # fmt: skip
    groups = report.group_runs([report.load_run(d) for d in dirs])
    assert {k: len(v) for k, v in groups.items()} == {"hrl": 2, "mix": 1}
    # a seed folder on its own, or the experiment folder, finds the same runs
    assert report.find_runs([out / "hrl"]) == sorted(out.glob("hrl/seed-*"))


def test_table8_is_the_first_update_with_completion_above_zero(recorded):
    out, rep = recorded
    tables = json.loads((rep.parent / "report.json").read_text())
    checked = 0
    for label in ("hrl", "mix"):
        for k, seed_dir in enumerate(sorted((out / label).glob("seed-*"))):
            stats = stats_of(seed_dir)
            for j, name in enumerate(stats[0].subtasks):
                expect = next((s.env_steps for s in stats if s.completion_rates[j] > 0), None)
                assert tables["table8"][label][k][name] == expect
                checked += expect is not None
    assert checked >= 2  # wood and stone are reached within seconds on 100-step episodes


def test_table10_is_the_first_update_at_90_percent_after_the_minimum_episodes(recorded):
    out, rep = recorded
    tables = json.loads((rep.parent / "report.json").read_text())
    for k, seed_dir in enumerate(sorted((out / "hrl").glob("seed-*"))):
        stats = stats_of(seed_dir)
        for j, name in enumerate(stats[0].subtasks):
            expect = next(
                (
                    s.env_steps
                    for s in stats
                    if s.completion_rates[j] >= 0.9 and s.episodes >= MIN_EP
                ),
                None,
            )
            assert tables["table10"]["hrl"][k][name] == expect


def test_table9_matches_the_recorded_stats_and_commander_traffic(recorded):
    out, rep = recorded
    tables = json.loads((rep.parent / "report.json").read_text())
    for k, seed_dir in enumerate(sorted((out / "hrl").glob("seed-*"))):
        (seg,) = seed_dir.glob("*.mcap")
        stats = stats_of(seed_dir)
        reports = [decode(r) for r in read_messages(seg, ["dagcraft/*/sim/*/inventory"])]
        row = tables["table9"]["hrl"][k]
        assert row["updates"] == len(stats)
        assert row["kl_early_stops"] == sum(s.early_stop for s in stats)
        assert row["kl_max_peak"] == pytest.approx(max(s.approx_kl_max for s in stats))
        assert row["kl_max_mean"] == pytest.approx(np.mean([s.approx_kl_max for s in stats]))
        assert row["staleness_resets"] == sum(
            list(r.triggers).count(pb.TRIGGER_STALE) for r in reports
        )
        assert row["env_requests"] == sum(len(r.env_ids) for r in reports) > 0
        td = [np.mean(s.td_error_mean) for s in stats]
        assert row["td_mean"] == pytest.approx(np.mean(td))
        assert row["td_final"] == pytest.approx(np.mean(td[-report.FINAL_UPDATES :]))
    assert tables["table9"]["mix"][0]["env_requests"] == 0  # the Mixing Board assigns no options


def test_markdown_has_the_tables_rows_and_columns(recorded):
    _, rep = recorded
    text = rep.read_text()
    for heading in ("## Table 8", "## Table 9", "## Table 10", "## Figures"):
        assert heading in text
    t8 = text.split("## Table 8")[1].split("## Table 9")[0]
    lines = [line for line in t8.splitlines() if line.startswith("|")]
    assert lines[0] == "| Subtask | hrl | mix |"
    subtasks = [line.split("|")[1].strip() for line in lines[2:]]
    assert subtasks == [
        "wood",
        "stone",
        "pickaxe",
        "iron",
        "sword",
        "armor",
        "bridge",
        "enemy",
        "gold",
    ]
    assert "Staleness resets" in text and "Peak max D_KL" in text


def test_figures_exist_and_are_not_blank(recorded):
    import matplotlib.image

    _, rep = recorded
    for name in ("completion", "reward", "weights", "kl", "td_var"):
        png = rep.parent / f"{name}.png"
        assert f"]({name}.png)" in rep.read_text()
        assert 5_000 < png.stat().st_size < 200_000
        img = matplotlib.image.imread(png)
        assert img.shape[0] > 100 and img.shape[1] > 100
        assert img[..., :3].std() > 0.02  # lines drawn, not one flat colour


def test_weight_evolution_comes_from_the_weight_vectors(recorded):
    out, _ = recorded
    run = report.load_run(out / "mix" / "seed-0")
    (seg,) = (out / "mix" / "seed-0").glob("*.mcap")
    vectors = [decode(r) for r in read_messages(seg, ["dagcraft/*/commander/weights"])]
    assert len(vectors) == run.n_updates == len(run.weights)
    np.testing.assert_allclose(run.weights[-1], vectors[-1].ema_weights, rtol=1e-6)
    np.testing.assert_allclose(run.weights.sum(axis=1), vectors[0].budget_k, rtol=1e-4)


def test_cells_aggregate_seeds_and_say_when_some_never_got_there():
    assert report.step_cell([None, None]) == "—"
    assert report.step_cell([1_000_000, 3_000_000]) == "2.00M (1.00M–3.00M)"
    assert report.step_cell([256, None]) == "256 [1/2 seeds]"
    assert report.label_of(Path("runs/experiments/hrl_oracle/seed-2")) == ("hrl_oracle", "2")


def test_the_cli_writes_a_report_and_refuses_a_folder_without_recordings(recorded, tmp_path):
    from dagcraft.cli import main

    out, _ = recorded
    assert main(["report", str(out / "hrl"), "--out", str(tmp_path / "r")]) == 0
    assert (tmp_path / "r" / "report.md").is_file()
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty"), "--out", str(tmp_path / "r2")]) == 1


@pytest.mark.slow
def test_a_services_recording_reads_the_same_way(tmp_path):
    """The monitor's recording of a run over Zenoh (threads on loopback) feeds the report."""
    from dagcraft.launch import run_in_process
    from dagcraft.service import ServiceConfig

    exp = experiments.load_experiment(tiny_experiment(tmp_path, "svc", "hrl_oracle.yaml"))
    cfg_file = tmp_path / "svc-config.yaml"
    import dataclasses

    import yaml

    cfg_file.write_text(yaml.safe_dump(dataclasses.asdict(exp.config(0))))
    run_dir = tmp_path / "runs" / "svc" / "seed-0"
    run = run_in_process(ServiceConfig(config=str(cfg_file), run_id="svc", run_dir=str(run_dir),
                                       total_steps=16 * 32 * 6), timeout_s=90)  # fmt: skip
    assert run.errors == {}
    data = report.load_run(run_dir)
    assert data.label == "svc" and data.n_updates >= 6  # paused steps do not count
    assert data.env_requests > 0  # inventory reports recorded from the bus
