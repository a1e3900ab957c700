"""Text from outside, at every boundary (issue 23): a lone UTF-16 surrogate, NUL, invalid
UTF-8 bytes and overlong text in an LLM reply (scripted, and over real HTTP from the Ollama and
OpenAI clients), a world file, a config file and a Control message never raise: each is made
valid UTF-8 where it enters (lone surrogate -> U+FFFD, bad byte -> U+FFFD), it reaches the MCAP
recording, reads back, and a raw reply that had to be cleaned is kept losslessly as bytes
(``CommanderQueryLog.raw_reply_bytes``). ``parse_assignment`` does a bounded amount of work on
pathological text, whatever the reply's length."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from fake_llm import FakeLLMServer
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dagcraft import codec, topics
from dagcraft.config import config_from_text, load_config
from dagcraft.contracts import QueryRecord, Report, Requests, State, Stop, Trigger, WeightUpdate
from dagcraft.proto import pb
from dagcraft.service import send_control
from dagcraft.services.commander import replies
from dagcraft.services.commander.driver import CommanderDriver
from dagcraft.services.commander.llm import LLMBackend, LLMSettings, ScriptedClient
from dagcraft.services.monitor.recorder import decode, read_messages
from dagcraft.text import clean_text, clean_tree, from_lossless_bytes, lossless_bytes
from dagcraft.transport import LocalTransport, RecordingSink
from dagcraft.world import default_world_path, load_world, parse_world_text

SPEC = load_world()
OPT = SPEC.option_index
WOOD_STONE = SPEC.bits(["wood", "stone"])
LONE = "\udcff"  # what json.loads makes of a "\udcff" escape

#: Every character, lone surrogates (category Cs) and NUL included.
ANY_CHAR = st.characters(exclude_categories=())
ANY_TEXT = st.text(ANY_CHAR, max_size=200)


def valid_utf8(s: str) -> bool:
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def reply(a0="CRAFT_PICKAXE", a1="CRAFT_PICKAXE", check="ok") -> str:
    return json.dumps({"dag_check": check, "agent_0_option": a0, "agent_1_option": a1})


def surrogate_reply() -> str:
    """A valid assignment whose reasoning holds a lone surrogate, as json.loads of a server's
    ``"\\udcff"`` escape leaves it in the reply text (the text itself is not JSON-escaped)."""
    return (
        '{"dag_check": "wood ' + LONE + ' stone", "agent_0_option": "CRAFT_PICKAXE", '
        '"agent_1_option": "CRAFT_PICKAXE"}'
    )


def report(bits=WOOD_STONE, request_id=7) -> Report:
    opts = np.array([[OPT["COLLECT_WOOD"], OPT["COLLECT_STONE"]]], np.int64)
    return Report(0, Requests(
        env_ids=np.array([0]), request_ids=np.array([request_id], np.uint64),
        bits=np.array([bits]), options=opts, ages=np.zeros((1, 2), np.int64),
        triggers=np.array([[Trigger.SUCCESS, Trigger.NONE]], np.int64),
    ))  # fmt: skip


def recorded(path: Path) -> list[tuple[str, object]]:
    return [(rec.key, decode(rec)) for rec in read_messages(path)]


def record_run(tmp_path: Path, cfg_text: str, client, drive) -> tuple[list, dict]:
    """A commander driver (config ``cfg_text``, an LLM backend over ``client``) on the local
    transport with a recording sink; ``drive(driver, backend)`` feeds it. Returns the recorded
    messages (read back from the MCAP file) and the driver's counters."""
    cfg = config_from_text(cfg_text)
    backend = LLMBackend(SPEC, client, LLMSettings(repair=False))
    sink = RecordingSink(SPEC, tmp_path, "text", skip=())
    out = LocalTransport(SPEC, "text", sinks=[sink])
    driver = CommanderDriver(SPEC, cfg, out, backend=backend)
    try:
        drive(driver, backend)
    finally:
        driver.close()
        sink.close()
    return recorded(sink.path), driver.counters


# ---- the helper ------------------------------------------------------------------------------


