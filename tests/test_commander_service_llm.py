"""The commander service with a real LLM backend (the hf client on a tiny random model) in a
run of every service over Zenoh: the sims get assignments, every backend call and cache hit is
published as a CommanderQueryLog and lands in the MCAP recording, and training finishes."""

from __future__ import annotations

import json

import pytest

from dagcraft import launch
from dagcraft.finetune.tiny import build_tiny_model
from dagcraft.proto import pb
from dagcraft.service import ServiceConfig
from dagcraft.services.monitor.recorder import decode, read_messages

NUM_ENVS, NUM_STEPS = 16, 32


@pytest.fixture(scope="module")
def llm_run(tmp_path_factory):
    tiny = build_tiny_model(tmp_path_factory.mktemp("tiny"))
    cfg_path = tmp_path_factory.mktemp("config") / "llm.yaml"
    cfg_path.write_text(
        f"name: llm\nmode: hrl\nnum_envs: {NUM_ENVS}\nnum_steps: {NUM_STEPS}\nlog_every: 1\n"
        f"hrl: {{stale_steps: 20, cooldown: 5}}\n"
        f"commander: {{backend: hf, model: '{tiny}', reasoning_tokens: 4, fallback: oracle}}\n"
    )
    run_dir = tmp_path_factory.mktemp("llm-run")
    cfg = ServiceConfig(config=str(cfg_path), run_id="llm", run_dir=str(run_dir),
                        total_steps=NUM_ENVS * NUM_STEPS * 3, heartbeat_s=0.5)  # fmt: skip
    run = launch.run_in_process(cfg, timeout_s=120)
    msgs = []
    for path in sorted(run_dir.rglob("*.mcap")):
        msgs += [(rec.key, decode(rec)) for rec in read_messages(path)]
    return run, msgs


def of_type(msgs, cls):
    return [m for _, m in msgs if isinstance(m, cls)]


def test_training_finishes_with_an_llm_commander(llm_run):
    run, msgs = llm_run
    assert run.errors == {}
    stats = of_type(msgs, pb.TrainingStats)
    assert len(stats) >= 3  # every update of the budget ran
    assert of_type(msgs, pb.OptionAssignment)


def test_every_llm_query_is_in_the_recording(llm_run):
    _, msgs = llm_run
    logs = [m for m in of_type(msgs, pb.CommanderQueryLog) if m.backend == "hf"]
    assert logs, "no hf query log recorded"
    asked = [m for m in logs if not m.cache_hit]
    assert asked and all("### CURRENT STATE:" in m.prompt for m in asked)
    for m in asked:
        if m.raw_reply:  # constrained decoding: every raw reply is JSON
            assert set(json.loads(m.raw_reply)) >= {"agent_0_option", "agent_1_option"}
        assert m.latency_s > 0 and m.model
        assert m.parsed_json or m.fallback  # a valid reply, or a counted fallback
    assert all(
        m.kind in (pb.CommanderQueryLog.KIND_ASSIGNMENT, pb.CommanderQueryLog.KIND_REPAIR)
        for m in logs
    )


def _service(tmp_path, text: str):
    """A CommanderService on a stub context (no bus): enough to check its construction."""
    from types import SimpleNamespace

    from dagcraft.services.commander.service import CommanderService

    path = tmp_path / "c.yaml"
    path.write_text(text)
    bus = SimpleNamespace(subscribe=lambda *a, **k: None)
    ctx = SimpleNamespace(
        bus=bus,
        key=lambda topic, **p: topic.name,
        control_handlers=[],
        counters={},
        cfg=ServiceConfig(config=str(path)),
        name="commander",
    )
    return CommanderService(ServiceConfig(config=str(path)), ctx)


def test_the_commander_service_schedules_the_configs_semantic_shift(tmp_path):
    from dagcraft.yamlpos import ConfigError

    svc = _service(tmp_path, "mode: mixing\ncommander: {backend: scripted}\n"
                   "shift: {at_update: 500, aliases: {workbench: Furnace}, query: true}\n")  # fmt: skip
    assert svc.driver.board._shift == (500, {"workbench": "Furnace"}, True)
    with pytest.raises(ConfigError, match="unknown target 'workbenh'"):
        _service(tmp_path, "mode: mixing\ncommander: {backend: scripted}\n"
                 "shift: {at_update: 5, aliases: {workbenh: Furnace}}\n")  # fmt: skip
