"""Fuzzing every parser the services expose (hypothesis), except the LLM-reply parsers (fuzzed
with the commander's tests).

The contract each test checks is the one a service relies on to keep running:

* protobuf handlers (``dagcraft.codec.*_from_msg``, fed by the bus): for any message that parsed
  as the right type (random field values, mutated bytes of a real message, truncations), the
  function either returns data the consumer can use, or raises ``ValueError``. Anything else
  (IndexError, TypeError, OverflowError, MemoryError ...) would be a callback error on the bus
  and a state the service did not plan for. What a handler accepts is then handed to its real
  consumer (the commander's core, the sim's option controller, the actor, the learner's
  rollout buffer), which must not raise either.
* config loading (``config_from_text``) and world specs (``parse_world_text``): random YAML,
  random text and mutated real files raise only ``ConfigError`` (whose message names the
  source), never another exception.

Each test counts the inputs it tried (``FUZZ_COUNTS``); the totals are printed at the end of the
module (``pytest -s``) and recorded in docs/reliability.md. ``@pytest.mark.slow`` versions run
many more examples.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from google.protobuf.message import DecodeError
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dagcraft import codec
from dagcraft.config import TrainConfig, config_from_text
from dagcraft.contracts import PolicyUpdate, Report
from dagcraft.nets import check_state_dict
from dagcraft.proto import ALLOWED_DTYPES, pack_array, pb, unpack_array
from dagcraft.rollout import concat_rollouts
from dagcraft.services.commander.core import Commander, OracleBackend
from dagcraft.services.sim.worker import SimWorker
from dagcraft.world import default_world_path, load_world, parse_world_text
from dagcraft.yamlpos import ConfigError

ROOT = Path(__file__).resolve().parent.parent
torch.set_num_threads(1)  # the machine is shared; the actor here is tiny
SPEC = load_world(None)
FAST = int(os.environ.get("DAGCRAFT_FUZZ_EXAMPLES", "150"))
SLOW = 3000
FUZZ_COUNTS: collections.Counter = collections.Counter()

COMMON = dict(
    deadline=None,
    derandomize=False,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    database=None,
)


@pytest.fixture(scope="module", autouse=True)
def _report_counts():
    yield
    total = sum(FUZZ_COUNTS.values())
    lines = [f"  {k}: {n}" for k, n in sorted(FUZZ_COUNTS.items())]
    print(f"\nfuzz inputs tried: {total}\n" + "\n".join(lines))


# ---- real messages to mutate ------------------------------------------------------------------


def _tiny_cfg() -> TrainConfig:
    return config_from_text("num_envs: 3\nnum_steps: 4\nhrl: {stale_steps: 3, cooldown: 1}\n")


def _make_samples():
    """One real message of every handled type, from a real (tiny) sim worker and commander."""
    cfg = _tiny_cfg()
    commander = Commander(SPEC, OracleBackend(SPEC))
    requests = []

    def answer(req):
        requests.append(req)
        ans = commander.answer(req.env_ids, req.request_ids, req.bits, req.options, req.triggers,
                               req.ages)  # fmt: skip
        return ans.env_ids, ans.request_ids, ans.options

    worker = SimWorker(SPEC, cfg, seed=0)
    worker.answer = answer
    ro = worker.collect()
    ro.env_offset = 0
    rollout = codec.rollout_to_msg(ro, "fuzz", "sim-0")
    policy = codec.policy_to_msg(PolicyUpdate(3, worker.actor.state_dict()), "fuzz", "learner")
    req = next(r for r in requests if len(r.env_ids))
    report = codec.requests_to_msg(Report(0, req, env_step=1), SPEC, run_id="fuzz", sender="sim-0")
    ans = commander.answer(req.env_ids, req.request_ids, req.bits, req.options, req.triggers,
                           req.ages)  # fmt: skip
    assignment = codec.assignment_to_msg(ans, SPEC, run_id="fuzz", sender="commander")
    return worker, {"rollout": rollout, "policy": policy, "report": report,
                    "assignment": assignment}  # fmt: skip


WORKER, SAMPLES = _make_samples()
ACTOR_STATE = {k: v.clone() for k, v in WORKER.actor.state_dict().items()}
COMMANDER = Commander(SPEC, OracleBackend(SPEC))


# ---- the handlers and their consumers -----------------------------------------------------------


def _consume_rollout(msg: pb.RolloutBatch) -> None:
    ro = codec.rollout_from_msg(msg, SPEC)
    # what the learner does with it next: concatenate, count, rebuild observations
    ro = concat_rollouts([ro])
    assert ro.state.shape[:2] == (ro.num_steps + 1, ro.num_envs)
    assert np.isfinite(ro.state).all()
    ro.real_steps()


def _consume_policy(msg: pb.PolicyWeights) -> None:
    weights = codec.policy_from_msg(msg).state_dict
    check_state_dict(weights, ACTOR_STATE)  # what the sim does with it
    WORKER.actor.load_state_dict(weights)
    WORKER.actor.load_state_dict(ACTOR_STATE)


def _consume_report(msg: pb.InventoryReport) -> None:
    r = codec.report_from_msg(msg, SPEC).requests
    ans = COMMANDER.answer(r.env_ids, r.request_ids, r.bits, r.options, r.triggers, r.ages)
    codec.assignment_to_msg(ans, SPEC, run_id="fuzz", sender="commander")


def _consume_assignment(msg: pb.OptionAssignment) -> None:
    a = codec.assignment_from_msg(msg, SPEC)
    env_ids, request_ids, options = a.env_ids, a.request_ids, a.options
    # the sim's filter, then its option controller
    ok = (env_ids >= 0) & (env_ids < WORKER.sim.num_envs)
    WORKER.controller.apply(env_ids[ok], request_ids[ok], options[ok])


HANDLERS = {
    "rollout": (pb.RolloutBatch, _consume_rollout),
    "policy": (pb.PolicyWeights, _consume_policy),
    "report": (pb.InventoryReport, _consume_report),
    "assignment": (pb.OptionAssignment, _consume_assignment),
}


def _feed(kind: str, msg) -> None:
    """The handler contract: it accepts (consumer runs) or raises ValueError; nothing else."""
    FUZZ_COUNTS[f"protobuf/{kind}"] += 1
    with contextlib.suppress(ValueError):
        HANDLERS[kind][1](msg)


def _feed_bytes(kind: str, data: bytes) -> None:
    """Bytes as the bus sees them: what does not parse is the bus's ``decode_error``."""
    cls = HANDLERS[kind][0]
    try:
        msg = cls.FromString(data)
    except DecodeError:
        FUZZ_COUNTS[f"protobuf/{kind}"] += 1
        return
    _feed(kind, msg)