def test_clean_text_replaces_lone_surrogates_joins_pairs_and_keeps_the_rest():
    assert clean_text("wood " + LONE + " stone") == "wood \ufffd stone"
    assert clean_text("\ud83d\ude00") == "\U0001f600"  # a pair as two code points: joined
    assert clean_text("\ude00\ud83d") == "\ufffd\ufffd"  # the wrong order: two lone halves
    assert clean_text("a\x00b\U0001f600") == "a\x00b\U0001f600"  # NUL and astral: kept
    plain = "nothing to do"
    assert clean_text(plain) is plain
    assert clean_text(b"ok \xff\xc3(") == "ok \ufffd\ufffd("  # invalid UTF-8 bytes
    assert clean_text(None) == "" and clean_text(3) == "3"
    doc = {"a" + LONE: ["x", "y\ud800"], "b": 1}
    assert clean_tree(doc) == {"a\ufffd": ["x", "y\ufffd"], "b": 1}
    same = {"a": ["x"], "b": {"c": 1}}
    assert clean_tree(same) is same


@given(ANY_TEXT)
def test_clean_text_is_valid_utf8_and_idempotent_and_the_bytes_are_lossless(s):
    out = clean_text(s)
    assert valid_utf8(out)
    assert clean_text(out) == out
    assert valid_utf8(s) == (out == s)  # only what UTF-8 cannot encode changes
    assert from_lossless_bytes(lossless_bytes(s)) == s


# ---- LLM replies: the query log of an HRL assignment and of a Mixing Board weight query -------


def test_a_lone_surrogate_in_an_assignment_reply_is_recorded_not_raised(tmp_path):
    raw = surrogate_reply()

    def drive(driver, backend):
        driver.on_report(report())
        while driver.step(0.0):
            pass

    msgs, counters = record_run(tmp_path, "mode: hrl\n", ScriptedClient([raw]), drive)
    assert counters.get("errors", 0) == 0
    (ans,) = [m for _, m in msgs if isinstance(m, pb.OptionAssignment)]
    assert list(ans.options) == [OPT["CRAFT_PICKAXE"]] * 2  # the reply was used
    (log,) = [m for _, m in msgs if isinstance(m, pb.CommanderQueryLog)]
    assert log.raw_reply == raw.replace(LONE, "\ufffd")  # valid text, the rest verbatim
    assert log.reasoning == "wood \ufffd stone"
    assert from_lossless_bytes(log.raw_reply_bytes) == raw  # the original, losslessly
    assert codec.query_log_from_msg(log).raw_reply_bytes == lossless_bytes(raw)


def test_a_clean_reply_keeps_no_raw_bytes(tmp_path):
    def drive(driver, backend):
        driver.on_report(report())
        while driver.step(0.0):
            pass

    msgs, _ = record_run(tmp_path, "mode: hrl\n", ScriptedClient([reply()]), drive)
    (log,) = [m for _, m in msgs if isinstance(m, pb.CommanderQueryLog)]
    assert log.raw_reply == reply() and log.raw_reply_bytes == b""  # no copy of valid text


def test_a_lone_surrogate_in_a_weights_reply_does_not_cost_the_weight_vector(tmp_path):
    raw = '{"reasoning": "go ' + LONE + '", "w_wood": 2.0}'
    stats = {
        "update": 3,
        "completion": {s.name: 0.5 for s in SPEC.subtasks},
        "td_error_mean": [0.1, 0.1],
        "td_error_var": [0.2, 0.2],
        "mean_env_reward": 0.0,
    }

    def drive(driver, backend):
        text, cached = backend.ask_weights("### weights\n" + ' "w_wood": <float>\n')
        assert text == raw.replace(LONE, "\ufffd") and not cached
        driver.on_stats(stats)  # publishes the query log, then the update's weights

    msgs, _ = record_run(tmp_path, "mode: mixing\n", ScriptedClient([raw]), drive)
    (log,) = [m for _, m in msgs if isinstance(m, pb.CommanderQueryLog)]
    assert log.kind == pb.CommanderQueryLog.KIND_WEIGHTS
    assert log.raw_reply == raw.replace(LONE, "\ufffd")
    assert from_lossless_bytes(log.raw_reply_bytes) == raw
    (vec,) = [m for _, m in msgs if isinstance(m, pb.WeightVector)]
    assert vec.update == 4


