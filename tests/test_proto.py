"""Round trips and consistency checks of the wire schemas (dagcraft.proto)."""

from __future__ import annotations

import hashlib
import pickle
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from google.protobuf.message import Message

from dagcraft.contracts import Source, Trigger
from dagcraft.proto import (
    ALLOWED_DTYPES,
    MESSAGE_TYPES,
    file_descriptor_set,
    pack_array,
    pb,
    unpack_array,
)

ROOT = Path(__file__).resolve().parent.parent
PROTO_PATH = ROOT / "proto" / "dagcraft" / "v1" / "dagcraft.proto"
RNG = np.random.default_rng(0)

YAML = "name: bridge_v1\nwidth: 12\nheight: 9\nagents: 2\n"


def header(seq: int = 5) -> pb.Header:
    return pb.Header(
        run_id="run-20250101-abc", sender="sim/3", seq=seq, stamp_ns=1_735_689_600_123_456_789
    )


def episode(
    env_id: int = 17, *, terminated: bool = True, truncated: bool = True
) -> pb.EpisodeSummary:
    return pb.EpisodeSummary(
        header=header(9),
        worker=3,
        env_id=env_id,
        episode_return=12.5,
        length=400 if truncated else 231,
        subtasks_reached=["collect_wood", "make_plank", "build_bridge"],
        terminated=terminated,
        truncated=truncated,
        game_over=terminated,
        goal=1,
    )


