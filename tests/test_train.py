"""In-process training: smoke runs of the shipped configs (shrunk), checkpoint/resume, config
errors, and evaluation."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import pytest
import torch

from dagcraft.config import ConfigError, TrainConfig, load_config
from dagcraft.train import evaluate, train
from dagcraft.world import default_world_path

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
N_ENVS, N_STEPS, UPDATES = 8, 16, 3
BATCH = N_ENVS * N_STEPS

STATS_KEYS = {
    "update", "policy_version", "policy_loss", "value_loss", "entropy", "approx_kl_mean",
    "approx_kl_max", "clipfrac", "early_stop", "epochs_run", "kl_early_stops_total",
    "explained_variance", "td_error_mean", "td_error_var", "update_seconds", "samples",
    "env_steps", "episodes", "completion", "goal_success_rate", "mean_episode_return",
    "env_steps_per_s", "rollout_seconds", "policy_lag", "wall_s", "llm_queries",
    "staleness_resets", "mean_env_reward", "time", "first_goal", "steps_to_goal90",
}  # fmt: skip
# keys that depend on the wall clock, not on the computation
TIMING_KEYS = {"update_seconds", "env_steps_per_s", "rollout_seconds", "wall_s", "time"}


def small(name: str, run_dir: Path) -> TrainConfig:
    cfg = load_config(CONFIGS / f"{name}.yaml")
    cfg.num_envs, cfg.num_steps = N_ENVS, N_STEPS
    cfg.ppo.num_epochs = 2
    cfg.ppo.torch_threads = 1
    cfg.hrl.stale_steps, cfg.hrl.cooldown = 8, 4  # so the commander is asked within the run
    cfg.log_every = 1000
    cfg.run_dir = str(run_dir)
    return cfg


def read_stats(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "stats.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = {}
    for name in ("hrl_oracle", "sparse"):
        run_dir = tmp_path_factory.mktemp(name)
        cfg = small(name, run_dir)
        trainer = train(cfg, progress=False, max_updates=UPDATES)
        out[name] = (cfg, trainer, read_stats(run_dir))
    return out


def test_shipped_configs_load_as_documented():
    hrl = load_config(CONFIGS / "hrl_oracle.yaml")
    sparse = load_config(CONFIGS / "sparse.yaml")
    assert (hrl.mode, hrl.commander.backend) == ("hrl", "oracle")
    assert (sparse.mode, sparse.commander.backend) == ("sparse", "none")
    assert hrl.num_envs == sparse.num_envs == 128


@pytest.mark.parametrize("name", ["hrl_oracle", "sparse"])
def test_smoke_run_writes_stats(runs, name):
    cfg, trainer, stats = runs[name]
    assert len(stats) == UPDATES
    for s in stats:
        assert set(s) == STATS_KEYS, set(s) ^ STATS_KEYS
        assert set(s["completion"]) == {t.name for t in trainer.spec.subtasks}
        assert 0.0 <= s["goal_success_rate"] <= 1.0
        assert s["policy_lag"] == 0  # in process the worker acts with the newest policy
        assert s["epochs_run"] in (1, 2)
    assert [s["update"] for s in stats] == [1, 2, 3]
    assert [s["policy_version"] for s in stats] == [1, 2, 3]
    assert trainer.learner.version == UPDATES == trainer.sim.newest_policy_version  # next acts
    assert (Path(cfg.run_dir) / "checkpoint.pt").exists()
    steps = [0] + [s["env_steps"] for s in stats]
    deltas = [b - a for a, b in itertools.pairwise(steps)]
    if name == "sparse":
        assert deltas == [BATCH] * UPDATES
    else:
        assert all(0 < d <= BATCH for d in deltas), deltas  # paused steps do not count
    assert trainer.worker.env_steps == steps[-1]
    for s, d in zip(stats, deltas, strict=True):
        assert s["samples"] == d  # the learner trains on exactly the real steps


def test_hrl_run_asks_the_oracle(runs):
    _, trainer, stats = runs["hrl_oracle"]
    assert trainer.commander is not None
    queries = stats[-1]["llm_queries"]
    assert queries > 0  # stale_steps=8 < 48 steps per env
    assert stats[-1]["staleness_resets"] > 0
    assert trainer.commander.counters["requests"] == queries
    assert trainer.worker.controller.counters["ignored_answers"] == 0


def test_sparse_run_never_queries_the_commander(runs):
    _, trainer, stats = runs["sparse"]
    assert trainer.commander is None and trainer.commander_driver.backend is None
    assert all(s["llm_queries"] == 0 and s["staleness_resets"] == 0 for s in stats)
    assert trainer.worker.controller.counters["queries"] == 0
    assert (trainer.worker.sim.options == trainer.spec.idle_index).all()


def short_episode_world(tmp_path: Path) -> str:
    """The default world with 20-step episodes, so auto-resets (the sim's RNG) happen in a run."""
    text = default_world_path().read_text(encoding="utf-8")
    old = "episode_length: 800"
    assert text.count(old) == 1
    path = tmp_path / "short.yaml"
    path.write_text(text.replace(old, "episode_length: 20"))
    return str(path)


def test_resume_continues_exactly_like_a_straight_run(tmp_path):
    world = short_episode_world(tmp_path)
    cfg_a = small("hrl_oracle", tmp_path / "a")
    cfg_a.world = world
    a = train(cfg_a, progress=False, max_updates=4)
    assert a.tracker.episodes >= 2 * N_ENVS  # episodes ended (and reset) before and after 2

    cfg_b = small("hrl_oracle", tmp_path / "b")
    cfg_b.world = world
    first = train(cfg_b, progress=False, max_updates=2)
    assert first.learner.updates == 2
    cfg_b2 = small("hrl_oracle", tmp_path / "b")
    cfg_b2.world = world
    b = train(cfg_b2, resume=True, progress=False, max_updates=2)
    assert b is not first
    assert b.learner.updates == a.learner.updates == 4
    assert b.learner.version == a.learner.version == 4
    assert b.worker.env_steps == a.worker.env_steps
    for net in ("actor", "critic"):
        sa = getattr(a.learner, net).state_dict()
        sb = getattr(b.learner, net).state_dict()
        assert sa.keys() == sb.keys()
        for k in sa:
            assert torch.equal(sa[k], sb[k]), f"{net}.{k}"
    assert b.tracker.episodes == a.tracker.episodes
    assert list(b.tracker.bits) == list(a.tracker.bits)
    assert (a.worker.sim.bits == b.worker.sim.bits).all()
    assert (a.worker.sim.x == b.worker.sim.x).all()
    assert a.worker.controller.counters == b.worker.controller.counters
    assert a.commander.counters == b.commander.counters

    stats_a, stats_b = read_stats(tmp_path / "a"), read_stats(tmp_path / "b")
    assert len(stats_b) == 4  # the resumed run appends
    assert [s["update"] for s in stats_b] == [1, 2, 3, 4]
    for sa, sb in zip(stats_a, stats_b, strict=True):
        for key in STATS_KEYS - TIMING_KEYS - {"explained_variance"}:
            assert sa[key] == sb[key], (sa["update"], key)


def eager_mixing(run_dir: Path, world: str) -> TrainConfig:
    """The scripted Mixing Board, shrunk, with a trigger that fires within a few updates and
    every stateful part switched on: per-update EMA, rollback, a lambda decay under way."""
    cfg = small("mixing_scripted", run_dir)
    cfg.world = world
    cfg.mixing = dataclasses.replace(
        cfg.mixing, plateau_window=1, plateau_eps=1.0, min_history=2, z_window=2, z_sigma=1e-6,
        cooldown=1, rollback=True, rollback_window=2, rollback_drop=0.0,
        lambda_trigger_rate=0.0, lambda_decay_updates=5, ema_mode="per_update",
    )  # fmt: skip
    return cfg


MIXING_UPDATES, MIXING_CUT = 8, 4


def mixing_state(tr) -> dict:
    """What must be the same in a resumed and a straight Mixing run after the last update."""
    b = tr.board
    return {
        "weights": b.weights.tolist(), "target": None if b.target is None else b.target.tolist(),
        "lambda": b.lambda_value, "counters": dict(b.counters), "eta": b.trigger.eta,
        "cooldown": b.trigger.cooldown_left, "var": list(b.trigger.var),
        "rollback": list(b.rollback.history), "memory": [it.id for it in b.memory],
        "planner": tr.worker.planner.weights.tolist(), "sim_lambda": tr.worker.shaping_lambda,
        "backend_calls": tr.commander_driver.backend.calls,
    }  # fmt: skip


def test_a_resumed_mixing_run_equals_a_straight_one(tmp_path):
    world = short_episode_world(tmp_path)
    a = train(eager_mixing(tmp_path / "a", world), progress=False, max_updates=MIXING_UPDATES)
    # the board changed state on both sides of the cut: interventions, the EMA and lambda moving
    applied = [it.update for it in a.board.memory]
    assert any(u <= MIXING_CUT for u in applied) and any(u > MIXING_CUT for u in applied), applied
    assert a.board.counters["rollbacks"] + a.board.counters["interventions"] >= 3

    first = train(eager_mixing(tmp_path / "b", world), progress=False, max_updates=MIXING_CUT)
    cut = mixing_state(first)
    assert cut["weights"] != [1.0] * len(a.spec.targets) and cut["lambda"] < 1.0
    ckpt = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert ckpt["commander"]["board"]["weights"].tolist() == cut["weights"]
    b = train(eager_mixing(tmp_path / "b", world), resume=True, progress=False,
              max_updates=MIXING_UPDATES - MIXING_CUT)  # fmt: skip
    assert b.learner.updates == MIXING_UPDATES
    assert mixing_state(b) == mixing_state(a)
    for net in ("actor", "critic"):
        sa, sb = getattr(a.learner, net).state_dict(), getattr(b.learner, net).state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa), net
    stats_a, stats_b = read_stats(tmp_path / "a"), read_stats(tmp_path / "b")
    assert [s["update"] for s in stats_b] == list(range(1, MIXING_UPDATES + 1))
    for sa, sb in zip(stats_a, stats_b, strict=True):
        for key in STATS_KEYS - TIMING_KEYS - {"explained_variance"}:
            assert sa[key] == sb[key], (sa["update"], key)

    # the control: the same resume without the board's part of the checkpoint goes elsewhere
    ckpt["commander"]["board"] = None
    torch.save(ckpt, tmp_path / "b" / "checkpoint.pt")
    c = train(eager_mixing(tmp_path / "b", world), resume=True, progress=False,
              max_updates=MIXING_UPDATES - MIXING_CUT)  # fmt: skip
    assert mixing_state(c) != mixing_state(a)


