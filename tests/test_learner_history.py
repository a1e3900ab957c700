"""The learner keeps every update's stats in process (the caller reads them at the end) and only
the last few as a service: an unbounded history grew the services-mode learner ~4.4 KB an
update, ~31 MiB an hour (issue 23, docs/reliability.md)."""

from __future__ import annotations

import dataclasses
import json

import torch

from dagcraft.config import load_config
from dagcraft.train import build_trainer
from dagcraft.transport import LocalTransport
from services.learner import service
from services.learner.driver import LearnerDriver


def _rollouts(tmp_path, n: int):
    cfg = load_config("configs/hrl_oracle.yaml")
    cfg = dataclasses.replace(cfg, num_envs=8, num_steps=8, run_dir=str(tmp_path / "src"))
    trainer = build_trainer(cfg)
    return cfg, trainer.spec, [trainer.worker.collect() for _ in range(n)]


def test_a_bounded_history_keeps_the_last_updates_and_the_file_keeps_all(tmp_path) -> None:
    torch.set_num_threads(1)
    cfg, spec, rollouts = _rollouts(tmp_path, 5)
    driver = LearnerDriver(spec, cfg, LocalTransport(spec), run_dir=tmp_path / "run",
                           history_limit=2)  # fmt: skip
    driver.start()
    for ro in rollouts:
        driver.on_rollout(ro)
        assert driver.step(block=False) is not None
    driver.finish()
    assert [h["update"] for h in driver.history] == [4, 5]
    lines = (tmp_path / "run" / "stats.jsonl").read_text().splitlines()
    assert [json.loads(line)["update"] for line in lines] == [1, 2, 3, 4, 5]


def test_in_process_the_history_is_whole(tmp_path) -> None:
    torch.set_num_threads(1)
    cfg, spec, rollouts = _rollouts(tmp_path, 3)
    driver = LearnerDriver(spec, cfg, LocalTransport(spec), run_dir=tmp_path / "run")
    driver.start()
    for ro in rollouts:
        driver.on_rollout(ro)
        driver.step(block=False)
    assert [h["update"] for h in driver.history] == [1, 2, 3]
    assert driver.history.maxlen is None


def test_the_learner_service_bounds_its_history(tmp_path) -> None:
    """The real service shell on a loopback router: its driver keeps HISTORY_LIMIT updates."""
    from dagcraft.bus import Router
    from dagcraft.service import ServiceConfig, ServiceContext

    with Router() as router:
        cfg = ServiceConfig(config="configs/hrl_oracle.yaml", run_id="history",
                            run_dir=str(tmp_path), connect=router.endpoint,
                            metrics_port=-1)  # fmt: skip
        with ServiceContext("learner", cfg) as ctx:
            svc = service.LearnerService(cfg, ctx)
            assert svc.driver.history.maxlen == service.HISTORY_LIMIT
    assert 1 <= service.HISTORY_LIMIT <= 1000