def test_the_real_samples_are_accepted() -> None:
    """The fuzz starts from messages the handlers accept (else it would test nothing)."""
    for kind, msg in SAMPLES.items():
        HANDLERS[kind][1](msg)


# ---- byte-level mutation of real messages ----------------------------------------------------

KINDS = st.sampled_from(sorted(HANDLERS))


@st.composite
def mutated_bytes(draw, kind: str | None = None):
    kind = kind or draw(KINDS)
    data = bytearray(SAMPLES[kind].SerializeToString())
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "truncate", "insert", "delete", "byte"]))
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "byte":
            data[i] = draw(st.integers(0, 255))
        elif op == "truncate":
            del data[i:]
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        else:
            del data[i : i + draw(st.integers(1, 32))]
    return kind, bytes(data)


@settings(max_examples=FAST * 4, **COMMON)
@given(mutated_bytes())
def test_mutated_messages_are_accepted_or_refused_with_value_error(case) -> None:
    _feed_bytes(*case)


@settings(max_examples=FAST, **COMMON)
@given(KINDS, st.binary(max_size=512))
def test_random_bytes_are_accepted_or_refused_with_value_error(kind, data) -> None:
    _feed_bytes(kind, data)


# ---- field-level mutation (values a byte flip rarely reaches) ---------------------------------

