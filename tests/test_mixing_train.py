"""The Mixing Board wired into in-process training: planner goals, PBRS, weights at update
boundaries."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dagcraft.config import load_config
from dagcraft.services.sim.planner import GoalPlanner
from dagcraft.train import build_trainer
from dagcraft.transport import Tap
from dagcraft.world import load_world

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SPEC = load_world()


def names(goals) -> list[str | None]:
    return [SPEC.targets[g].name if g >= 0 else None for g in goals]


def test_planner_follows_the_weights_and_the_dag():
    p = GoalPlanner(SPEC)
    w = np.zeros(len(SPEC.targets))
    w[SPEC.target_index["wood"]] = w[SPEC.target_index["stone"]] = 3.0
    w[SPEC.target_index["workbench"]] = 2.0
    w[SPEC.target_index["iron"]] = 1.0
    p.set_weights(w)
    assert names(p.goals(np.array([0]))[0]) == ["wood", "stone"]  # each agent's own subtask
    # wood and stone had: both are pulled to the cooperative workbench
    assert names(p.goals(np.array([SPEC.bits(["wood", "stone"])]))[0]) == ["workbench", "workbench"]
    # never an infeasible goal: no iron before the pickaxe, whatever its weight
    w[SPEC.target_index["iron"]] = 100.0
    p.set_weights(w)
    assert "iron" not in names(p.goals(np.array([SPEC.bits(["wood", "stone"])]))[0])
    had = SPEC.bits(["wood", "stone", "pickaxe"])
    assert names(p.goals(np.array([had]))[0])[1] == "iron"  # agent 1 mines


def test_planner_goals_are_feasible_for_every_inventory():
    p = GoalPlanner(SPEC)
    rng = np.random.default_rng(0)
    for _ in range(5):
        table = p.set_weights(rng.uniform(0, 3, len(SPEC.targets)))
        for bits in range(len(table)):
            for agent, g in enumerate(table[bits]):
                if g < 0:
                    continue
                subs = [SPEC.subtask_by_name[s] for s in SPEC.targets[g].subtasks]
                avail = {s.name for s in SPEC.available(bits)}
                assert any(s.name in avail for s in subs), (bits, agent, g)


@pytest.fixture
def mixing_trainer(tmp_path):
    cfg = load_config(CONFIGS / "mixing_scripted.yaml")
    cfg.num_envs, cfg.num_steps, cfg.run_dir = 16, 32, str(tmp_path)
    cfg.ppo.num_epochs = 2
    return build_trainer(cfg)


def test_mixing_run_uses_goal_observations_and_shaping(mixing_trainer):
    tr = mixing_trainer
    assert tr.worker.sim.obs.shape[-1] == SPEC.obs_dim_mixing == 15
    ro = tr.worker.collect()
    goals = ro.options.astype(int) - 1  # the rollout carries goal + 1 per agent
    assert (goals >= -1).all() and (goals < len(SPEC.targets)).all()
    assert (goals >= 0).any()
    # shaping: the per-agent reward differs from the shared env reward where an agent moved
    shaped = ro.rewards - ro.env_rewards[..., None]
    assert np.abs(shaped).max() > 0
    assert np.abs(shaped).max() <= tr.cfg.mixing.pbrs_scale * 2.0  # |gamma Phi' - Phi| <= ~1.85


def test_mixing_weights_reach_the_planner_at_the_update_boundary(tmp_path):
    cfg = load_config(CONFIGS / "mixing_scripted.yaml")
    cfg.num_envs, cfg.num_steps, cfg.run_dir = 16, 32, str(tmp_path)
    cfg.ppo.num_epochs = 2
    published = []

    tr = build_trainer(
        cfg, sinks=[Tap(lambda topic, data, parts: published.append(data), "weights")]
    )
    s = tr.step()
    (vec,) = published  # one weight vector per update, for the next one
    assert vec.update == s["update"] + 1 and vec.ema_weights == tr.board.weights.tolist()
    assert sum(vec.ema_weights) == pytest.approx(tr.board.K)
    tr.step()  # the sim took them at the boundary
    expected = GoalPlanner(SPEC).set_weights(np.array(vec.ema_weights))
    assert np.array_equal(tr.worker.planner.table, expected)
    assert tr.worker.shaping_lambda == vec.shaping_lambda
    new = np.zeros(len(SPEC.targets))
    new[SPEC.target_index["stone"]] = 7.0
    tr.board.weights = new  # as an applied intervention would leave them
    tr.worker.set_weights(new)
    assert names(tr.worker.planner.goals(np.array([0]))[0])[1] == "stone"
    lam = tr.worker.shaping_lambda
    assert 0.01 <= lam <= 1.0


def test_semantic_shift_renames_the_target_in_the_prompt_space_at_its_update(tmp_path):
    cfg = load_config(CONFIGS / "mixing_shift_furnace.yaml")
    cfg.num_envs, cfg.num_steps, cfg.run_dir = 8, 16, str(tmp_path)
    cfg.ppo.num_epochs = 1
    cfg.shift.at_update = 2
    tr = build_trainer(cfg)
    tr.step()
    assert tr.board.aliases.get("workbench") in (None, "Workbench")
    tr.step()
    assert tr.board.aliases["workbench"] == "Furnace"
    report = tr.board.report("test", {s.name: 0.0 for s in SPEC.subtasks}, [0.0, 0.0], [0.0, 0.0])
    assert "w_furnace" in report and "w_workbench" not in report


def test_evaluation_uses_the_boards_current_weights(mixing_trainer):
    from dagcraft.train import evaluate

    tr = mixing_trainer
    tr.step()
    w = np.zeros(len(SPEC.targets))
    w[SPEC.target_index["stone"]] = 7.0
    tr.board.weights = w
    seen = []
    original = type(tr.worker).set_weights

    def spy(self, weights):
        seen.append(np.asarray(weights).copy())
        original(self, weights)

    type(tr.worker).set_weights = spy
    try:
        evaluate(tr, episodes=4)
    finally:
        type(tr.worker).set_weights = original
    assert any(np.array_equal(s, w) for s in seen)


def test_mixing_board_over_the_bus_publishes_weights_every_update(tmp_path):
    """All services in one process over real Zenoh on loopback, mode mixing: the commander
    runs the Mixing Board on the learner's stats and publishes a weight vector per update."""
    from dagcraft.launch import run_in_process
    from dagcraft.service import ServiceConfig
    from dagcraft.services.monitor.recorder import decode, read_messages

    cfg_file = tmp_path / "mix.yaml"
    cfg_file.write_text(
        "name: mixsvc\nmode: mixing\nenemy_mode: static\nnum_envs: 16\nnum_steps: 32\n"
        "commander: {backend: scripted}\nppo: {num_epochs: 1}\n"
    )
    updates = 6
    svc = ServiceConfig(config=str(cfg_file), run_id="mixsvc", run_dir=str(tmp_path / "run"),
                        total_steps=16 * 32 * updates)  # fmt: skip
    run = run_in_process(svc, timeout_s=90)
    assert run.errors == {}
    seg = next((tmp_path / "run").glob("segment-*.mcap"))
    vectors = [decode(r) for r in read_messages(seg, ["dagcraft/mixsvc/commander/weights"])]
    stats = [decode(r) for r in read_messages(seg, ["dagcraft/mixsvc/learner/stats"])]
    assert len(stats) == updates
    assert len(vectors) == updates  # one per update, answering each stats message
    assert [v.update for v in vectors] == [s.update + 1 for s in stats]
    for v in vectors:
        assert list(v.subtasks) == [t.name for t in SPEC.targets]
        assert sum(v.ema_weights) == pytest.approx(v.budget_k, rel=1e-5)
        assert 0.01 <= v.shaping_lambda <= 1.0


