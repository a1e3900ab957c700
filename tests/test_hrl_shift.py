"""The semantic shift on the Meta-Controller (thesis 7.4.3 applied to HRL): from the shift's
update on, the commander's prompts name the aliased subtask by its new name only."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dagcraft.config import load_config
from dagcraft.services.commander.llm import LLMBackend, ScriptedClient
from dagcraft.services.commander.oracle import oracle_plan
from dagcraft.train import build_trainer
from dagcraft.world import load_world
from dagcraft.yamlpos import ConfigError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SPEC = load_world()


def _reply(messages) -> str:
    """A well-formed assignment (the oracle's plan for the empty inventory: always feasible)."""
    return json.dumps({"dag_check": "ok", "reflection": "ok",
                       **{f"agent_{a}_option": SPEC.options[o].name
                          for a, o in enumerate(oracle_plan(SPEC, 0))}})  # fmt: skip


def _config(tmp_path, at_update=2, aliases=None):
    cfg = load_config(CONFIGS / "hrl_oracle.yaml")
    cfg.num_envs, cfg.num_steps, cfg.run_dir = 8, 32, str(tmp_path)
    cfg.ppo.num_epochs = 1
    cfg.shift.at_update = at_update
    cfg.shift.aliases = aliases if aliases is not None else {"workbench": "Zylorg"}
    return cfg


def test_hrl_prompts_use_the_alias_from_the_shifts_update_on(tmp_path):
    client = ScriptedClient(_reply)
    backend = LLMBackend(SPEC, client)
    tr = build_trainer(_config(tmp_path), backend=backend)
    assert tr.commander_driver.wants_stats
    tr.step()  # update 1: the old names
    before = len(client.calls)
    assert before > 0
    assert all("Zylorg" not in m["content"] for call in client.calls for m in call)
    assert backend.display_names["workbench"] == SPEC.display_names["workbench"]
    tr.step()
    tr.step()  # updates 2, 3: renamed from the stats of update 2 on
    assert backend.display_names["workbench"] == "Zylorg"
    assert tr.commander_driver.counters.get("shifts") == 1
    after = client.calls[before:]
    renamed = [call for call in after if any("Zylorg" in m["content"] for m in call)]
    assert renamed, "no query after the shift showed the new name"
    old = SPEC.display_names["workbench"]
    for call in renamed:  # the old display name is gone from the prompt
        assert all(old not in m["content"] for m in call)


def test_an_hrl_shift_naming_an_unknown_target_fails_at_start(tmp_path):
    with pytest.raises(ConfigError, match="workbnech"):
        build_trainer(_config(tmp_path, aliases={"workbnech": "Furnace"}),
                      backend=LLMBackend(SPEC, ScriptedClient(_reply)))  # fmt: skip


def test_an_hrl_shift_to_another_targets_name_is_refused(tmp_path):
    other = SPEC.display_names["stone"]
    with pytest.raises(ConfigError, match="already"):
        build_trainer(_config(tmp_path, aliases={"workbench": other}),
                      backend=LLMBackend(SPEC, ScriptedClient(_reply)))  # fmt: skip


def test_no_shift_no_stats_subscription(tmp_path):
    cfg = _config(tmp_path)
    cfg.shift.at_update = None
    tr = build_trainer(cfg, backend=LLMBackend(SPEC, ScriptedClient(_reply)))
    assert not tr.commander_driver.wants_stats