@pytest.mark.parametrize("raw", ["x" + LONE, "\x00" * 3, LONE * 5000, "é" + "\ud800" + "{"])
def test_any_unusable_reply_falls_back_and_is_recorded(tmp_path, raw):
    def drive(driver, backend):
        driver.on_report(report())
        while driver.step(0.0):
            pass

    msgs, counters = record_run(tmp_path, "mode: hrl\n", ScriptedClient([raw]), drive)
    assert counters.get("errors", 0) == 0
    (log,) = [m for _, m in msgs if isinstance(m, pb.CommanderQueryLog)]
    assert log.fallback and log.error.startswith("invalid reply")
    assert log.raw_reply == clean_text(raw)
    assert from_lossless_bytes(log.raw_reply_bytes or log.raw_reply.encode()) == raw


# ---- over HTTP: the real Ollama and OpenAI clients, a server that sends "\udcff" -----------------


@pytest.fixture(scope="module")
def server():
    with FakeLLMServer() as srv:
        yield srv


@pytest.mark.parametrize("kind", ["ollama", "openai"])
def test_a_surrogate_escape_from_a_server_is_cleaned_at_the_client(server, kind):
    from dagcraft.config import CommanderConfig
    from dagcraft.services.commander.llm import OllamaClient, OpenAIClient

    raw = surrogate_reply()
    server.script = [raw]  # the server JSON-encodes it: the body has a "\udcff" escape
    base = f"http://127.0.0.1:{server.port}"
    client = (OllamaClient(CommanderConfig(host=base)) if kind == "ollama"
              else OpenAIClient(CommanderConfig(base_url=base + "/v1")))  # fmt: skip
    backend = LLMBackend(SPEC, client, LLMSettings(timeout_s=5.0, repair=False))
    st_ = State(WOOD_STONE, (OPT["COLLECT_WOOD"], OPT["COLLECT_STONE"]),
                (Trigger.SUCCESS, Trigger.NONE))  # fmt: skip
    (dec,) = backend.decide([st_])
    backend.close()
    (rec,) = backend.drain_records()
    assert valid_utf8(rec.raw_reply) and valid_utf8(dec.reasoning)
    (msg,) = codec.encode(topics.QUERY_LOG, rec, SPEC, run_id="r", sender="c")
    wire = pb.CommanderQueryLog.FromString(msg.SerializeToString())
    assert valid_utf8(wire.raw_reply) and "\ufffd" in wire.raw_reply + wire.reasoning


@pytest.mark.parametrize("kind", ["ollama", "openai"])
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow,
          HealthCheck.data_too_large])  # fmt: skip
@given(text=st.lists(st.one_of(ANY_TEXT, st.just(LONE), st.just(reply())), max_size=3).map("".join))
def test_any_reply_over_http_is_recorded_valid_and_losslessly(server, kind, text):
    from dagcraft.config import CommanderConfig
    from dagcraft.services.commander.llm import OllamaClient, OpenAIClient

    server.script = [text]
    sent = json.loads(json.dumps(text))  # what the body says (an escaped pair is joined)
    base = f"http://127.0.0.1:{server.port}"
    client = (OllamaClient(CommanderConfig(host=base)) if kind == "ollama"
              else OpenAIClient(CommanderConfig(base_url=base + "/v1")))  # fmt: skip
    backend = LLMBackend(SPEC, client, LLMSettings(timeout_s=5.0, repair=False))
    st_ = State(WOOD_STONE, (OPT["COLLECT_WOOD"], OPT["COLLECT_STONE"]),
                (Trigger.SUCCESS, Trigger.NONE))  # fmt: skip
    backend.decide([st_])
    backend.close()
    (rec,) = backend.drain_records()
    assert not rec.error.startswith("backend error"), rec.error
    (msg,) = codec.encode(topics.QUERY_LOG, rec, SPEC, run_id="r", sender="c")
    back = codec.query_log_from_msg(pb.CommanderQueryLog.FromString(msg.SerializeToString()))
    assert back.raw_reply == clean_text(sent) and back.original_reply == sent


# ---- world and config files ------------------------------------------------------------------


def _thesis_text() -> str:
    return default_world_path().read_text(encoding="utf-8")


