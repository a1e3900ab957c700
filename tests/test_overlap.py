"""In-process overlap (`dagcraft train`'s default): the sim collects rollout k+1 in a thread
while the learner updates on rollout k, policy lag 1 as in the services; off (and with
--deterministic) the loop is strictly in turn, a function of the seed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dagcraft.config import load_config
from dagcraft.train import build_trainer, train

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def small(name: str, run_dir: Path, **kw):
    cfg = load_config(CONFIGS / f"{name}.yaml")
    cfg.num_envs, cfg.num_steps = 8, 16
    cfg.ppo.num_epochs, cfg.ppo.torch_threads = 2, 2
    cfg.log_every, cfg.run_dir = 1000, str(run_dir)
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


@pytest.mark.parametrize("name", ["hrl_oracle", "mixing_scripted"])
def test_overlapped_run_trains_with_lag_one_and_resumes(tmp_path, name) -> None:
    cfg = small(name, tmp_path)
    tr = train(cfg, progress=False, max_updates=6, overlap=True)
    assert tr.overlap and tr._collecting is None  # the last collection was waited for
    lags = [h["policy_lag"] for h in tr.history]
    assert len(lags) == 6 and set(lags) <= {0, 1} and lags.count(1) >= 4, lags
    assert tr.learner.updates == 6
    # the sim collected one rollout more than the learner trained on
    assert tr.sim.sent == 7
    rows = [json.loads(x) for x in (tmp_path / "stats.jsonl").read_text().splitlines()]
    assert [r["update"] for r in rows] == [1, 2, 3, 4, 5, 6]
    tr.save()
    again = train(cfg, resume=True, progress=False, max_updates=2, overlap=True)
    assert [h["update"] for h in again.history][-2:] == [7, 8]


def test_in_turn_and_deterministic_runs_do_not_overlap(tmp_path) -> None:
    cfg = small("hrl_oracle", tmp_path)
    tr = train(cfg, progress=False, max_updates=3)  # the function's default: in turn
    assert not tr.overlap and {h["policy_lag"] for h in tr.history} == {0}
    det = build_trainer(small("hrl_oracle", tmp_path / "d"), deterministic=True, overlap=True)
    assert not det.overlap


def test_an_error_in_the_collecting_thread_reaches_the_caller(tmp_path) -> None:
    tr = build_trainer(small("hrl_oracle", tmp_path), overlap=True)
    collect, calls = tr.sim.worker.collect, []

    def third_fails():
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("env exploded")
        return collect()

    tr.sim.worker.collect = third_fails
    tr.step()  # rollout 0 here, rollout 1 in the thread
    tr.step()  # update on rollout 1 while rollout 2 fails in the thread
    with pytest.raises(RuntimeError, match="env exploded"):
        tr.step()
    assert len(calls) == 3


# ---- the sim in a child process (`--overlap process`, dagcraft/simproc.py) --------------------
def test_a_sim_process_trains_with_lag_one_and_stops_with_the_run(tmp_path) -> None:
    """The child collects with the policies the learner sends it (lag 0 first, then at most
    1), the learner trains on what it sends back, and the child exits when the run ends. The
    checkpoint holds the learner's part only, and a resume continues the update count."""
    cfg = small("hrl_oracle", tmp_path)
    tr = train(cfg, progress=False, max_updates=6, overlap="process")
    assert tr.process is not None and not tr.overlap
    lags = [h["policy_lag"] for h in tr.history]
    assert len(lags) == 6 and lags[0] == 0 and set(lags) <= {0, 1} and 1 in lags, lags
    assert all(h["samples"] > 0 for h in tr.history)
    assert tr.process.proc.exitcode == 0 and tr.process.done.is_set()
    # the local sim (evaluation, the benchmark's profile) holds the final policy
    assert tr.sim.worker.policy_version == tr.learner.version == 6
    # ... and reports the child's counters (the commander answered the child's queries)
    queries = tr.sim.worker.controller.counters["queries"]
    assert queries > 0 and tr.commander.counters["requests"] == queries
    assert "sims" not in tr.extra_state()
    again = train(cfg, resume=True, progress=False, max_updates=2, overlap="process")
    assert [h["update"] for h in again.history][-2:] == [7, 8]
    assert again.process.proc.exitcode == 0


def test_a_sim_process_that_dies_is_an_error_in_the_caller(tmp_path) -> None:
    tr = build_trainer(small("hrl_oracle", tmp_path), overlap="process")

    def step_until_it_fails() -> None:
        for _ in range(50):  # the rollout in flight may still arrive first
            tr.step()

    try:
        tr.step()
        tr.process.proc.kill()
        with pytest.raises(RuntimeError, match="sim process"):
            step_until_it_fails()
    finally:
        tr.finish_collecting()
    assert not tr.process.proc.is_alive()


def test_a_mixing_run_in_a_sim_process_hands_back_its_board(tmp_path) -> None:
    """The Mixing Board decides in the child (its commander); at the end the parent's board
    takes over its state, so the run's interventions and the weights in force are the child's
    (what `bench train` reports and evaluation applies)."""
    import dataclasses

    cfg = small("mixing_scripted", tmp_path)
    # a trigger that fires every few updates (the thresholds every run passes)
    cfg.mixing = dataclasses.replace(cfg.mixing, min_history=2, plateau_window=1, cooldown=2,
                                     z_sigma=-100.0)  # fmt: skip
    tr = train(cfg, progress=False, max_updates=10, overlap="process")
    assert tr.process is not None and tr.process.proc.exitcode == 0
    assert tr.board.counters["interventions"] >= 1 and tr.board.memory
    assert list(tr.sim.worker.planner.weights) == pytest.approx(list(tr.board.weights))


def test_what_a_sim_process_cannot_take_is_refused(tmp_path) -> None:
    from dagcraft.services.commander.core import OracleBackend
    from dagcraft.world import load_world

    with pytest.raises(ValueError, match="backend object"):
        build_trainer(small("hrl_oracle", tmp_path), overlap="process",
                      backend=OracleBackend(load_world()))  # fmt: skip
    with pytest.raises(ValueError, match="overlap must be"):
        build_trainer(small("hrl_oracle", tmp_path / "x"), overlap="fork")


def test_a_build_that_fails_after_the_sim_process_started_stops_it(tmp_path, monkeypatch) -> None:
    """The child starts first (its imports overlap the parent's build); when the build then
    fails, the child is stopped, not left running."""
    import multiprocessing as mp

    import dagcraft.train as train_mod

    class Broken:
        def __init__(self, *args, **kwargs):
            raise RuntimeError("no learner today")

    monkeypatch.setattr(train_mod, "LearnerDriver", Broken)
    with pytest.raises(RuntimeError, match="no learner today"):
        build_trainer(small("hrl_oracle", tmp_path), overlap="process")
    assert not [p for p in mp.active_children() if p.name == "dagcraft-sim-0"]
