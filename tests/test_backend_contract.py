"""Every commander backend the project ships passes the one backend contract
(``services/commander/contract.py``), as every PettingZoo env passes ``parallel_api_test``:
the oracle, the test fake, the scripted weights, and the LLM backend over each chat client
(a scripted client, the real Ollama and OpenAI clients against a fake server that follows the
reply schema, and the local transformers client on a tiny random model)."""

from __future__ import annotations

import json

import pytest
from fake_llm import FakeLLMServer

from dagcraft.config import CommanderConfig
from dagcraft.services.commander.contract import backend_contract_test, sample_states
from dagcraft.services.commander.core import (
    Backend,
    FakeBackend,
    OracleBackend,
    RandomFeasibleBackend,
    ScriptedWeights,
)
from dagcraft.services.commander.llm import (
    HFClient,
    LLMBackend,
    LLMSettings,
    OllamaClient,
    OpenAIClient,
    ScriptedClient,
)
from dagcraft.services.commander.oracle import oracle_plan
from dagcraft.world import load_world

SPEC = load_world()


def oracle_reply(messages) -> str:
    """A well-formed reply: the oracle's plan for the inventory the prompt shows, or weights."""
    text = messages[-1]["content"]
    if "w_" in text and "logit" in text:
        keys = [line.split('"')[1] for line in text.splitlines() if '": <float' in line]
        return json.dumps({"reasoning": "ok", **dict.fromkeys(keys, 1.0)})
    return json.dumps(
        {
            "dag_check": "ok",
            "reflection": "ok",
            **{
                f"agent_{a}_option": SPEC.options[o].name
                for a, o in enumerate(oracle_plan(SPEC, 0))
            },
        }
    )


@pytest.fixture(scope="module")
def server():
    with FakeLLMServer() as srv:
        srv.script = ["schema"]
        yield srv


def test_the_oracle_keeps_the_contract():
    backend_contract_test(OracleBackend(SPEC), SPEC)


def test_the_fake_keeps_the_contract():
    backend_contract_test(FakeBackend(SPEC), SPEC)
    backend_contract_test(FakeBackend(SPEC, script=lambda s: oracle_plan(SPEC, s.bits)), SPEC)


def test_the_random_feasible_commander_keeps_the_contract():
    backend = RandomFeasibleBackend(SPEC, seed=3)
    backend_contract_test(backend, SPEC)
    states = sample_states(SPEC, n=20)
    for st, dec in zip(states, backend.decide(states), strict=True):  # feasible, never random junk
        for agent, o in enumerate(dec.options):
            opt = SPEC.options[o]
            assert opt.is_idle or (agent in opt.agents and SPEC.option_feasible(o, st.bits))


def test_the_scripted_weights_keep_the_contract():
    backend_contract_test(ScriptedWeights(SPEC), SPEC)


def test_the_llm_backend_keeps_the_contract_over_a_scripted_client():
    backend_contract_test(LLMBackend(SPEC, ScriptedClient(oracle_reply)), SPEC)


@pytest.mark.parametrize("api", ["ollama", "openai"])
def test_the_llm_backend_keeps_the_contract_over_each_http_client(server, api):
    url = f"http://127.0.0.1:{server.port}"
    client = (OllamaClient(CommanderConfig(host=url)) if api == "ollama"
              else OpenAIClient(CommanderConfig(base_url=url + "/v1")))  # fmt: skip
    backend = LLMBackend(SPEC, client, LLMSettings(timeout_s=5.0))
    backend_contract_test(backend, SPEC, states=sample_states(SPEC, n=4))
    assert server.requests and all(r.get("model") for r in server.requests)


def test_the_llm_backend_keeps_the_contract_over_the_local_model(tmp_path):
    from dagcraft.finetune.tiny import build_tiny_model

    model = str(build_tiny_model(tmp_path / "tiny"))
    client = HFClient(CommanderConfig(model=model, reasoning_tokens=2))
    backend_contract_test(LLMBackend(SPEC, client), SPEC, states=sample_states(SPEC, n=3))


def test_the_contract_catches_a_broken_backend():
    class Broken(Backend):
        name = "broken"
        options = True

        def decide(self, states):
            return []  # one decision short per state

    with pytest.raises(AssertionError, match="decisions for"):
        backend_contract_test(Broken(SPEC), SPEC)

    class Liar(Backend):
        name = "liar"
        options = True
        inventory_only = True

        def decide(self, states):
            return [FakeBackend(SPEC).decide([s])[0] for s in states]  # echoes the options

    with pytest.raises(AssertionError, match="inventory_only"):
        backend_contract_test(Liar(SPEC), SPEC)