BIG_INTS = st.one_of(
    st.integers(0, 8),
    st.sampled_from([2**31 - 1, 2**32 - 1, 2**63 - 1, 2**64 - 1]),
    st.integers(0, 2**64 - 1),
)
DIMS = st.lists(st.one_of(st.integers(0, 6), st.sampled_from([2**31, 2**62, 2**63 - 1])),
                max_size=4)  # fmt: skip


@st.composite
def arrays(draw, name: str):
    """An Array with a random dtype/shape and data that may or may not match them."""
    dtype = draw(st.sampled_from([*sorted(ALLOWED_DTYPES), "complex64", "", "object"]))
    shape = draw(DIMS)
    size = math.prod(shape) if all(d < 64 for d in shape) else 0
    item = ALLOWED_DTYPES[dtype].itemsize if dtype in ALLOWED_DTYPES else 1
    exact = draw(st.booleans()) and size * item <= 4096
    data = (
        bytes(draw(st.binary(min_size=size * item, max_size=size * item)))
        if exact
        else draw(st.binary(max_size=64))
    )
    if (
        exact
        and dtype in ALLOWED_DTYPES
        and ALLOWED_DTYPES[dtype].kind == "f"
        and draw(st.booleans())
    ):
        data = struct.pack(f"<{size}f", *([math.nan] * size)) if item == 4 and size else data
    return pb.Array(name=name, dtype=dtype, shape=shape, data=data)


@st.composite
def mutated_rollouts(draw):
    msg = pb.RolloutBatch()
    msg.CopyFrom(SAMPLES["rollout"])
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["steps", "envs", "replace", "drop", "dup", "worker", "range"]))
        if op == "steps":
            msg.num_steps = draw(BIG_INTS) % 2**32
        elif op == "envs":
            msg.num_envs = draw(BIG_INTS) % 2**32
        elif op == "worker":
            msg.worker = draw(BIG_INTS) % 2**32
            msg.env_offset = draw(BIG_INTS) % 2**32
        elif op in ("replace", "drop", "dup", "range") and msg.arrays:
            i = draw(st.integers(0, len(msg.arrays) - 1))
            name = msg.arrays[i].name
            if op == "replace":
                msg.arrays[i].CopyFrom(draw(arrays(name)))
            elif op == "drop":
                del msg.arrays[i]
            elif op == "dup":
                msg.arrays.append(msg.arrays[i])
            else:  # the right dtype and shape, values out of range
                try:
                    a = unpack_array(msg.arrays[i])
                except ValueError:  # an earlier "replace" made it unreadable
                    continue
                if a.size:
                    pool = (
                        [-1, 127, 255, 10**6, np.nan, np.inf]
                        if a.dtype.kind == "f"
                        else [-1, 1, 100, 127, 255, 2**31 - 1]
                    )
                    value = np.asarray(draw(st.sampled_from(pool)))
                    with np.errstate(over="ignore"), warnings.catch_warnings():
                        warnings.simplefilter("ignore", RuntimeWarning)  # wrapping casts
                        a.flat[draw(st.integers(0, a.size - 1))] = value.astype(a.dtype)
                msg.arrays[i].CopyFrom(pack_array(name, a))
    return msg


@settings(max_examples=FAST * 2, **COMMON)
@given(mutated_rollouts())
def test_mutated_rollout_fields(msg) -> None:
    _feed("rollout", msg)


@st.composite
def mutated_policies(draw):
    msg = pb.PolicyWeights()
    msg.CopyFrom(SAMPLES["policy"])
    i = draw(st.integers(0, len(msg.tensors) - 1))
    op = draw(st.sampled_from(["replace", "drop", "dup", "rename", "version"]))
    if op == "replace":
        msg.tensors[i].CopyFrom(draw(arrays(msg.tensors[i].name)))
    elif op == "drop":
        del msg.tensors[i]
    elif op == "dup":
        msg.tensors.append(msg.tensors[i])
    elif op == "rename":
        msg.tensors[i].name = draw(st.text(max_size=12))
    else:
        msg.version = draw(BIG_INTS)
    return msg


