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


EXP_NAMES = {p.stem for p in (Path(__file__).resolve().parents[1] / "experiments").glob("*.yaml")}


def config_lines(ax) -> list:
    """The lines of one configuration each (a reference line, e.g. the KL threshold, aside)."""
    lines = [ln for ln in ax.get_lines() if (ln.get_gid() or "").startswith("config:")]
    assert all(ln.get_gid() == "reference" for ln in ax.get_lines() if ln not in lines)
    return lines


def test_the_questions_compare_two_to_four_real_experiments():
    assert len({q.name for q in report.QUESTIONS}) == len(report.QUESTIONS)
    for q in report.QUESTIONS:
        assert 2 <= len(q.labels) <= 4 and len(set(q.labels)) == len(q.labels), q.name
        assert set(q.labels) <= EXP_NAMES, f"{q.name}: {set(q.labels) - EXP_NAMES}"
        assert set(q.metrics) <= set(report._METRICS) and q.title.endswith("?"), q.name


def test_one_figure_per_question_in_the_data_and_the_others_said_skipped(
    recorded, tmp_path, capsys
):
    out, rep = recorded
    groups = report.group_runs([report.load_run(d) for d in report.find_runs([out])])
    subtasks = groups["hrl"][0].subtasks
    qs = (
        report.Question("both", "Both here?", ("hrl", "mix"), ("reward", "kl")),
        report.Question("half", "One here?", ("hrl", "nowhere")),
        report.Question("none", "None here?", ("nowhere", "elsewhere")),
    )
    figs, skipped = report.draw_figures(groups, tmp_path, subtasks, qs)
    assert [n for n in figs if n.startswith("q_")] == ["q_both"]
    assert sorted(p.name for p in tmp_path.glob("q_*.png")) == ["q_both.png"]
    printed = capsys.readouterr().out
    assert len(skipped) == 2
    for name, have in (("half", "have hrl;"), ("none", "have none;")):
        line = next(s for s in skipped if f"q_{name} " in s)
        assert have in line and "nowhere" in line and line in printed

    import matplotlib.image

    img = matplotlib.image.imread(figs["q_both"])
    assert img.shape[0] > 200 and img.shape[1] > 400
    assert img[..., :3].std() > 0.02  # lines drawn, not one flat colour
    # the report of the fixture: none of the thesis's questions has its runs ("hrl", "mix")
    text = rep.read_text()
    assert not list(rep.parent.glob("q_*.png"))
    assert "Not drawn" in text and all(f"q_{q.name} " in text for q in report.QUESTIONS)


@pytest.mark.parametrize("labels", [("a", "b"), ("a", "b", "c", "d")])
def test_a_question_figure_has_its_lines_styles_and_legend_apart(recorded, labels):
    out, _ = recorded
    runs = {"hrl": [report.load_run(d) for d in sorted((out / "hrl").glob("seed-*"))],
            "mix": [report.load_run(out / "mix" / "seed-0")]}  # fmt: skip
    pool = [runs["hrl"], runs["mix"], runs["hrl"][:1], runs["mix"]]
    groups = dict(zip(labels, pool, strict=False))
    subtasks = runs["hrl"][0].subtasks
    q = report.Question("t", "Which is faster?", labels, ("reward", "td_var", "kl"))
    fig = report.question_figure(q, groups, subtasks)
    fig.canvas.draw()
    axes = [ax for ax in fig.axes if ax.axison]
    assert len(axes) == len(subtasks) + 3
    assert [ax.get_title() for ax in axes[: len(subtasks)]] == [
        f"completion: {s}" for s in subtasks
    ]
    styles: dict[str, tuple] = {}
    for ax in axes:
        lines = config_lines(ax)
        assert len(lines) == len(labels)
        pairs = [(tuple(ln.get_color()), str(ln.get_linestyle())) for ln in lines]
        assert len(set(pairs)) == len(pairs)  # distinct colour and line style per line
        assert len({c for c, _ in pairs}) == len({s for _, s in pairs}) == len(pairs)
        for ln, pair in zip(lines, pairs, strict=True):  # one style per configuration
            assert styles.setdefault(ln.get_gid(), pair) == pair
    assert "hrl (2 seeds)" not in str(fig.legends)  # labels are the question's labels
    (legend,) = fig.legends
    assert [t.get_text().split(" (")[0] for t in legend.get_texts()] == list(labels)
    right = max(ax.get_window_extent().x1 for ax in axes)
    assert legend.get_window_extent().x0 >= right  # outside the axes, on their right
    assert fig._suptitle.get_text().startswith("Which is faster?")
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_the_weights_figure_draws_only_weights_that_moved(recorded):
    import dataclasses

    out, _ = recorded
    mix = report.load_run(out / "mix" / "seed-0")
    flat = dataclasses.replace(mix, weights=np.ones_like(mix.weights))
    assert report.weights_figure({"flat": [flat]}) is None
    ramp = np.linspace(0.5, 1.5, len(mix.weights))[:, None] * np.ones_like(mix.weights)
    moved = dataclasses.replace(mix, weights=ramp)
    fig = report.weights_figure({"flat": [flat], "moved": [moved]})
    fig.canvas.draw()
    (ax,) = fig.axes
    assert ax.get_title().startswith("moved")
    lines = ax.get_lines()
    assert len(lines) == len(mix.targets)
    assert len({(tuple(ln.get_color()), str(ln.get_linestyle())) for ln in lines}) == len(lines)
    assert ax.get_legend().get_window_extent().x0 >= ax.get_window_extent().x1
    import matplotlib.pyplot as plt

    plt.close(fig)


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