def sample_messages() -> dict[str, Message]:
    """One message of every type, every field set to a realistic non-default value.

    Floats are exactly representable in float32 so equality survives the round trip.
    """
    n_envs, n_agents, n_items = 4, 2, 5
    return {
        "dagcraft.v1.Header": header(),
        "dagcraft.v1.Array": pack_array("obs", RNG.random((3, 4), dtype=np.float32)),
        "dagcraft.v1.SubtaskSpec": pb.SubtaskSpec(
            name="build_bridge",
            option="build",
            target="river",
            requires=["make_plank", "collect_stone"],
            produces=["bridge", "bridge"],
            reward=2.5,
            agents_required=2,
        ),
        "dagcraft.v1.ZoneSpec": pb.ZoneSpec(name="river", display="River", x=5, y=1, w=2, h=8),
        "dagcraft.v1.WorldSpec": pb.WorldSpec(
            header=header(),
            name="bridge_v1",
            source_yaml=YAML,
            sha256=hashlib.sha256(YAML.encode()).hexdigest(),
            width=12,
            height=9,
            n_agents=n_agents,
            items=["wood", "stone", "plank", "bridge", "gold"],
            options=["collect_wood", "collect_stone", "craft_plank", "build", "fetch_gold"],
            subtasks=[
                pb.SubtaskSpec(
                    name="collect_wood",
                    option="collect_wood",
                    target="wood",
                    produces=["wood"],
                    reward=0.25,
                    agents_required=1,
                ),
                pb.SubtaskSpec(
                    name="make_plank",
                    option="craft_plank",
                    target="plank",
                    requires=["collect_wood"],
                    produces=["plank"],
                    reward=0.5,
                    agents_required=1,
                ),
            ],
            zones=[
                pb.ZoneSpec(name="river", display="River", x=5, y=1, w=2, h=8),
                pb.ZoneSpec(name="forest", display="Forest", x=1, y=2, w=3, h=4),
            ],
            display_names={"wood": "Wood", "collect_wood": "Chop wood"},
            episode_length=400,
        ),
        "dagcraft.v1.InventoryReport": pb.InventoryReport(
            header=header(),
            env_step=1_234_567,
            policy_version=42,
            worker=3,
            n_agents=n_agents,
            n_items=n_items,
            env_ids=[384, 385, 386, 387],
            request_ids=[(3 << 48) | k for k in range(1, n_envs + 1)],
            inventory=RNG.integers(0, 6, n_envs * n_items).tolist(),
            options=[-1, -1, 0, 3, 2, 2, 4, 1],
            option_age=[0, 0, 12, 3, 40, 40, 7, 1],
            triggers=[
                pb.TRIGGER_RESET,
                pb.TRIGGER_RESET,
                pb.TRIGGER_UNSPECIFIED,
                pb.TRIGGER_SUCCESS,
                pb.TRIGGER_STALE,
                pb.TRIGGER_STALE,
                pb.TRIGGER_UNSPECIFIED,
                pb.TRIGGER_UNSPECIFIED,
            ],
            stale_steps=40,
        ),
        "dagcraft.v1.OptionAssignment": pb.OptionAssignment(
            header=header(),
            request_ids=[(3 << 48) | 1, (3 << 48) | 2, (3 << 48) | 3],
            env_ids=[384, 385, 386],
            n_agents=n_agents,
            options=[0, 1, -1, 2, 3, 3],
            sources=[pb.SOURCE_LLM, pb.SOURCE_CACHE, pb.SOURCE_FALLBACK],
            reasoning="Env 384 has no wood: agent 0 chops wood, agent 1 mines stone.",
            latency_s=0.8125,
        ),
        "dagcraft.v1.WeightVector": pb.WeightVector(
            header=header(),
            intervention_id=3,
            update=120,
            subtasks=["wood", "workbench", "bridge"],
            raw_logits=[0.5, 1.0, 2.0],
            softmax_weights=[0.375, 0.75, 1.875],
            ema_weights=[0.75, 0.75, 1.5],
            reasoning="Bridge completion stalls; upweight the bridge.",
            trigger="plateau",
            rolled_back=True,
            budget_k=3,
            shaping_lambda=0.5,
        ),
        "dagcraft.v1.TrainingStats": pb.TrainingStats(
            header=header(),
            update=120,
            env_steps=3_932_160,
            policy_version=121,
            subtasks=["collect_wood", "make_plank"],
            completion_rates=[0.875, 0.5],
            goal_success_rate=0.125,
            td_error_mean=[0.03125, -0.0625],
            td_error_var=[0.25, 0.5],
            approx_kl_max=0.0234375,
            approx_kl_mean=0.0078125,
            early_stop=True,
            kl_early_stops_total=7,
            policy_loss=-0.015625,
            value_loss=0.375,
            entropy=1.25,
            explained_variance=0.75,
            clipfrac=0.1875,
            env_steps_per_s=25_431.5,
            update_seconds=1.75,
            wall_s=3600.25,
            episodes=96,
            mean_episode_return=7.75,
            policy_lag=1.5,
            mean_env_reward=0.0625,
            commander_queries=812,
            staleness_resets=37,
            rollout_seconds=0.5,
        ),
        "dagcraft.v1.PolicyWeights": pb.PolicyWeights(
            header=header(),
            version=121,
            tensors=[
                pack_array("actor.0.weight", RNG.random((8, 6), dtype=np.float32)),
                pack_array("actor.0.bias", np.zeros(8, dtype=np.float32)),
                pack_array("step", np.asarray(121, dtype=np.int64)),
            ],
            format="torch state_dict; model=MAPPO-v1",
            incarnation=(1 << 62) + 12345,
            waiting_for=[0, 3],
        ),
        "dagcraft.v1.RolloutBatch": pb.RolloutBatch(
            header=header(),
            worker=3,
            policy_version=120,
            num_envs=4,
            num_steps=8,
            env_offset=384,
            arrays=[
                pack_array("states", RNG.random((8, 4, 2, 10), dtype=np.float32)),
                pack_array("actions", RNG.integers(0, 6, (8, 4, 2)).astype(np.int8)),
                pack_array("rewards", RNG.random((8, 4), dtype=np.float32)),
                pack_array("dones", RNG.random((8, 4)) < 0.1),
                pack_array("masks", RNG.random((8, 4, 2, 6)) < 0.9),
                pack_array("options", RNG.integers(-1, 5, (8, 4, 2)).astype(np.int8)),
            ],
            episodes=[episode(384, truncated=False), episode(386, terminated=False)],
            commander_queries=96,
            staleness_resets=11,
            collect_seconds=0.375,
        ),
        "dagcraft.v1.EpisodeSummary": episode(),
        "dagcraft.v1.Frame": pb.Frame(
            header=header(),
            env_id=17,
            step=88,
            agent_x=[3, 7],
            agent_y=[4, 1],
            agent_hp=[10, 0],
            enemy_x=[9, 11, 2],
            enemy_y=[8, 0, 5],
            enemy_hp=[3, 0, 5],
            enemy_alive=[True, False, True],
            inventory=[2, 0, 1, 0, 3],
            options=[3, -1],
            reward=-0.25,
            done=True,
            crossing_open=True,
        ),
        "dagcraft.v1.Heartbeat": pb.Heartbeat(
            header=header(),
            service="commander",
            pid=48_213,
            uptime_s=5_025.5,
            state=pb.Heartbeat.STATE_DEGRADED,
            queue_depth=17,
            policy_version=121,
            counters={"pub/dagcraft.v1.OptionAssignment": 10_233, "dropped": 4},
            detail="LLM backend timed out 3 times; using fallback",
        ),
        "dagcraft.v1.CommanderQueryLog": pb.CommanderQueryLog(
            header=header(),
            request_id=(3 << 48) | 2,
            kind=pb.CommanderQueryLog.KIND_REPAIR,
            backend="vllm",
            model="Qwen/Qwen2.5-7B-Instruct",
            prompt="You command 2 agents. Inventory: wood=0 ...",
            raw_reply='{"assign": [0, 1]}',
            parsed_json='{"assign":[0,1]}',
            latency_s=1.375,
            cache_hit=True,
            error="first reply was not JSON",
            attempt=2,
            n_envs_served=32,
            fallback=True,
            reasoning="pickaxe needs wood and stone",
            repaired=True,
            n_states=3,
            raw_reply_bytes=b'{"assign": [0, 1], "why": "\xed\xb3\xbf"}',  # a lone U+DCFF
        ),
        "dagcraft.v1.Control": pb.Control(
            header=header(),
            command=pb.Control.COMMAND_ALIAS,
            token="s3cret-token",
            aliases={"build_bridge": "Span the river", "wood": "Timber"},
            at_update=130,
            reason="operator renamed subtasks for the demo",
            target="commander",
        ),
    }


