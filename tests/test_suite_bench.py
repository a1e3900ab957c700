"""`dagcraft bench suite` (a config on every world of a folder) and its report section, on a
tiny budget: the numbers are not the point, the shape and the plumbing are."""

from __future__ import annotations

import json
import shutil

from dagcraft.bench import bench_suite, world_files
from dagcraft.config import load_config
from dagcraft.report import build_report
from dagcraft.world import suite_path


def test_a_suite_run_reports_every_world_and_draws_a_figure(tmp_path):
    worlds = tmp_path / "worlds"
    worlds.mkdir()
    for name in ("gen-k2-d3-t0", "trio"):
        shutil.copy(suite_path() / f"{name}.yaml", worlds)
    cfg = load_config(suite_path().parents[1] / "configs" / "hrl_oracle.yaml")
    cfg.num_envs, cfg.num_steps, cfg.log_every, cfg.ppo.num_epochs = 8, 16, 1000, 1
    result = bench_suite(cfg, world_files(worlds), max_steps=256, eval_episodes=2,
                         run_dir=str(tmp_path / "runs"))  # fmt: skip
    assert [r["world"] for r in result["runs"]] == ["gen-train-s1-k2-d3-b2-t0", "trio"]
    trio = result["runs"][1]
    assert (trio["agents"], trio["depth"], trio["traps"], trio["goal"]) == (3, 4, 0, "lamp")
    assert all(r["env_steps"] >= 256 and r["steps_to_goal90"] is None for r in result["runs"])
    assert result["summary"] == {**result["summary"], "runs": 2, "goal90_reached": 0}
    path = tmp_path / "suite.json"
    path.write_text(json.dumps(result))
    report = build_report([], tmp_path / "report", suites=[path])
    text = report.read_text()
    assert "trio" in text and "**0/2**" in text and "![suite](suite.png)" in text
    assert (tmp_path / "report" / "suite.png").stat().st_size > 1000