def test_resume_without_a_checkpoint_fails(tmp_path):
    cfg = small("sparse", tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train(cfg, resume=True, progress=False, max_updates=1)


@pytest.mark.parametrize(
    ("text", "line", "key"),
    [
        ("name: x\nmode: hrl\nnum_env: 8\n", 3, "num_env"),
        ("name: x\nppo:\n  lr: 0.001\n  learning_rate: 0.1\n", 4, "ppo.learning_rate"),
        ("hrl:\n  stale_steps: 10\ncommander:\n  backend: oracle\n  modle: big\n", 5,
         "commander.modle"),
    ],
)  # fmt: skip
def test_unknown_config_key_names_the_line_and_key(tmp_path, text, line, key):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}:{line}: {key}: unknown key"), msg


def test_invalid_config_value_names_the_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\nmode: dense\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}:2: mode: "), str(info.value)


def test_evaluate_reports_rates(runs):
    _, trainer, _ = runs["hrl_oracle"]
    out = evaluate(trainer, episodes=16)
    spec = trainer.spec
    assert out["episodes"] == 16
    assert 0.0 <= out["goal_rate"] <= 1.0
    assert set(out["completion"]) == {s.name for s in spec.subtasks}
    for name, rate in out["completion"].items():
        assert 0.0 <= rate <= 1.0
        assert rate * 16 == pytest.approx(round(rate * 16))  # a fraction of 16 episodes
        for parent in spec.prerequisites(name):  # no item without its prerequisites
            assert rate <= out["completion"][parent]
    assert out["goal_rate"] == out["completion"]["gold"]