SAMPLES = sample_messages()


def _unset_fields(msg: Message, prefix: str = "") -> list[str]:
    """Names of fields (recursively) left at their default value."""
    missing = []
    for field in msg.DESCRIPTOR.fields:
        name = prefix + field.name
        value = getattr(msg, field.name)
        if field.is_repeated:
            if len(value) == 0:
                missing.append(name)
            elif field.message_type is not None and not field.message_type.GetOptions().map_entry:
                # A nested field counts as unset only when no item of the list sets it.
                per_item = [set(_unset_fields(item, name + ".")) for item in value]
                missing += sorted(set.intersection(*per_item))
        elif field.message_type is not None:
            if not msg.HasField(field.name):
                missing.append(name)
            else:
                missing += _unset_fields(value, name + ".")
        elif value == field.default_value:
            missing.append(name)
    return missing


def test_samples_cover_every_message_type() -> None:
    assert set(SAMPLES) == set(MESSAGE_TYPES)


@pytest.mark.parametrize("full_name", sorted(SAMPLES))
def test_round_trip(full_name: str) -> None:
    msg = SAMPLES[full_name]
    assert msg.DESCRIPTOR.full_name == full_name
    assert _unset_fields(msg) == [], "sample leaves fields at their default"
    cls = MESSAGE_TYPES[full_name]
    blob = msg.SerializeToString()
    back = cls.FromString(blob)
    assert back == msg
    assert back.SerializeToString(deterministic=True) == msg.SerializeToString(deterministic=True)
    # Pickling works too (the generated classes name their real module).
    assert pickle.loads(pickle.dumps(msg)) == msg


def test_header_is_field_one_of_every_enveloped_message() -> None:
    building_blocks = {"dagcraft.v1.Header", "dagcraft.v1.Array", "dagcraft.v1.SubtaskSpec"}
    building_blocks |= {"dagcraft.v1.ZoneSpec"}
    for full_name, cls in MESSAGE_TYPES.items():
        if full_name in building_blocks:
            continue
        field = cls.DESCRIPTOR.fields_by_number[1]
        assert field.name == "header", full_name
        assert field.message_type.full_name == "dagcraft.v1.Header", full_name


def test_per_env_arrays_are_packed() -> None:
    report = SAMPLES["dagcraft.v1.InventoryReport"]
    for name in ("env_ids", "request_ids", "inventory", "options", "option_age", "triggers"):
        field = report.DESCRIPTOR.fields_by_name[name]
        assert field.is_packed, name
    # 1024 envs x 2 agents of triggers cost ~1 byte each on the wire, plus the tag and length.
    big = pb.InventoryReport(triggers=[pb.TRIGGER_STALE] * 2048, options=[-1] * 2048)
    assert len(big.SerializeToString()) < 2 * 2048 + 16


