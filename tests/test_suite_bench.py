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


def test_query_cost_counts_calls_per_million_steps_cache_hits_and_fallbacks():
    from dagcraft.bench import query_cost

    llm = {"queries": 30, "cache_hits": 90, "decisions": 200, "fallbacks": 2,
           "model_decisions": 198, "oracle_agree": 99}  # fmt: skip
    out = query_cost(llm, 3_000_000)
    assert out == {"llm_calls_per_1m_steps": 10.0, "llm_cache_hit_rate": 0.75,
                   "llm_fallback_rate": 0.01, "llm_oracle_agreement": 0.5}  # fmt: skip
    assert query_cost({}, 0)["llm_cache_hit_rate"] is None
    shifted = query_cost({**llm, "renamed_decisions": 50, "renamed_fallbacks": 5,
                          "renamed_model_decisions": 45, "renamed_oracle_agree": 36}, 3_000_000)  # fmt: skip
    assert shifted["llm_renamed_decisions"] == 50
    assert shifted["llm_renamed_fallback_rate"] == 0.1
    assert shifted["llm_renamed_oracle_agreement"] == 0.8


def test_intervention_effects_read_the_history_around_each_intervention():
    """Before = the intervention's update, after = 5 updates later (the run's last update when
    the run ended sooner); the weights before, applied and targeted, by target name."""
    from types import SimpleNamespace

    import numpy as np

    from dagcraft.bench import intervention_effects
    from dagcraft.services.commander.mixing.report import Intervention
    from dagcraft.world import load_world

    spec = load_world()
    n = len(spec.targets)
    flat, peak = np.full(n, 1.0), np.eye(n)[0] * n
    its = [Intervention(id=i + 1, update=u, trigger="plateau", stage="plateau", reasoning="r",
                        raw_logits=flat, clipped_logits=flat, softmax=peak, guarded=peak,
                        weights=0.8 * flat + 0.2 * peak, previous=flat,
                        td_mean_before=0.0, td_var_before=0.0)
           for i, u in enumerate((3, 9))]  # fmt: skip
    names = [s.name for s in spec.subtasks]
    hist = [{"update": u, "env_steps": 1000 * u, "goal_success_rate": u / 100,
             "mean_episode_return": float(u), "completion": dict.fromkeys(names, u / 10)}
            for u in range(1, 11)]  # fmt: skip
    out = intervention_effects(SimpleNamespace(memory=its), hist, spec)
    assert [o["id"] for o in out] == [1, 2]
    first, second = out
    assert first["before"]["update"] == 3 and first["after"]["update"] == 8
    assert first["after"]["mean_return"] == 8.0 and first["before"]["goal_rate"] == 0.03
    assert second["after"]["update"] == 10  # the run ended at update 10
    target0 = spec.targets[0].name
    assert first["target"][target0] == n and first["weights_before"][target0] == 1.0
    assert abs(first["weights_after"][target0] - (0.8 + 0.2 * n)) < 1e-3


def test_a_recorded_bench_run_shows_its_interventions_on_the_dashboard(tmp_path):
    """`bench train --record`: the Mixing Board's queries and weights reach the recording, and
    the dashboard fed that recording shows the same interventions the bench counted."""
    import dataclasses

    from dagcraft.bench import bench_train
    from dagcraft.services.monitor.dashboard import DashboardState, feed_recording
    from dagcraft.transport import RecordingSink
    from dagcraft.world import load_world

    cfg = load_config(suite_path().parents[1] / "configs" / "mixing_frontier.yaml")
    cfg.num_envs, cfg.num_steps, cfg.log_every, cfg.ppo.num_epochs = 8, 16, 1000, 1
    # stage 1, a plateau from the first updates on (nothing completes yet); stage 2, a z-score
    # threshold every TD variance passes: the board is asked every few updates
    cfg.mixing = dataclasses.replace(cfg.mixing, min_history=2, plateau_window=1, cooldown=2,
                                     z_sigma=-100.0)  # fmt: skip
    cfg.run_dir = str(tmp_path / "run")
    sink = RecordingSink(load_world(cfg.world), tmp_path / "run", cfg.name)
    try:
        out = bench_train(cfg, max_steps=8 * 16 * 8, eval_episodes=0, profile=False, sinks=[sink])
    finally:
        sink.close()
    asked = [i for i in out["interventions"] if not i["cached"]]
    assert out["board"]["interventions"] >= 1 and asked
    segments = sorted((tmp_path / "run").glob("*.mcap"))
    assert segments
    state = DashboardState(load_world(cfg.world), run_id=cfg.name)
    for seg in segments:
        feed_recording(state, seg)
    snap = state.snapshot()
    weights_kind = [d for d in snap["decisions"]["entries"] if d["kind"] == "weights"]
    assert snap["decisions"]["total"] == len(weights_kind) == len(asked) == out["board"]["queries"]
    assert len(snap["weights"]["update"]) >= out["updates"] - 1
    assert snap["errors"] == 0


def test_the_update_profile_runs_every_epoch_of_the_replayed_updates(tmp_path):
    """`bench train`'s profile replays the run's last rollouts on a copy of its learner. They
    are stale by then, so with the run's target-KL guard (here one that fires on every update)
    the copies would stop after an epoch; the profile runs them without it, so the FLOPs
    follow the epochs: ~2x for 4 epochs against 2."""
    from dagcraft.bench import bench_train

    flops = {}
    for epochs in (2, 4):
        cfg = load_config(suite_path().parents[1] / "configs" / "hrl_oracle.yaml")
        cfg.num_envs, cfg.num_steps, cfg.log_every = 8, 16, 1000
        cfg.ppo.num_epochs, cfg.ppo.target_kl, cfg.ppo.torch_threads = epochs, 1e-12, 1
        cfg.run_dir = str(tmp_path / f"e{epochs}")
        out = bench_train(cfg, max_steps=8 * 16 * 6, eval_episodes=0, profile=True)
        assert out["kl_early_stops"] >= 1  # the run's own guard did fire
        assert out["update_flops_per_step"] > 0 and out["gemm_peak_flops_per_s"] > 0
        assert 0 < out["update_flops_fraction_of_peak"] < 1.5
        flops[epochs] = out["update_flops_per_step"]
    # all epochs, plus one forward critic pass per update (the values for GAE)
    assert 1.7 < flops[4] / flops[2] < 2.0, flops


def test_the_profile_counts_the_fused_updates_flops_as_the_unfused_ones(tmp_path):
    """`ppo.fused` computes the same matmuls, partly in oneDNN's fused linear, which torch's
    FLOP counter does not know: the profile counts it, so the fraction of peak compares."""
    from dagcraft.bench import bench_train

    flops = {}
    for fused in (False, True):
        cfg = load_config(suite_path().parents[1] / "configs" / "hrl_oracle.yaml")
        cfg.num_envs, cfg.num_steps, cfg.log_every = 8, 16, 1000
        cfg.ppo.torch_threads, cfg.ppo.fused = 1, fused
        cfg.run_dir = str(tmp_path / f"f{fused}")
        out = bench_train(cfg, max_steps=8 * 16 * 5, eval_episodes=0, profile=True)
        flops[fused] = out["update_flops_per_step"]
    assert flops[True] == flops[False] > 0
