"""The ollama and openai backends against fake HTTP servers (FastAPI + uvicorn on 127.0.0.1):
the real ``ollama`` client and the real HTTP path, with good replies, malformed JSON, wrong
option names, infeasible options, slow replies (timeout), 500 errors and a refused connection.
Each case checks what training would see: a valid, DAG-feasible decision and the right counter."""

from __future__ import annotations

import json
import socket
import time

import pytest
from fake_llm import FakeLLMServer, good

from dagcraft.config import CommanderConfig
from dagcraft.contracts import Source, State, Trigger
from dagcraft.services.commander.llm import (
    LLMBackend,
    LLMSettings,
    OllamaClient,
    OpenAIClient,
)
from dagcraft.world import load_world

SPEC = load_world()
OPT = SPEC.option_index
WOOD_STONE = SPEC.bits(["wood", "stone"])
SECRET = "sk-test-very-secret-key-123"


@pytest.fixture(scope="module")
def server():
    with FakeLLMServer() as srv:
        yield srv


@pytest.fixture
def fresh(server):
    server.requests.clear()
    server.headers.clear()
    server.script = [good()]
    return server


def state(bits=WOOD_STONE) -> State:
    return State(bits, (OPT["COLLECT_WOOD"], OPT["COLLECT_STONE"]), (Trigger.SUCCESS, Trigger.NONE))


def ollama_backend(port: int, **settings) -> LLMBackend:
    client = OllamaClient(CommanderConfig(host=f"http://127.0.0.1:{port}", seed=7, num_predict=99))
    return LLMBackend(SPEC, client, LLMSettings(**{"timeout_s": 2.0, **settings}))


def test_ollama_good_reply_with_schema_options_and_tags(fresh):
    backend = ollama_backend(fresh.port)
    (dec,) = backend.decide([state()])
    assert dec.source == Source.LLM and dec.options == (OPT["CRAFT_PICKAXE"],) * 2
    assert dec.reasoning == "wood and stone are had"
    req = fresh.requests[0]
    assert req["model"] == "qwen2.5:7b" and req["stream"] is False
    assert req["options"]["seed"] == 7 and req["options"]["num_predict"] == 99
    enum = req["format"]["properties"]["agent_0_option"]["enum"]
    assert enum == [o.name for o in SPEC.options]  # options as enums, one per agent
    assert req["keep_alive"] == "10m"
    assert backend.client.models() == ["qwen2.5:7b"]


@pytest.mark.parametrize(
    "first",
    [
        '{"dag_check": "oops", "agent_0_option": ',
        good("FORGE_EXCALIBUR", "IDLE"),
        good("MINE_IRON", "IDLE"),
    ],
    ids=["malformed-json", "wrong-name", "infeasible"],
)
def test_ollama_bad_reply_is_repaired(fresh, first):
    fresh.script = [first, good()]
    backend = ollama_backend(fresh.port)
    (dec,) = backend.decide([state()])
    assert dec.source == Source.LLM and backend.counters["repaired"] == 1
    assert "invalid" in fresh.requests[1]["messages"][-1]["content"]


def test_ollama_slow_reply_times_out_and_falls_back(fresh):
    fresh.script = [("slow", 3.0, good())]
    backend = ollama_backend(fresh.port, timeout_s=0.5)
    t0 = time.monotonic()
    (dec,) = backend.decide([state()])
    assert time.monotonic() - t0 < 2.5  # the timeout, not the server, ended the wait
    assert dec.source == Source.FALLBACK and backend.counters["backend_errors"] == 1
    assert "Timeout" in backend.drain_records()[-1].error


def test_ollama_500_counts_toward_the_breaker(fresh):
    fresh.script = ["500"]
    backend = ollama_backend(fresh.port, breaker_failures=2, breaker_cooldown_s=60)
    for bits in (WOOD_STONE, 0, 1):
        (dec,) = backend.decide([state(bits)])
        assert dec.source == Source.FALLBACK
    assert len(fresh.requests) == 2 and backend.breaker.state == "open"
    assert "HTTP 500" in backend.drain_records()[0].error


def test_ollama_model_not_pulled_yet_falls_back(fresh):
    """The compose `--profile llm` case before `ollama-pull` has finished: each query fails fast
    (HTTP 404 naming the model), the fallback answers, and the record says why."""
    fresh.script = ["404"]
    backend = ollama_backend(fresh.port)
    t0 = time.monotonic()
    (dec,) = backend.decide([state()])
    assert time.monotonic() - t0 < 2.0  # no timeout waited out
    assert dec.source == Source.FALLBACK
    assert all(SPEC.option_feasible(o, WOOD_STONE) for o in dec.options)
    error = backend.drain_records()[-1].error
    assert "404" in error and "not found" in error, error


def test_ollama_connection_refused_falls_back():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    backend = ollama_backend(port)
    (dec,) = backend.decide([state()])
    assert dec.source == Source.FALLBACK
    assert "unreachable" in backend.drain_records()[-1].error


def test_breaker_closes_again_when_the_server_recovers(fresh):
    fresh.script = ["500", "500", good()]
    backend = ollama_backend(fresh.port, breaker_failures=2, breaker_cooldown_s=0.2)
    backend.decide([state(0)])
    backend.decide([state(1)])
    assert backend.breaker.state == "open"
    time.sleep(0.25)
    (dec,) = backend.decide([state()])
    assert dec.source == Source.LLM and backend.breaker.state == "closed"


def test_openai_compatible_endpoint_sends_the_key_but_never_records_it(fresh, monkeypatch):
    monkeypatch.setenv("DAGCRAFT_TEST_KEY", SECRET)
    client = OpenAIClient(CommanderConfig(base_url=f"http://127.0.0.1:{fresh.port}/v1",
                                         api_key_env="DAGCRAFT_TEST_KEY", model="gemini-2.0-flash"))  # fmt: skip
    fresh.script = ["500", good()]
    backend = LLMBackend(SPEC, client, LLMSettings(timeout_s=2.0))
    assert backend.decide([state()])[0].source == Source.FALLBACK
    (dec,) = backend.decide([state()])
    assert dec.source == Source.LLM
    assert fresh.headers[-1]["authorization"] == f"Bearer {SECRET}"
    body = fresh.requests[-1]
    assert body["model"] == "gemini-2.0-flash"
    assert body["response_format"]["json_schema"]["schema"]["required"][-1] == "agent_1_option"
    recorded = json.dumps([r.__dict__ for r in backend.drain_records()], default=repr)
    assert SECRET not in recorded