def test_optional_fields_track_presence() -> None:
    assert not pb.InventoryReport().HasField("stale_steps")
    assert pb.InventoryReport(stale_steps=0).HasField("stale_steps")
    assert not pb.Control().HasField("at_update")


# --- arrays -------------------------------------------------------------------------------


def _example(dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    if dtype.kind == "b":
        return RNG.random(shape) < 0.5
    if dtype.kind == "f":
        return (RNG.standard_normal(shape) * 100).astype(dtype)
    info = np.iinfo(dtype)
    return RNG.integers(info.min, info.max, shape, dtype=dtype, endpoint=True)


@pytest.mark.parametrize("dtype_name", sorted(ALLOWED_DTYPES))
@pytest.mark.parametrize("shape", [(), (0,), (3, 0, 2), (7,), (2, 3, 4)])
def test_pack_unpack(dtype_name: str, shape: tuple[int, ...]) -> None:
    a = _example(np.dtype(dtype_name), shape)
    msg = pack_array("t", a)
    assert msg.name == "t"
    assert msg.dtype == dtype_name
    assert list(msg.shape) == list(shape)
    assert len(msg.data) == a.size * a.itemsize
    back = unpack_array(pb.Array.FromString(msg.SerializeToString()))
    assert back.dtype == a.dtype
    assert back.shape == a.shape
    np.testing.assert_array_equal(back, a)
    assert back.flags.writeable


def test_pack_handles_layout_and_byte_order() -> None:
    a = np.arange(24, dtype=np.float32).reshape(4, 6)
    np.testing.assert_array_equal(unpack_array(pack_array("t", a.T)), a.T)  # Fortran order
    np.testing.assert_array_equal(unpack_array(pack_array("s", a[::2, 1::3])), a[::2, 1::3])
    big = a.astype(">f4")
    msg = pack_array("be", big)
    assert msg.dtype == "float32"
    assert msg.data == a.astype("<f4").tobytes()
    np.testing.assert_array_equal(unpack_array(msg), a)


def test_data_is_little_endian_c_order() -> None:
    msg = pack_array("x", np.array([[1, 2], [3, 4]], dtype=np.uint16))
    assert msg.data == bytes([1, 0, 2, 0, 3, 0, 4, 0])


def test_unpack_without_copy_is_read_only_view() -> None:
    a = np.arange(6, dtype=np.int32)
    view = unpack_array(pack_array("v", a), copy=False)
    np.testing.assert_array_equal(view, a)
    assert not view.flags.writeable


@pytest.mark.parametrize("bad", [np.array(["a", "b"]), np.array([1 + 2j]), np.array([None])])
def test_pack_rejects_unsupported_dtype(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="not supported"):
        pack_array("bad", bad)


@pytest.mark.parametrize("dtype", ["complex64", "object", "float128", "<f4", "", "Float32"])
def test_unpack_rejects_wrong_dtype(dtype: str) -> None:
    msg = pb.Array(name="w", dtype=dtype, shape=[2], data=bytes(8))
    with pytest.raises(ValueError, match="not supported"):
        unpack_array(msg)


def test_unpack_rejects_truncated_data() -> None:
    msg = pack_array("w", np.ones((4, 4), dtype=np.float32))
    truncated = pb.Array(name=msg.name, dtype=msg.dtype, shape=msg.shape, data=msg.data[:-1])
    with pytest.raises(ValueError, match="63 bytes but shape \\[4, 4\\] of float32 needs 64"):
        unpack_array(truncated)
    too_long = pb.Array(name="w", dtype="float32", shape=[4, 4], data=msg.data + b"\0")
    with pytest.raises(ValueError, match="needs 64"):
        unpack_array(too_long)


def test_unpack_rejects_bad_shapes_and_bool_bytes() -> None:
    with pytest.raises(ValueError, match="negative dimension"):
        unpack_array(pb.Array(dtype="uint8", shape=[-1, 4], data=b""))
    huge = pb.Array(dtype="float64", shape=[2**40, 2**40], data=b"\0" * 8)
    with pytest.raises(ValueError, match="needs"):
        unpack_array(huge)
    with pytest.raises(ValueError, match="bool data"):
        unpack_array(pb.Array(dtype="bool", shape=[3], data=bytes([0, 1, 2])))


# --- descriptors ----------------------------------------------------------------------------


def test_message_types_cover_the_file() -> None:
    names = {d.full_name for d in pb.DESCRIPTOR.message_types_by_name.values()}
    assert set(MESSAGE_TYPES) == names
    for full_name, cls in MESSAGE_TYPES.items():
        assert cls.DESCRIPTOR.full_name == full_name
    # Nested types are only map entries (and nested enums are checked separately).
    for desc in pb.DESCRIPTOR.message_types_by_name.values():
        for nested in desc.nested_types:
            assert nested.GetOptions().map_entry, nested.full_name
    assert len(MESSAGE_TYPES) == 16


def test_file_descriptor_set_parses_back() -> None:
    fds = descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set())
    assert [f.name for f in fds.file] == ["dagcraft/v1/dagcraft.proto"]
    (fd,) = fds.file
    assert fd.package == "dagcraft.v1"
    assert fd.syntax == "proto3"
    assert {f"dagcraft.v1.{m.name}" for m in fd.message_type} == set(MESSAGE_TYPES)
    assert {e.name for e in fd.enum_type} == {"Trigger", "Source"}
    # It builds a working pool on its own (what an MCAP reader does).
    from google.protobuf import descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("dagcraft.v1.Frame"))
    frame = SAMPLES["dagcraft.v1.Frame"]
    assert cls.FromString(frame.SerializeToString()).SerializeToString() == (
        frame.SerializeToString()
    )