def test_a_world_file_with_a_surrogate_escape_and_bad_bytes_loads_and_records(tmp_path):
    text = _thesis_text().replace("display: Workbench", 'display: "Work\\udcffbench\\0"', 1)
    assert text != _thesis_text()
    path = tmp_path / "bad.yaml"
    # a Latin-1 byte in a comment, as an editor may save it
    path.write_bytes(text.encode() + b"\n# caf\xe9\n")
    spec = load_world(path)
    assert spec.display_names["workbench"] == "Work\ufffdbench\x00"
    assert "caf\ufffd" in spec.source_yaml and valid_utf8(spec.source_yaml)
    (msg,) = codec.encode(topics.WORLD, spec, spec, run_id="r", sender="learner")
    back = pb.WorldSpec.FromString(msg.SerializeToString())
    assert back.sha256 == spec.sha256
    # the recorded world re-parses (the dashboard and replay rebuild it from source_yaml)
    assert parse_world_text(back.source_yaml).display_names == spec.display_names


def test_a_world_whose_names_hold_surrogates_encodes(tmp_path):
    text = _thesis_text().replace("display: Wood", 'display: "\\ud800"', 1)
    spec = parse_world_text(text)
    assert spec.display_names["wood"] == "\ufffd"
    codec.encode(topics.WORLD, spec, spec, run_id="r", sender="s")[0].SerializeToString()


def test_a_config_with_a_surrogate_escape_or_bad_bytes_loads(tmp_path):
    cfg = config_from_text('name: "run\\udcff"\nshift: {aliases: {wood: "W\\ud800"}}\n')
    assert cfg.name == "run\ufffd" and cfg.shift.aliases == {"wood": "W\ufffd"}
    path = tmp_path / "c.yaml"
    path.write_bytes(b"name: caf\xe9\n")
    assert load_config(path).name == "caf\ufffd"


# ---- Control messages --------------------------------------------------------------------------


class _Bus:
    def __init__(self):
        self.sent = []

    def publish(self, key, msg):
        self.sent.append((key, msg.SerializeToString()))


def test_a_control_with_bad_aliases_and_reason_is_sent_clean():
    bus = _Bus()
    send_control(bus, "run", pb.Control.COMMAND_ALIAS, reason="why" + LONE, token="t",
                 aliases={"workbench": "Fur" + LONE + "nace", "x\ud800": "y\x00"})  # fmt: skip
    ((_, payload),) = bus.sent
    msg = pb.Control.FromString(payload)
    assert dict(msg.aliases) == {"workbench": "Fur\ufffdnace", "x\ufffd": "y\x00"}
    assert msg.reason == "why\ufffd"


def test_a_controls_aliases_reach_the_llm_prompt_valid_and_with_nul_kept(tmp_path):
    bus = _Bus()
    send_control(bus, "run", pb.Control.COMMAND_ALIAS, token="t",
                 aliases={"workbench": "Fur" + LONE + "\x00nace"})  # fmt: skip
    ((_, payload),) = bus.sent
    control = pb.Control.FromString(payload)  # what the commander service receives
    client = ScriptedClient([reply()])

    def drive(driver, backend):
        for target, display in control.aliases.items():  # CommanderService._on_control
            driver.set_alias(target, display)
        driver.on_report(report())
        while driver.step(0.0):
            pass

    msgs, counters = record_run(tmp_path, "mode: hrl\n", client, drive)
    assert counters.get("errors", 0) == 0
    system = client.calls[0][0]["content"]
    assert "Fur\ufffd\x00nace" in system and valid_utf8(system)  # NUL is kept: valid UTF-8
    (log,) = [m for _, m in msgs if isinstance(m, pb.CommanderQueryLog)]
    assert log.parsed_json and not log.fallback


# ---- the codec, defensively: every str that goes into a string field ---------------------------