def test_alias_control_message_renames_a_target_for_the_mixing_board(tmp_path):
    from dagcraft import topics
    from dagcraft.bus import Bus, Router, wait_for
    from dagcraft.proto import pb
    from dagcraft.service import ServiceConfig, ServiceContext
    from dagcraft.services.commander.service import CommanderService

    cfg_file = tmp_path / "mix.yaml"
    cfg_file.write_text("name: alias\nmode: mixing\ncommander: {backend: scripted}\n")
    with Router() as router, Bus.connect(router.endpoint, name="ops") as ops:
        svc_cfg = ServiceConfig(config=str(cfg_file), run_id="alias", connect=router.endpoint)
        with ServiceContext("commander", svc_cfg) as ctx:
            svc = CommanderService(svc_cfg, ctx)
            key = topics.CONTROL.key("alias")
            assert ops.wait_for_subscribers(key, 5.0)
            bad = pb.Control(command=pb.Control.COMMAND_ALIAS, aliases={"nowhere": "X"})
            ops.publish(key, bad)
            ok = pb.Control(command=pb.Control.COMMAND_ALIAS, aliases={"workbench": "Zylorg"})
            ops.publish(key, ok)
            assert wait_for(lambda: svc.driver.board.aliases.get("workbench") == "Zylorg", 5.0)
            assert ctx.counters.get("rejected_aliases") == 1
            assert not ctx.stop.is_set()


def test_a_shift_naming_an_unknown_target_fails_at_start_not_mid_run(tmp_path):
    from dagcraft.yamlpos import ConfigError

    cfg = load_config(CONFIGS / "mixing_shift_furnace.yaml")
    cfg.num_envs, cfg.num_steps, cfg.run_dir = 8, 16, str(tmp_path)
    cfg.shift.aliases = {"workbnech": "Furnace"}
    with pytest.raises(ConfigError, match="workbnech"):
        build_trainer(cfg)