@settings(max_examples=FAST, **COMMON)
@given(mutated_policies())
def test_mutated_policy_fields(msg) -> None:
    _feed("policy", msg)


INTS32 = st.lists(st.integers(0, 2**32 - 1), max_size=12)
SINTS32 = st.lists(st.integers(-(2**31), 2**31 - 1), max_size=12)


@st.composite
def mutated_reports(draw):
    msg = pb.InventoryReport()
    msg.CopyFrom(SAMPLES["report"])
    k = draw(st.integers(0, 5))
    a, n_items = SPEC.n_agents, len(SPEC.items)
    small = st.integers(0, 3)
    fields = {
        "env_ids": draw(st.one_of(INTS32, st.lists(st.integers(0, 8), min_size=k, max_size=k))),
        "request_ids": draw(st.lists(st.integers(0, 2**64 - 1), min_size=k, max_size=k)),
        "inventory": draw(st.one_of(
            INTS32, st.lists(st.integers(0, 2), min_size=k * n_items, max_size=k * n_items))),
        "options": draw(st.one_of(
            SINTS32, st.lists(st.integers(-2, 12), min_size=k * a, max_size=k * a))),
        "option_age": draw(st.lists(st.integers(0, 2**32 - 1), min_size=k * a, max_size=k * a)),
        "triggers": draw(st.lists(st.one_of(small, st.integers(0, 2**31 - 1)),
                                  min_size=k * a, max_size=k * a)),
    }  # fmt: skip
    for name, values in fields.items():
        if draw(st.booleans()):
            msg.ClearField(name)
            getattr(msg, name).extend(values)
    if draw(st.booleans()):
        msg.n_agents = draw(st.sampled_from([0, a, a + 1, 2**32 - 1]))
        msg.n_items = draw(st.sampled_from([0, n_items, n_items + 1, 2**32 - 1]))
    return msg


@settings(max_examples=FAST * 2, **COMMON)
@given(mutated_reports())
def test_mutated_report_fields(msg) -> None:
    _feed("report", msg)


@st.composite
def mutated_assignments(draw):
    msg = pb.OptionAssignment()
    msg.CopyFrom(SAMPLES["assignment"])
    k = draw(st.integers(0, 5))
    a = SPEC.n_agents
    fields = {
        "env_ids": draw(st.one_of(INTS32, st.lists(st.integers(0, 8), min_size=k, max_size=k))),
        "request_ids": draw(st.lists(st.integers(0, 2**64 - 1), min_size=k, max_size=k)),
        "options": draw(st.one_of(
            SINTS32, st.lists(st.integers(-3, 12), min_size=k * a, max_size=k * a))),
    }  # fmt: skip
    for name, values in fields.items():
        if draw(st.booleans()):
            msg.ClearField(name)
            getattr(msg, name).extend(values)
    if draw(st.booleans()):
        msg.n_agents = draw(st.sampled_from([0, a, a + 1, 2**32 - 1]))
    return msg


@settings(max_examples=FAST * 2, **COMMON)
@given(mutated_assignments())
def test_mutated_assignment_fields(msg) -> None:
    _feed("assignment", msg)


# ---- configs and world specs ------------------------------------------------------------------

SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=True),
    st.text(max_size=12),
)  # fmt: skip
YAML_VALUES = st.recursive(
    SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.one_of(st.text(max_size=10), st.integers()), inner, max_size=4),
    ),
    max_leaves=12,
)
CONFIG_TEXTS = [p.read_text() for p in sorted((ROOT / "configs").glob("*.yaml"))]
WORLD_TEXT = default_world_path().read_text()


def _config_keys() -> list[str]:
    """Every key a config may hold (top level and one level down), to aim the fuzz at them."""
    import dataclasses

    keys = []
    for f in dataclasses.fields(TrainConfig):
        keys.append(f.name)
        default = getattr(TrainConfig(), f.name)
        if dataclasses.is_dataclass(default):
            keys += [f"{f.name}.{g.name}" for g in dataclasses.fields(default)]
    return keys


