"""The LLM commander's logic with scripted clients: prompts, reply validation, repair, fallback,
cache, circuit breaker and dedup. No model, no server: every branch is driven by a script."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dagcraft.config import TrainConfig
from dagcraft.contracts import Source, State, Trigger
from dagcraft.services.commander import prompts
from dagcraft.services.commander.core import Commander, make_backend
from dagcraft.services.commander.llm import (
    BackendError,
    CircuitBreaker,
    LLMBackend,
    LLMSettings,
    PromptCache,
    ScriptedClient,
    redact,
)
from dagcraft.services.commander.oracle import oracle_plan
from dagcraft.services.commander.replies import ReplyError, extract_json, parse_assignment
from dagcraft.world import load_world

SPEC = load_world()
OPT = SPEC.option_index
WOOD_STONE = SPEC.bits(["wood", "stone"])


def reply(a0: str, a1: str, **extra) -> str:
    return json.dumps({"dag_check": "ok", "agent_0_option": a0, "agent_1_option": a1, **extra})


def state(bits=WOOD_STONE, options=None, triggers=(Trigger.SUCCESS, Trigger.NONE)) -> State:
    opts = options or (OPT["COLLECT_WOOD"], OPT["COLLECT_STONE"])
    return State(bits, tuple(opts), tuple(triggers))


def feasible(options, bits) -> bool:
    return all(SPEC.option_feasible(o, bits) for o in options)


# ---- prompts -----------------------------------------------------------------------------------


def test_assignment_prompt_has_the_thesis_sections_and_the_state():
    ps = prompts.PromptState(
        WOOD_STONE, (OPT["COLLECT_WOOD"], OPT["COLLECT_STONE"]), (Trigger.SUCCESS, Trigger.NONE)
    )
    msgs = prompts.messages(SPEC, ps, reflection=True, stale_steps=150)
    system, user = msgs[0]["content"], msgs[1]["content"]
    assert "Cognitive Orchestrator for 2 MARL agents" in system
    assert "CRAFT_PICKAXE: gets pickaxe; needs wood + stone; at Workbench" in system
    assert '"wood": 1' in user and '"pickaxe": 0' in user
    assert "Agent 0 Status: finished COLLECT_WOOD" in user
    assert "### YOUR TASK:" in user and "REFLECTION" not in user  # a success: no reflection
    for o in SPEC.options:
        assert f'"{o.name}"' in user


def test_reflection_prompt_only_on_a_stale_trigger_and_only_when_enabled():
    ps = prompts.PromptState(
        0, (OPT["MINE_IRON"], OPT["MINE_IRON"]), (Trigger.STALE, Trigger.STALE)
    )
    on = prompts.user_prompt(SPEC, ps, reflection=True, stale_steps=150)
    off = prompts.user_prompt(SPEC, ps, reflection=False, stale_steps=150)
    assert "### REFLECTION REQUIRED:" in on and "After 150 steps, NEITHER has succeeded." in on
    assert 'Agent 0 was assigned "MINE_IRON"' in on and '"reflection"' in on
    assert "REFLECTION" not in off
    # a success beside the stale agent is an ordinary assignment
    mixed = prompts.PromptState(0, ps.options, (Trigger.STALE, Trigger.SUCCESS))
    assert "REFLECTION" not in prompts.user_prompt(SPEC, mixed, reflection=True, stale_steps=150)


def test_display_names_rename_targets_in_the_prompt():
    text = prompts.system_prompt(SPEC, {"workbench": "Zylorg"})
    assert "at Zylorg" in text and "Workbench" not in text


def test_reply_text_round_trips_through_the_parser():
    plan = oracle_plan(SPEC, WOOD_STONE)
    text = prompts.reply_text(SPEC, plan, dag_check="both craft", reflection="none missing")
    parsed = parse_assignment(text, SPEC, WOOD_STONE)
    assert parsed.options == plan and parsed.reasoning == "both craft"
    assert parsed.reflection == "none missing"


# ---- parsing -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text",
    [
        reply("CRAFT_PICKAXE", "CRAFT_PICKAXE"),
        "Sure! Here is my answer:\n```json\n" + reply("CRAFT_PICKAXE", "CRAFT_PICKAXE") + "\n```",
        "thinking {not json} then " + reply("craft_pickaxe", " CRAFT_PICKAXE "),
    ],
)
def test_parse_accepts_json_in_prose_fences_and_loose_case(text):
    assert parse_assignment(text, SPEC, WOOD_STONE).options == (OPT["CRAFT_PICKAXE"],) * 2


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("", "empty"),
        ("no json here", "no JSON"),
        ('{"agent_0_option": "COLLECT_WOOD"}', 'key "agent_1_option" is missing'),
        (reply("COLLECT_WOOD", 3), "must be an option name"),
        (reply("MAKE_COFFEE", "IDLE"), "not one of the Available Options"),
        (reply("MINE_IRON", "IDLE"), "MINE_IRON needs pickaxe first"),
        (reply("COLLECT_WOOD", "IDLE"), "done already"),
    ],
)
def test_parse_rejects_with_a_message_a_model_can_act_on(text, words):
    with pytest.raises(ReplyError, match=words):
        parse_assignment(text, SPEC, WOOD_STONE)


@settings(max_examples=300, deadline=None)
@given(text=st.text(max_size=300), bits=st.integers(0, (1 << len(SPEC.items)) - 1))
def test_any_text_parses_to_a_feasible_assignment_or_a_reply_error(text, bits):
    try:
        parsed = parse_assignment(text, SPEC, bits)
    except ReplyError:
        return
    assert feasible(parsed.options, bits)


_NAMES = [o.name for o in SPEC.options] + ["WHATEVER", "", "mine iron"]


@settings(max_examples=200, deadline=None)
@given(
    replies=st.lists(
        st.one_of(
            st.text(max_size=200),
            st.builds(reply, st.sampled_from(_NAMES), st.sampled_from(_NAMES)),
            st.just(BackendError("down")),
        ),
        min_size=1,
        max_size=3,
    ),
    bits=st.integers(0, (1 << len(SPEC.items)) - 1),
    fallback=st.sampled_from(["previous", "oracle"]),
)
def test_any_reply_yields_a_valid_dag_feasible_decision(replies, bits, fallback):
    """The property of the issue: whatever the model says (or fails to say), the decision is a
    DAG-feasible assignment and nothing is raised."""
    backend = LLMBackend(SPEC, ScriptedClient(replies), LLMSettings(fallback=fallback))
    (dec,) = backend.decide([state(bits=bits, triggers=(Trigger.STALE, Trigger.STALE))])
    assert len(dec.options) == SPEC.n_agents
    assert feasible(dec.options, bits)
    assert dec.source in (Source.LLM, Source.FALLBACK)


def test_extract_json_survives_pathological_nesting():
    with pytest.raises(ReplyError):
        extract_json("{" * 5000)


# ---- repair, fallback, cache, breaker -----------------------------------------------------------


def test_an_invalid_reply_gets_one_repair_that_quotes_the_error():
    client = ScriptedClient([reply("MINE_IRON", "IDLE"), reply("CRAFT_PICKAXE", "CRAFT_PICKAXE")])
    backend = LLMBackend(SPEC, client)
    (dec,) = backend.decide([state()])
    assert dec.options == (OPT["CRAFT_PICKAXE"],) * 2 and dec.source == Source.LLM
    assert len(client.calls) == 2
    repair_turns = client.calls[1][-2:]
    assert repair_turns[0]["role"] == "assistant"
    assert "MINE_IRON needs pickaxe first" in repair_turns[1]["content"]
    c = backend.counters
    assert (c["queries"], c["parse_failures"], c["repairs"], c["repaired"]) == (2, 1, 1, 1)
    recs = backend.drain_records()
    assert [r.kind for r in recs] == ["assignment", "repair"]
    assert recs[0].error.startswith("invalid reply") and recs[1].repaired


def test_two_invalid_replies_fall_back_to_previous_options_kept_when_feasible():
    bits = SPEC.bits(["wood"])  # agent 0's COLLECT_WOOD is done, agent 1's COLLECT_STONE is not
    client = ScriptedClient(["garbage", "still garbage"])
    backend = LLMBackend(SPEC, client, LLMSettings(fallback="previous"))
    (dec,) = backend.decide([state(bits=bits)])
    assert dec.source == Source.FALLBACK
    assert dec.options[1] == OPT["COLLECT_STONE"]  # kept
    assert dec.options[0] == oracle_plan(SPEC, bits)[0]  # no longer feasible: the oracle's
    recs = backend.drain_records()
    assert recs[-1].fallback and recs[-1].raw_reply == "still garbage"
    assert backend.counters["fallbacks"] == 1


def test_oracle_fallback_and_no_repair_setting():
    client = ScriptedClient(["garbage"])
    backend = LLMBackend(SPEC, client, LLMSettings(fallback="oracle", repair=False))
    (dec,) = backend.decide([state()])
    assert dec.options == oracle_plan(SPEC, WOOD_STONE) and len(client.calls) == 1


def test_identical_prompts_are_answered_from_the_cache(tmp_path):
    client = ScriptedClient([reply("CRAFT_PICKAXE", "CRAFT_PICKAXE")])
    path = tmp_path / "cache.json"
    backend = LLMBackend(SPEC, client, LLMSettings(cache_path=str(path)))
    first = backend.decide([state()])[0]
    again = backend.decide([state(), state()])
    assert first.source == Source.LLM and {d.source for d in again} == {Source.CACHE}
    assert len(client.calls) == 1 and backend.counters["cache_hits"] == 2
    backend.close()
    assert "COLLECT_WOOD" not in path.read_text()  # keys are hashes; values are option names
    reloaded = LLMBackend(SPEC, ScriptedClient(["never asked"]), LLMSettings(cache_path=str(path)))
    assert reloaded.decide([state()])[0].source == Source.CACHE


def test_invalid_replies_are_cached_as_their_fallback_unless_disabled():
    client = ScriptedClient(["garbage"])
    backend = LLMBackend(SPEC, client, LLMSettings(repair=False))
    first, again = backend.decide([state()])[0], backend.decide([state()])[0]
    assert len(client.calls) == 1 and again.options == first.options
    assert again.source == Source.FALLBACK and backend.counters["fallbacks"] == 2
    assert backend.drain_records()[-1].cache_hit
    client = ScriptedClient(["garbage"])
    backend = LLMBackend(SPEC, client, LLMSettings(repair=False, cache_invalid=False))
    backend.decide([state()])
    backend.decide([state()])
    assert len(client.calls) == 2


def test_backend_errors_are_not_cached():
    client = ScriptedClient([BackendError("timeout"), reply("CRAFT_PICKAXE", "CRAFT_PICKAXE")])
    backend = LLMBackend(SPEC, client)
    assert backend.decide([state()])[0].source == Source.FALLBACK
    assert backend.decide([state()])[0].source == Source.LLM


def test_lru_evicts_the_least_recently_used():
    cache = PromptCache(size=2)
    cache.put("a", {"options": []})
    cache.put("b", {"options": []})
    cache.get("a")
    cache.put("c", {"options": []})
    assert set(cache.data) == {"a", "c"}


def test_circuit_breaker_opens_backs_off_and_closes_on_recovery():
    now = [0.0]
    br = CircuitBreaker(failures=2, cooldown_s=10, max_cooldown_s=25, clock=lambda: now[0])
    br.failure()
    assert br.state == "closed"
    br.failure()
    assert br.state == "open" and not br.allow()
    now[0] = 10.0
    assert br.state == "half-open" and br.allow()
    br.failure()  # the trial failed: open again, cool-down doubled
    assert br.state == "open" and br.cooldown == 20
    now[0] = 30.0
    br.failure()
    assert br.cooldown == 25  # capped
    now[0] = 56.0
    br.success()
    assert br.state == "closed" and br.cooldown == 10


def test_a_down_backend_is_skipped_while_the_breaker_is_open():
    client = ScriptedClient([BackendError("connection refused")])
    backend = LLMBackend(SPEC, client, LLMSettings(breaker_failures=2, breaker_cooldown_s=60))
    for bits in (0, 1, 2, 3):  # distinct states: no cache
        (dec,) = backend.decide([state(bits=bits, triggers=(Trigger.STALE, Trigger.STALE))])
        assert dec.source == Source.FALLBACK and feasible(dec.options, bits)
    assert len(client.calls) == 2  # then the breaker answered without calling
    assert backend.counters["breaker_open_skips"] == 2
    assert backend.counters["backend_errors"] == 2


def test_secrets_are_redacted_from_error_text():
    assert "abc123" not in redact("401: bad key Bearer abc123 and sk-abc123")


# ---- through the Commander (dedup) and the config ------------------------------------------------


def test_envs_in_the_same_state_are_asked_once():
    client = ScriptedClient([reply("CRAFT_PICKAXE", "CRAFT_PICKAXE"), reply("IDLE", "IDLE")])
    cmd = Commander(SPEC, LLMBackend(SPEC, client))
    n = 64
    bits = np.array([WOOD_STONE] * 60 + [0] * 4)
    opts = np.tile([OPT["COLLECT_WOOD"], OPT["COLLECT_STONE"]], (n, 1))
    trig = np.tile([Trigger.SUCCESS, Trigger.NONE], (n, 1))
    ans = cmd.answer(np.arange(n), np.arange(n), bits, opts, trig, np.zeros((n, 2), int))
    assert ans.n_states == 2 and len(client.calls) == 2
    assert (ans.options[:60] == OPT["CRAFT_PICKAXE"]).all() and (
        ans.options[60:] == OPT["IDLE"]
    ).all()


def test_answer_parts_gives_cached_states_first_then_one_part_per_query():
    # three states: the wood+stone one already cached, two the model is asked (in order)
    client = ScriptedClient([reply("CRAFT_PICKAXE", "BUILD_BRIDGE"),
                             reply("COLLECT_WOOD", "COLLECT_STONE"), reply("IDLE", "MINE_IRON")])  # fmt: skip
    backend = LLMBackend(SPEC, client)
    backend.decide([state()])  # the cache now holds the wood+stone prompt
    cmd = Commander(SPEC, backend)
    bits = np.array([0, WOOD_STONE, SPEC.bits(["wood", "stone", "pickaxe"]), WOOD_STONE])
    opts = np.tile([OPT["COLLECT_WOOD"], OPT["COLLECT_STONE"]], (4, 1))
    trig = np.tile([Trigger.SUCCESS, Trigger.NONE], (4, 1))
    parts = cmd.answer_parts(np.arange(10, 14), np.arange(4), bits, opts, trig, None)
    first = next(parts)
    assert len(client.calls) == 1  # the cached part came before any new query
    assert first.env_ids.tolist() == [11, 13] and set(first.sources) == {Source.CACHE}
    assert (first.options == [OPT["CRAFT_PICKAXE"], OPT["BUILD_BRIDGE"]]).all()
    rest = list(parts)
    assert [p.env_ids.tolist() for p in rest] == [[10], [12]] and len(client.calls) == 3
    assert rest[0].options.tolist() == [[OPT["COLLECT_WOOD"], OPT["COLLECT_STONE"]]]
    assert rest[1].options.tolist() == [[OPT["IDLE"], OPT["MINE_IRON"]]]
    assert [p.n_states for p in [first, *rest]] == [1, 1, 1]
    assert backend.counters["decisions"] == 4 and backend.counters["cache_hits"] == 1


def test_make_backend_builds_llm_backends_from_the_config():
    cfg = TrainConfig()
    cfg.commander.backend = "ollama"
    cfg.commander.fallback = "oracle"
    cfg.hrl.reflection = False
    backend = make_backend("ollama", SPEC, cfg)
    assert isinstance(backend, LLMBackend) and backend.name == "ollama"
    assert backend.client.model == "qwen2.5:7b"
    assert backend.s.fallback == "oracle" and backend.s.reflection is False
    assert make_backend("openai", SPEC, cfg).client.model == "gpt-4o-mini"


def test_training_goes_on_while_the_backend_flaps(tmp_path):
    """A backend that fails, recovers, fails again: every update runs (fallbacks answer while it
    is down), the breaker opens on the failures and closes again on recovery."""
    from dagcraft.train import build_trainer

    calls = []

    def flapping(messages):
        calls.append(1)
        if len(calls) <= 3 or 6 <= len(calls) <= 8:
            raise BackendError("connection refused")
        return reply("IDLE", "IDLE")  # always feasible

    cfg = TrainConfig(num_envs=16, num_steps=64, run_dir=str(tmp_path), log_every=1000)
    cfg.hrl.stale_steps, cfg.hrl.cooldown = 10, 2
    cfg.ppo.torch_threads = 1
    settings = LLMSettings(breaker_failures=2, breaker_cooldown_s=0.0, cache_size=0)
    backend = LLMBackend(SPEC, ScriptedClient(flapping), settings)
    trainer = build_trainer(cfg, backend=backend)
    for _ in range(4):
        trainer.step()
    assert trainer.learner.updates == 4 and trainer.worker.env_steps > 0
    c = backend.counters
    assert c["backend_errors"] == 6 and c["fallbacks"] >= 6
    assert backend.breaker.opens >= 2  # opened by each outage
    assert backend.breaker.state == "closed" and len(calls) > 8  # and closed once it answered


def test_the_model_s_own_decisions_are_scored_against_the_oracle():
    """model_decisions / oracle_agree: a reply equal to the oracle's plan agrees, a feasible
    other one does not, a fallback is not the model's decision at all."""
    plan = [SPEC.options[o].name for o in oracle_plan(SPEC, WOOD_STONE)]
    other = ("IDLE", "IDLE")
    assert tuple(plan) != other
    client = ScriptedClient([reply(*plan), reply(*other), "garbage", "garbage"])
    backend = LLMBackend(SPEC, client, LLMSettings(cache_size=0))
    sources = [backend.decide([state(triggers=(Trigger.SUCCESS, Trigger.SUCCESS))])[0].source
               for _ in range(3)]  # fmt: skip
    assert sources[-1] == Source.FALLBACK and Source.FALLBACK not in sources[:2]
    assert backend.counters["model_decisions"] == 2
    assert backend.counters["oracle_agree"] == 1
    assert backend.counters["renamed_decisions"] == 0  # no alias in force yet


def test_decisions_under_an_alias_are_also_counted_apart():
    """After a semantic shift (an alias in force) each decision also counts in ``renamed_*``:
    the agreement and fallbacks under the new names alone; before it, nothing does."""
    plan = [SPEC.options[o].name for o in oracle_plan(SPEC, WOOD_STONE)]
    client = ScriptedClient(
        [reply(*plan), reply(*plan), "garbage", "garbage", reply("IDLE", "IDLE")]
    )
    backend = LLMBackend(SPEC, client, LLMSettings(cache_size=0))
    st = state(triggers=(Trigger.SUCCESS, Trigger.SUCCESS))
    backend.decide([st])
    target = next(iter(SPEC.display_names))
    backend.set_alias(target, "Zylorg")
    for _ in range(3):  # agrees; fallback (two bad replies); own but not the oracle's
        backend.decide([st])
    c = backend.counters
    assert (c["model_decisions"], c["oracle_agree"]) == (3, 2)
    assert (c["renamed_decisions"], c["renamed_fallbacks"]) == (3, 1)
    assert (c["renamed_model_decisions"], c["renamed_oracle_agree"]) == (2, 1)
