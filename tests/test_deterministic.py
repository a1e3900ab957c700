"""A run is a function of its config and seed, not of its transport: under ``--deterministic``
``dagcraft train`` (the drivers on the local transport) and ``dagcraft up`` (each driver its own
process over Zenoh) write the same per-update losses and completion rates, and their recordings
list the same topics with the same message types."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dagcraft.config import load_config
from dagcraft.launch import run_in_process, up
from dagcraft.service import ServiceConfig
from dagcraft.services.monitor.recorder import decode, info, read_messages
from dagcraft.train import train
from dagcraft.transport import RecordingSink
from dagcraft.world import default_world_path, load_world

COMPARED = ("policy_loss", "value_loss", "completion", "samples", "env_steps", "episodes",
            "goal_success_rate", "approx_kl_max", "td_error_var", "llm_queries")  # fmt: skip


def short_world(tmp_path: Path) -> Path:
    """The default world with 40-step episodes, so episodes end (and completion moves) in a
    short run."""
    text = default_world_path().read_text(encoding="utf-8")
    assert text.count("episode_length: 800") == 1
    path = tmp_path / "short.yaml"
    path.write_text(text.replace("episode_length: 800", "episode_length: 40"))
    return path


def write_config(tmp_path: Path, mode: str) -> Path:
    world = short_world(tmp_path)
    common = (f"world: {world}\nnum_envs: 16\nnum_steps: 32\nlog_every: 1000\n"
              "stats_window: 50\nppo: {num_epochs: 2}\n")  # fmt: skip
    if mode == "hrl":
        body = ("name: dethrl\nmode: hrl\ntotal_steps: 5120\n"
                "hrl: {stale_steps: 8, cooldown: 4}\ncommander: {backend: oracle}\n")  # fmt: skip
    else:  # an eager trigger, so the board intervenes within the run
        body = ("name: detmix\nmode: mixing\nenemy_mode: static\ntotal_steps: 10240\n"
                "commander: {backend: scripted}\nmixing: {min_history: 3, plateau_window: 2, "
                "cooldown: 2, z_sigma: 0.3, z_window: 5}\n")  # fmt: skip
    path = tmp_path / f"{mode}.yaml"
    path.write_text(body + common)
    return path


def stats(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "stats.jsonl").read_text().splitlines()]


def topic_types(run_dir: Path) -> dict[str, str]:
    (seg,) = sorted(run_dir.glob("segment-*.mcap"))
    return {t["key"]: t["message_type"] for t in info(seg)["topics"]}


@pytest.mark.parametrize("mode", ["hrl", "mixing"])
def test_the_same_run_in_process_and_as_services(tmp_path, mode):
    config = write_config(tmp_path, mode)
    cfg = load_config(config)
    local_dir = tmp_path / "local"
    cfg.run_dir = str(local_dir)
    sink = RecordingSink(load_world(cfg.world), local_dir, cfg.name, skip=())
    try:
        train(cfg, progress=False, deterministic=True, sinks=[sink])
    finally:
        sink.close()
    svc_dir = tmp_path / "services"
    svc = ServiceConfig(config=str(config), run_id=cfg.name, run_dir=str(svc_dir),
                        deterministic=True, metrics_port=-1, dashboard_port=-1)  # fmt: skip
    if mode == "hrl":  # every service its own OS process (dagcraft up)
        assert up(svc) == 0
    else:  # threads of one process over real Zenoh (the same service mains)
        assert run_in_process(svc, timeout_s=120).errors == {}
    a, b = stats(local_dir), stats(svc_dir)
    assert len(a) == len(b) and a[-1]["env_steps"] == cfg.total_steps
    assert a[-1]["episodes"] > 0 and any(v > 0 for v in a[-1]["completion"].values())
    for x, y in zip(a, b, strict=True):
        assert x["update"] == y["update"]
        for key in COMPARED:
            assert x[key] == y[key], (x["update"], key, x[key], y[key])
    if mode == "hrl":
        assert a[-1]["llm_queries"] > 0  # the commander was asked, and answered alike
    else:  # the board intervened, alike in both
        assert interventions(local_dir) == interventions(svc_dir) and interventions(local_dir)
    assert topic_types(local_dir) == topic_types(svc_dir)


def interventions(run_dir: Path) -> list[tuple[int, int, tuple[float, ...]]]:
    (seg,) = sorted(run_dir.glob("segment-*.mcap"))
    vectors = [decode(r) for r in read_messages(seg, ["dagcraft/detmix/commander/weights"])]
    return [(v.update, v.intervention_id, tuple(v.ema_weights)) for v in vectors
            if v.intervention_id]  # fmt: skip
