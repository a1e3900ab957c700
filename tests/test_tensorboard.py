"""TensorBoard: ``dagcraft train --tensorboard DIR`` and the learner service (``--tensorboard``)
write every update's statistics as scalars with CleanRL's names; read back with TensorBoard's
own EventAccumulator, they equal the run's stats.jsonl (the global step: env steps)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from test_metrics import SMALL, live_run

from dagcraft.cli import main as cli_main
from dagcraft.tensorboard import tensorboard_scalars

CLEANRL = ("charts/episodic_return", "charts/SPS", "losses/value_loss", "losses/policy_loss",
           "losses/entropy", "losses/approx_kl", "losses/clipfrac", "losses/explained_variance")  # fmt: skip


def _read(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    events = list(log_dir.glob("events.out.tfevents.*"))
    assert events, f"no event file in {log_dir}"
    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _check(scalars: dict[str, list[tuple[int, float]]], stats: list[dict]) -> None:
    assert set(CLEANRL) <= set(scalars)
    assert {f"completion/{name}" for name in stats[0]["completion"]} <= set(scalars)
    assert {"td_error/variance_agent_0", "td_error/variance_agent_1"} <= set(scalars)
    steps = [s["env_steps"] for s in stats]
    for tag, want in tensorboard_scalars(stats[0]).items():
        series = scalars[tag]
        assert [step for step, _ in series] == steps, tag
        assert [v for _, v in series] == pytest.approx(
            [tensorboard_scalars(s)[tag] for s in stats], rel=1e-6, abs=1e-6
        ), tag  # float32 in the event file
        assert series[0][1] == pytest.approx(want, rel=1e-6, abs=1e-6)
    assert scalars["losses/approx_kl"][0][1] == pytest.approx(stats[0]["approx_kl_mean"], rel=1e-6)


def test_train_writes_cleanrl_scalars(tmp_path: Path) -> None:
    config = tmp_path / "small.yaml"
    config.write_text(SMALL)
    run_dir, tb = tmp_path / "run", tmp_path / "tb"
    rc = cli_main(["train", "--config", str(config), "--run-dir", str(run_dir), "--total-steps",
                   "1024", "--no-progress", "--tensorboard", str(tb)])  # fmt: skip
    assert rc == 0
    stats = [json.loads(line) for line in (run_dir / "stats.jsonl").read_text().splitlines()]
    assert len(stats) >= 2
    _check(_read(tb), stats)


def test_learner_service_writes_cleanrl_scalars(tmp_path: Path, monkeypatch) -> None:
    tb = tmp_path / "tb"
    with live_run(tmp_path, monkeypatch, run_id="tboard", tensorboard=str(tb)) as run:
        run.wait_for_stats(2)
    stats = [json.loads(line) for line in (Path(run.cfg.run_dir) / "stats.jsonl").read_text()
             .splitlines()]  # fmt: skip
    assert len(stats) >= 2
    scalars = _read(tb)
    _check(scalars, stats)
    assert "charts/policy_lag" in scalars  # the services' rollouts may lag a version