# --- the .proto text ------------------------------------------------------------------------

FIELD_RE = re.compile(
    r"^\s*(?:(?:optional|repeated)\s+)?(?:map\s*<[^>]+>|[A-Za-z_][\w.]*)\s+\w+\s*=\s*\d+\s*"
    r"(?:\[[^\]]*\])?\s*;"
)
ENUM_VALUE_RE = re.compile(r"^\s*[A-Z][A-Z0-9_]*\s*=\s*-?\d+\s*(?:\[[^\]]*\])?\s*;")
BLOCK_RE = re.compile(r"^\s*(message|enum)\s+(\w+)\s*\{")


def _is_documented(lines: list[str], i: int) -> bool:
    if "//" in lines[i]:
        return True
    j = i - 1
    while j >= 0 and not lines[j].strip():
        j -= 1
    return j >= 0 and lines[j].strip().startswith("//")


def test_every_message_field_and_enum_value_has_a_comment() -> None:
    lines = PROTO_PATH.read_text(encoding="utf-8").splitlines()
    n_fields = n_blocks = 0
    undocumented = []
    for i, line in enumerate(lines):
        if line.strip().startswith("//"):
            continue
        if FIELD_RE.match(line) or ENUM_VALUE_RE.match(line):
            n_fields += 1
        elif BLOCK_RE.match(line):
            n_blocks += 1
        else:
            continue
        if not _is_documented(lines, i):
            undocumented.append(f"{i + 1}: {line.strip()}")
    assert undocumented == []
    # The regexes really saw the file: every field and enum value of the descriptor.
    fd = descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set()).file[0]

    def count(msgs: list[descriptor_pb2.DescriptorProto]) -> tuple[int, int]:
        fields = blocks = 0
        for m in msgs:
            if m.options.map_entry:
                continue
            blocks += 1 + len(m.enum_type)
            fields += len(m.field) + sum(len(e.value) for e in m.enum_type)
            f, b = count(list(m.nested_type))
            fields, blocks = fields + f, blocks + b
        return fields, blocks

    fields, blocks = count(list(fd.message_type))
    fields += sum(len(e.value) for e in fd.enum_type)
    blocks += len(fd.enum_type)
    assert (n_fields, n_blocks) == (fields, blocks)


def test_generated_code_is_up_to_date() -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "gen_proto.py"), "--check"],
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize(
    ("py_enum", "pb_enum", "prefix"),
    [(Trigger, pb.Trigger, "TRIGGER_"), (Source, pb.Source, "SOURCE_")],
)
def test_contract_enums_are_the_schemas_enums(py_enum, pb_enum, prefix):
    """The cores' one Python definition of each enum names the schema's values, value for value
    (the schema's zero value is spelled UNSPECIFIED; Trigger calls it NONE)."""
    schema = {v.name.removeprefix(prefix): v.number for v in pb_enum.DESCRIPTOR.values}
    ours = {m.name: m.value for m in py_enum}
    if "NONE" in ours:
        ours["UNSPECIFIED"] = ours.pop("NONE")
    assert ours == schema