def test_every_text_field_the_codec_writes_is_cleaned():
    rec = QueryRecord("assignment", "b" + LONE, model="m" + LONE, prompt="p" + LONE,
                      raw_reply="r" + LONE, parsed_json="j" + LONE, error="e" + LONE,
                      reasoning="z" + LONE)  # fmt: skip
    (msg,) = codec.encode(topics.QUERY_LOG, rec, SPEC, run_id="run" + LONE, sender="s" + LONE)
    back = pb.CommanderQueryLog.FromString(msg.SerializeToString())
    for field in ("backend", "model", "prompt", "raw_reply", "parsed_json", "error", "reasoning"):
        assert getattr(back, field).endswith("\ufffd"), field
    assert back.header.run_id == "run\ufffd" and back.header.sender == "s\ufffd"
    w = WeightUpdate(1, [t.name for t in SPEC.targets], [1.0] * len(SPEC.targets), 0.5,
                     reasoning="r" + LONE, trigger="t" + LONE)  # fmt: skip
    (wmsg,) = codec.encode(topics.WEIGHTS, w, SPEC, run_id="r", sender="s")
    assert pb.WeightVector.FromString(wmsg.SerializeToString()).reasoning == "r\ufffd"
    (cmsg,) = codec.encode(topics.CONTROL, Stop("done" + LONE), SPEC, run_id="r", sender="s")
    assert pb.Control.FromString(cmsg.SerializeToString()).reason == "done\ufffd"


def test_the_recorder_takes_a_bad_key_and_bad_metadata(tmp_path):
    from dagcraft.services.monitor.recorder import McapRecorder, info

    path = tmp_path / "r.mcap"
    with McapRecorder(path, metadata={"experiment" + LONE: "x\ud800"}, background_flush=False) as r:
        r.write("dagcraft/run" + LONE + "/control", "dagcraft.v1.Control", b"")
    (rec,) = read_messages(path)
    assert rec.key == "dagcraft/run\ufffd/control"
    assert info(path)["metadata"]["experiment\ufffd"] == "x\ufffd"


# ---- parse_assignment: bounded work ------------------------------------------------------------


class _CountingDecoder:
    """Wraps the extractor's JSON decoder: how many characters its tries could read in all."""

    def __init__(self, inner):
        self.inner, self.tries, self.chars = inner, 0, 0

    def raw_decode(self, s, idx=0):
        self.tries += 1
        self.chars += len(s) - idx
        return self.inner.raw_decode(s, idx)


@pytest.fixture
def counting(monkeypatch):
    dec = _CountingDecoder(replies._DECODER)
    monkeypatch.setattr(replies, "_DECODER", dec)
    return dec


PATHOLOGICAL = {
    "nested": '{"a":' * 3600,  # the issue's 18k-character reply
    "nested closed": '{"a":' * 3600 + "1" + "}" * 3600,
    "wide unclosed": '{"a":[' * 200 + "1," * 9000,  # every try reads to the end
    "fenced": "```json\n" + '{"a":[' * 200 + "1," * 9000 + "```",
    "long": '{"a":[' * 200 + "1," * 500_000,  # far past any generation limit
}


@pytest.mark.parametrize("name", list(PATHOLOGICAL))
def test_parse_assignment_does_bounded_work_on_pathological_text(counting, name):
    text = PATHOLOGICAL[name]
    with pytest.raises(replies.ReplyError):  # a fallback, not a hang or a crash
        replies.parse_assignment(text, SPEC, WOOD_STONE)
    assert counting.tries <= replies.MAX_CANDIDATES
    assert counting.chars <= replies.MAX_SCAN_CHARS + replies.MAX_REPLY_CHARS


def test_the_bounds_keep_ordinary_replies():
    good = reply()
    prose = "Let me think. {not json} " * 40 + "```json\n" + good + "\n```"
    for text in (good, prose, "x" * (replies.MAX_REPLY_CHARS - len(good) - 1) + good):
        assert replies.parse_assignment(text, SPEC, WOOD_STONE).options == (
            OPT["CRAFT_PICKAXE"],) * 2  # fmt: skip
    beyond = "x" * replies.MAX_REPLY_CHARS + good  # past the examined prefix: not read
    with pytest.raises(replies.ReplyError, match="no JSON object"):
        replies.parse_assignment(beyond, SPEC, WOOD_STONE)


# ---- the property: arbitrary text through every boundary into a recording and back -------------


def _pieces():
    return st.one_of(
        ANY_TEXT,
        st.just(LONE), st.just("\x00"), st.just("\ud83d\ude00"),
        st.builds(lambda c, n: c * n, st.sampled_from(["x", LONE, "{", "\x00", "é"]),
                  st.integers(2000, 40_000)),
        st.just(reply()),
    )  # fmt: skip