def test_the_end_of_run_summary_says_where_things_are(runs, tmp_path):
    from dagcraft.summary import summary_lines

    cfg, trainer, stats = runs["hrl_oracle"]
    (Path(cfg.run_dir) / "segment-000.mcap").write_bytes(b"")  # as a recording would be named
    lines = summary_lines(stats[-1], trainer.spec, Path(cfg.run_dir), cfg.name)
    text = "\n".join(lines)
    assert f"{UPDATES} updates" in text and "goal (gold): first reached not yet" in text
    assert f"dashboard {Path(cfg.run_dir) / 'segment-000.mcap'}" in text
    assert summary_lines(None, trainer.spec, tmp_path, "x") == [
        "Run x: no update was made (see the log above)."
    ]


def test_timed_checkpoints_bound_the_work_a_crash_loses(tmp_path):
    """checkpoint_every_s saves before the update count says so (a learner killed every 40 s
    would otherwise never reach its 50th update); null: by the count only."""
    from dagcraft.train import build_trainer

    for every_s, saved in ((1e-6, True), (None, False)):
        cfg = small("hrl_oracle", tmp_path / str(every_s))
        cfg.checkpoint_every, cfg.checkpoint_every_s = 50, every_s
        tr = build_trainer(cfg)
        tr.step()
        assert tr.checkpoint_path.exists() is saved, every_s