CONFIG_KEYS = _config_keys()


@st.composite
def mutated_yaml(draw, texts: list[str]):
    """A real file with some lines dropped, duplicated, cut, or values replaced."""
    lines = draw(st.sampled_from(texts)).splitlines()
    for _ in range(draw(st.integers(1, 4))):
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["drop", "dup", "cut", "value", "indent", "junk"]))
        if op == "drop":
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "cut":
            lines[i] = lines[i][: draw(st.integers(0, len(lines[i])))]
        elif op == "value" and ":" in lines[i]:
            head = lines[i].split(":", 1)[0]
            value = yaml.safe_dump(draw(YAML_VALUES), default_flow_style=True).strip()
            lines[i] = f"{head}: {value.removesuffix('...').strip()}"
        elif op == "indent":
            lines[i] = " " * draw(st.integers(1, 5)) + lines[i]
        else:
            lines.insert(i, draw(st.text(max_size=20)))
    return "\n".join(lines) + "\n"


@st.composite
def config_documents(draw):
    """A mapping of real config keys (dotted ones nested) to random values."""
    doc: dict = {}
    for key in draw(st.lists(st.sampled_from(CONFIG_KEYS), max_size=5)):
        value = draw(YAML_VALUES)
        head, _, tail = key.partition(".")
        if tail:
            sub = doc.setdefault(head, {})
            if isinstance(sub, dict):
                sub[tail] = value
        else:
            doc[head] = value
    return yaml.safe_dump(doc)


def _expect_config_error(kind: str, parse, text: str) -> None:
    FUZZ_COUNTS[kind] += 1
    try:
        parse(text, "fuzz.yaml")
    except ConfigError as exc:
        message = str(exc)
    else:
        return
    assert message.startswith("fuzz.yaml"), message  # the error names the file


CONFIG_INPUTS = st.one_of(
    mutated_yaml(CONFIG_TEXTS),
    config_documents(),
    YAML_VALUES.map(yaml.safe_dump),
    st.text(max_size=80),
)


@settings(max_examples=FAST * 3, **COMMON)
@given(CONFIG_INPUTS)
def test_config_loading_raises_only_config_error(text) -> None:
    _expect_config_error("config", config_from_text, text)


WORLD_INPUTS = st.one_of(mutated_yaml([WORLD_TEXT]), YAML_VALUES.map(yaml.safe_dump))


@settings(max_examples=FAST * 2, **COMMON)
@given(WORLD_INPUTS)
def test_world_spec_loading_raises_only_config_error(text) -> None:
    _expect_config_error("world", parse_world_text, text)


# ---- long runs -----------------------------------------------------------------------------------


@pytest.mark.slow
@settings(max_examples=SLOW, **COMMON)
@given(st.one_of(mutated_bytes(), st.tuples(KINDS, st.binary(max_size=2048))))
def test_slow_protobuf_bytes(case) -> None:
    _feed_bytes(*case)


@pytest.mark.slow
@settings(max_examples=SLOW, **COMMON)
@given(st.one_of(
    mutated_rollouts().map(lambda m: ("rollout", m)),
    mutated_policies().map(lambda m: ("policy", m)),
    mutated_reports().map(lambda m: ("report", m)),
    mutated_assignments().map(lambda m: ("assignment", m)),
))  # fmt: skip
def test_slow_protobuf_fields(case) -> None:
    _feed(*case)


@pytest.mark.slow
@settings(max_examples=SLOW, **COMMON)
@given(CONFIG_INPUTS)
def test_slow_configs(text) -> None:
    _expect_config_error("config", config_from_text, text)


@pytest.mark.slow
@settings(max_examples=SLOW, **COMMON)
@given(WORLD_INPUTS)
def test_slow_worlds(text) -> None:
    _expect_config_error("world", parse_world_text, text)