TEXTS = st.lists(_pieces(), min_size=1, max_size=4).map("".join)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
          HealthCheck.function_scoped_fixture, HealthCheck.data_too_large])  # fmt: skip
@given(raw=TEXTS, weights=TEXTS, display=TEXTS, reason=TEXTS)
def test_any_text_through_every_boundary_records_and_reads_back(tmp_path_factory, raw, weights,
                                                                display, reason):  # fmt: skip
    tmp = tmp_path_factory.mktemp("prop")
    # a world file whose display name is the text (a YAML escape for every character)
    esc = json.dumps("Bench " + display[:2000])  # JSON escapes are YAML double-quoted ones
    world_text = _thesis_text().replace("display: Workbench", f"display: {esc}", 1)
    spec = parse_world_text(world_text)
    assert valid_utf8(spec.display_names["workbench"])
    stats = {
        "update": 0,
        "completion": {s.name: 0.0 for s in spec.subtasks},
        "td_error_mean": [0.0, 0.0],
        "td_error_var": [0.0, 0.0],
        "mean_env_reward": 0.0,
    }

    def drive(driver, backend):
        bus = _Bus()  # an operator's alias, as the commander service receives it
        send_control(bus, "prop", pb.Control.COMMAND_ALIAS, aliases={"workbench": reason})
        for target, display in pb.Control.FromString(bus.sent[0][1]).aliases.items():
            driver.set_alias(target, display)
        driver.on_report(report())
        while driver.step(0.0):
            pass
        backend.ask_weights("report")
        driver.out.publish(topics.CONTROL, Stop(reason))

    cfg = config_from_text("mode: hrl\n")
    client = ScriptedClient([raw, weights])
    backend = LLMBackend(spec, client, LLMSettings(repair=False))
    sink = RecordingSink(spec, tmp, "prop", skip=())
    out = LocalTransport(spec, "prop", sinks=[sink])
    driver = CommanderDriver(spec, cfg, out, backend=backend)
    try:
        out.publish(topics.WORLD, spec, sender="learner")
        drive(driver, backend)
        for rec in backend.drain_records():
            out.publish(topics.QUERY_LOG, rec, sender="commander")
        out.publish(topics.STATS, {**stats, **_stat_defaults()}, sender="learner")
    finally:
        driver.close()
        sink.close()
    assert driver.counters.get("errors", 0) == 0
    # what went to the model (world display names, the alias) was text too
    assert all(valid_utf8(m["content"]) for call in client.calls for m in call)
    assert clean_text(reason) in client.calls[0][0]["content"]
    msgs = recorded(sink.path)
    logs = [m for _, m in msgs if isinstance(m, pb.CommanderQueryLog)]
    by_raw = {}
    for m in logs:
        for field in ("prompt", "raw_reply", "reasoning", "error"):
            assert valid_utf8(getattr(m, field))
        rec = codec.query_log_from_msg(m)
        original = from_lossless_bytes(rec.raw_reply_bytes) if rec.raw_reply_bytes else m.raw_reply
        by_raw[original] = m
    assert raw in by_raw and weights in by_raw  # both replies, losslessly
    assert by_raw[raw].raw_reply == clean_text(raw)
    (world,) = [m for _, m in msgs if isinstance(m, pb.WorldSpec)]
    assert parse_world_text(world.source_yaml).display_names == spec.display_names
    (stop,) = [m for _, m in msgs if isinstance(m, pb.Control)]
    assert stop.reason == clean_text(reason)
    (ans,) = [m for _, m in msgs if isinstance(m, pb.OptionAssignment)]
    assert len(ans.options) == SPEC.n_agents


def _stat_defaults() -> dict:
    return dict(env_steps=0, policy_version=0, goal_success_rate=0.0, approx_kl_max=0.0,
                approx_kl_mean=0.0, early_stop=False, kl_early_stops_total=0, policy_loss=0.0,
                value_loss=0.0, entropy=0.0, explained_variance=0.0, clipfrac=0.0,
                env_steps_per_s=0.0, update_seconds=0.0, wall_s=0.0, episodes=0,
                mean_episode_return=0.0)  # fmt: skip
