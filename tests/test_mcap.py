"""MCAP recording of bus messages (dagcraft.services.monitor.recorder)."""

from __future__ import annotations

import inspect
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2
from google.protobuf.message import Message
from mcap.reader import make_reader
from mcap.records import Channel, DataEnd, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from dagcraft.proto import MESSAGE_TYPES, PROTO_FILE, pack_array, pb
from dagcraft.services.monitor.recorder import (
    McapRecorder,
    RecordedMessage,
    SegmentedRecorder,
    decode,
    info,
    key_matches,
    read_messages,
    recover,
)

ROOT = Path(__file__).resolve().parent.parent
RUN = "run-1"
T0 = 1_735_689_600_000_000_000


def _header(seq: int, sender: str = "sim/0") -> pb.Header:
    return pb.Header(run_id=RUN, sender=sender, seq=seq, stamp_ns=T0 + seq)


def _frame(i: int, worker: int = 0) -> pb.Frame:
    return pb.Frame(
        header=_header(i, f"sim/{worker}"),
        env_id=worker * 16 + i % 16,
        step=i,
        agent_x=[i % 12, (i + 3) % 12],
        agent_y=[i % 9, 4],
        agent_hp=[10, 9],
        inventory=[i % 5, 0, 2],
        options=[-1, 2],
        reward=0.5 * (i % 3),
        done=i % 7 == 6,
    )


def _bus_messages() -> list[tuple[str, str, Message]]:
    """(key, type, message) of a small run: several types, several keys per type."""
    rng = np.random.default_rng(0)
    world = pb.WorldSpec(
        header=_header(0, "sim/0"),
        name="bridge_v1",
        source_yaml="name: bridge_v1\n",
        width=12,
        height=9,
        n_agents=2,
        items=["wood", "stone", "gold"],
        options=["collect", "build"],
        subtasks=[pb.SubtaskSpec(name="collect_wood", option="collect", target="wood")],
        display_names={"wood": "Wood"},
        episode_length=200,
    )
    out: list[tuple[str, str, Message]] = [
        (f"dagcraft/{RUN}/world", "dagcraft.v1.WorldSpec", world)
    ]
    for i in range(12):
        w = i % 2
        out.append((f"dagcraft/{RUN}/sim/{w}/frame", "dagcraft.v1.Frame", _frame(i, w)))
        if i % 3 == 0:
            batch = pb.RolloutBatch(
                header=_header(100 + i, f"sim/{w}"),
                worker=w,
                policy_version=i,
                num_envs=4,
                num_steps=2,
                arrays=[
                    pack_array("rewards", rng.standard_normal((2, 4)).astype(np.float32)),
                    pack_array("dones", np.zeros((2, 4), dtype=bool)),
                ],
                episodes=[pb.EpisodeSummary(worker=w, env_id=3, episode_return=1.5, length=40)],
            )
            out.append((f"dagcraft/{RUN}/sim/{w}/rollout", "dagcraft.v1.RolloutBatch", batch))
        if i % 4 == 1:
            stats = pb.TrainingStats(
                header=_header(200 + i, "learner/0"),
                update=i,
                subtasks=["collect_wood"],
                completion_rates=[0.25],
                env_steps_per_s=1234.5,
            )
            out.append((f"dagcraft/{RUN}/learner/stats", "dagcraft.v1.TrainingStats", stats))
        if i % 5 == 2:
            for svc in ("sim", "learner"):
                hb = pb.Heartbeat(
                    header=_header(300 + i, f"{svc}/0"),
                    service=svc,
                    pid=1000 + i,
                    state=pb.Heartbeat.STATE_RUNNING,
                    counters={"pub/dagcraft.v1.Frame": i},
                )
                out.append((f"dagcraft/{RUN}/{svc}/heartbeat", "dagcraft.v1.Heartbeat", hb))
    out.append(
        (
            f"dagcraft/{RUN}/control",
            "dagcraft.v1.Control",
            pb.Control(header=_header(400), command=pb.Control.COMMAND_PAUSE, reason="test"),
        )
    )
    return out


def _record(path: Path, msgs: list[tuple[str, str, Message]], **kwargs) -> None:
    with McapRecorder(path, **kwargs) as rec:
        for i, (key, typ, msg) in enumerate(msgs):
            rec.write(key, typ, msg.SerializeToString(), log_time_ns=T0 + 1000 * i)


@pytest.fixture
def recorded(tmp_path: Path) -> tuple[Path, list[tuple[str, str, Message]]]:
    msgs = _bus_messages()
    path = tmp_path / "run.mcap"
    _record(path, msgs, metadata={"run_id": RUN})
    return path, msgs


# --------------------------------------------------------------------------------------------
# round trip and file layout


def test_round_trip_is_exact(recorded) -> None:
    path, msgs = recorded
    got = list(read_messages(path))
    assert [(r.key, r.message_type, r.payload) for r in got] == [
        (k, t, m.SerializeToString()) for k, t, m in msgs
    ]
    assert [r.log_time_ns for r in got] == [T0 + 1000 * i for i in range(len(msgs))]
    assert all(r.publish_time_ns == r.log_time_ns for r in got)
    for r, (_, _, m) in zip(got, msgs, strict=True):
        back = decode(r)
        assert type(back) is type(m) and back == m
    # sequence = index of the message on its channel
    seqs: dict[str, int] = {}
    for r in got:
        assert r.sequence == seqs.get(r.key, 0)
        seqs[r.key] = r.sequence + 1


def test_read_is_in_log_time_order(tmp_path: Path) -> None:
    path = tmp_path / "order.mcap"
    times = [50, 10, 30, 10, 20, 40]
    with McapRecorder(path, chunk_size=64) as rec:  # tiny chunks: order spans chunks
        for i, t in enumerate(times):
            rec.write(f"k/{i % 2}", "dagcraft.v1.Frame", _frame(i).SerializeToString(), t, t + 1)
    got = list(read_messages(path))
    assert [r.log_time_ns for r in got] == sorted(times)
    assert [decode(r).step for r in got] == [1, 3, 4, 2, 5, 0]  # ties keep write order
    assert [r.publish_time_ns for r in got] == [t + 1 for t in sorted(times)]


def test_schemas_once_per_type_channels_once_per_key(recorded) -> None:
    path, msgs = recorded
    types = {t for _, t, _ in msgs}
    keys = {k: t for k, t, _ in msgs}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert sorted(s.name for s in summary.schemas.values()) == sorted(types)
    assert sorted(c.topic for c in summary.channels.values()) == sorted(keys)
    for c in summary.channels.values():
        assert c.message_encoding == "protobuf"
        assert summary.schemas[c.schema_id].name == keys[c.topic]
    # the data section (before the summary repeats them) holds each record exactly once
    schemas = channels = 0
    with open(path, "rb") as f:
        for record in StreamReader(f).records:
            if isinstance(record, DataEnd):
                break
            schemas += isinstance(record, Schema)
            channels += isinstance(record, Channel)
    assert (schemas, channels) == (len(types), len(keys))


def test_schema_is_the_file_descriptor_set(recorded) -> None:
    path, _ = recorded
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    for schema in summary.schemas.values():
        assert schema.encoding == "protobuf"
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        names = [fd.name for fd in fds.file]
        assert "dagcraft/v1/dagcraft.proto" in names and PROTO_FILE in names
        fd = next(fd for fd in fds.file if fd.name == PROTO_FILE)
        assert schema.name.removeprefix(fd.package + ".") in {m.name for m in fd.message_type}


def test_foxglove_style_decoding(recorded) -> None:
    """mcap_protobuf decodes from the file's own schema, without the generated module."""
    path, msgs = recorded
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = list(reader.iter_decoded_messages())
    assert len(decoded) == len(msgs)
    for (schema, channel, message, obj), (key, typ, msg) in zip(decoded, msgs, strict=True):
        assert (channel.topic, schema.name, obj.DESCRIPTOR.full_name) == (key, typ, typ)
        assert obj.SerializeToString(deterministic=True) == msg.SerializeToString(
            deterministic=True
        )
        assert message.data == msg.SerializeToString()
    frames = [obj for _, c, _, obj in decoded if c.topic.endswith("/frame")]
    assert [f.step for f in frames] == list(range(12))


def test_zstd_is_smaller_for_repetitive_messages(tmp_path: Path) -> None:
    msgs = [(f"dagcraft/{RUN}/sim/0/frame", "dagcraft.v1.Frame", _frame(i)) for i in range(2000)]
    _record(tmp_path / "z.mcap", msgs, compression="zstd")
    _record(tmp_path / "n.mcap", msgs, compression="none")
    z, n = info(tmp_path / "z.mcap"), info(tmp_path / "n.mcap")
    assert (z["compression"], n["compression"]) == ("zstd", "none")
    assert z["file_size"] * 2 < n["file_size"]
    assert [r.payload for r in read_messages(tmp_path / "z.mcap")] == [
        m.SerializeToString() for _, _, m in msgs
    ]


def test_info_counts(recorded) -> None:
    path, msgs = recorded
    i = info(path)
    counts: dict[str, int] = {}
    for k, _, _ in msgs:
        counts[k] = counts.get(k, 0) + 1
    assert i["indexed"] is True and i["truncated"] is False
    assert i["messages"] == len(msgs)
    assert {t["key"]: t["count"] for t in i["topics"]} == counts
    assert {t["key"]: t["message_type"] for t in i["topics"]} == {k: t for k, t, _ in msgs}
    assert (i["start_ns"], i["end_ns"]) == (T0, T0 + 1000 * (len(msgs) - 1))
    assert i["duration_s"] == pytest.approx(1000 * (len(msgs) - 1) / 1e9)
    assert i["file_size"] == path.stat().st_size
    assert i["compression"] == "zstd"
    assert i["schemas"] == len({t for _, t, _ in msgs})
    assert i["metadata"] == {"run_id": RUN}


def test_recorder_counters(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    rec = McapRecorder(path)
    for i in range(5):
        rec.write("k/a" if i < 3 else "k/b", "dagcraft.v1.Frame", _frame(i).SerializeToString())
    assert rec.messages == 5 and rec.counts == {"k/a": 3, "k/b": 2}
    rec.close()
    rec.close()  # idempotent
    assert rec.closed and rec.bytes_written == path.stat().st_size
    with pytest.raises(RuntimeError, match="closed"):
        rec.write("k/a", "dagcraft.v1.Frame", b"")


# --------------------------------------------------------------------------------------------
# topics, validation, segments


def test_key_matches() -> None:
    assert key_matches("a/b/c", "a/b/c")
    assert key_matches("a/*/c", "a/b/c") and not key_matches("a/*/c", "a/b/x/c")
    assert key_matches("a/**", "a/b/c") and key_matches("a/**", "a")
    assert key_matches("a/**/c", "a/c") and key_matches("a/**/c", "a/b/x/c")
    assert not key_matches("a/*", "a") and not key_matches("a/b", "a/b/c")
    assert key_matches("**", "x/y")


def test_topic_filter_with_wildcards(recorded) -> None:
    path, msgs = recorded

    def keys_of(topics: list[str] | None) -> list[str]:
        return [r.key for r in read_messages(path, topics)]

    frames = [k for k, _, _ in msgs if k.endswith("/frame")]
    assert keys_of([f"dagcraft/{RUN}/sim/*/frame"]) == frames
    assert keys_of([f"dagcraft/{RUN}/sim/1/frame"]) == [k for k in frames if "/sim/1/" in k]
    assert keys_of([f"dagcraft/{RUN}/sim/**"]) == [k for k, _, _ in msgs if "/sim/" in k]
    assert keys_of([f"dagcraft/{RUN}/*/heartbeat", f"dagcraft/{RUN}/control"]) == [
        k for k, _, _ in msgs if k.endswith(("/heartbeat", "/control"))
    ]
    assert keys_of([f"dagcraft/{RUN}/**"]) == [k for k, _, _ in msgs]
    assert keys_of(["dagcraft/other/**"]) == []
    assert keys_of(None) == [k for k, _, _ in msgs]


def test_unknown_type_and_type_mismatch_rejected(tmp_path: Path) -> None:
    with McapRecorder(tmp_path / "u.mcap") as rec:
        with pytest.raises(ValueError, match="unknown message type"):
            rec.write("k/a", "dagcraft.v1.Nope", b"")
        with pytest.raises(ValueError, match="unknown message type"):
            rec.write("k/a", "Frame", b"")
        rec.write("k/a", "dagcraft.v1.Frame", b"")
        with pytest.raises(ValueError, match=r"recorded as dagcraft\.v1\.Frame"):
            rec.write("k/a", "dagcraft.v1.Heartbeat", b"")
        assert rec.messages == 1
    assert [r.message_type for r in read_messages(tmp_path / "u.mcap")] == ["dagcraft.v1.Frame"]
    with pytest.raises(ValueError, match="unknown message type"):
        decode(RecordedMessage("k", "x.Y", b"", 0, 0, 0))
    with pytest.raises(ValueError, match="compression"):
        McapRecorder(tmp_path / "v.mcap", compression="brotli")


def test_control_token_is_blanked(tmp_path: Path) -> None:
    path = tmp_path / "ctl.mcap"
    ctl = pb.Control(command=pb.Control.COMMAND_STOP, token="s3cret", reason="done")
    with McapRecorder(path) as rec:
        rec.write(f"dagcraft/{RUN}/control", "dagcraft.v1.Control", ctl.SerializeToString())
    (got,) = read_messages(path)
    back = decode(got)
    assert back.token == "" and back.command == pb.Control.COMMAND_STOP and back.reason == "done"
    assert b"s3cret" not in path.read_bytes()


def test_existing_file_is_not_overwritten(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "x.mcap"
    McapRecorder(path).close()
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        McapRecorder(path)
    assert path.read_bytes() == before


def test_segments_rotate_at_max_bytes(tmp_path: Path) -> None:
    """A segment that reaches ``max_bytes`` is closed (indexed, readable) and the next one
    opened by the same write: every message is recorded exactly once, in order, and no segment
    outgrows the bound by more than the chunk that crossed it."""
    chunk, bound = 16 << 10, 64 << 10
    seg = SegmentedRecorder(tmp_path, RUN, max_bytes=bound, chunk_size=chunk,
                            flush_interval_s=30.0, compression="none")  # fmt: skip
    key = f"dagcraft/{RUN}/sim/0/frame"
    for i in range(400):
        frame = _frame(i)
        frame.agent_x.extend(range(1000, 1400))  # ~800 bytes a message: ~320 KB in all
        seg.write(key, "dagcraft.v1.Frame", frame.SerializeToString())
    seg.close()
    files = seg.segments()
    assert len(files) >= 4
    for f in files:
        i = info(f)
        assert i["indexed"] and int(i["metadata"]["segment"]) == int(f.stem.split("-")[1])
        assert i["file_size"] <= bound + 2 * chunk
    steps = [decode(r).step for f in files for r in read_messages(f)]
    assert steps == list(range(400))
    assert seg.bytes_written == sum(f.stat().st_size for f in files)  # the monitor's mcap_bytes


def test_no_max_bytes_is_one_segment(tmp_path: Path) -> None:
    for max_bytes in (None, 0):
        seg = SegmentedRecorder(tmp_path / str(max_bytes), RUN, max_bytes=max_bytes,
                                chunk_size=1024)  # fmt: skip
        for i in range(200):
            seg.write(f"dagcraft/{RUN}/sim/0/frame", "dagcraft.v1.Frame",
                      _frame(i).SerializeToString())  # fmt: skip
        seg.close()
        assert len(seg.segments()) == 1
    with pytest.raises(ValueError, match=">= 0"):  # --segment-mb -1: refused, not a file a message
        SegmentedRecorder(tmp_path / "neg", RUN, max_bytes=-1)


def test_segmented_recorder_numbering_never_overwrites(tmp_path: Path) -> None:
    seg = SegmentedRecorder(tmp_path, RUN, flush_interval_s=0.5)
    run_dir = tmp_path / "runs" / RUN
    assert seg.path == run_dir / "segment-000.mcap"
    seg.write(f"dagcraft/{RUN}/sim/0/frame", "dagcraft.v1.Frame", _frame(0).SerializeToString())
    assert seg.new_segment() == run_dir / "segment-001.mcap"
    seg.write(f"dagcraft/{RUN}/sim/0/frame", "dagcraft.v1.Frame", _frame(1).SerializeToString())
    seg.close()
    first = {p.name: p.read_bytes() for p in run_dir.iterdir()}
    assert sorted(first) == ["segment-000.mcap", "segment-001.mcap"]

    # a restarted monitor continues at the next free number
    with SegmentedRecorder(tmp_path, RUN) as again:
        assert again.path.name == "segment-002.mcap"
        again.write(f"dagcraft/{RUN}/control", "dagcraft.v1.Control", b"")
    assert {n: (run_dir / n).read_bytes() for n in first} == first
    assert [p.name for p in again.segments()] == [f"segment-00{i}.mcap" for i in range(3)]
    steps = [decode(r).step for p in again.segments()[:2] for r in read_messages(p)]
    assert steps == [0, 1]
    assert info(run_dir / "segment-001.mcap")["metadata"] == {"run_id": RUN, "segment": "1"}
    with pytest.raises(ValueError, match="run id"):
        SegmentedRecorder(tmp_path, "../evil")


def test_concurrent_writers(tmp_path: Path) -> None:
    path = tmp_path / "mt.mcap"
    n_threads, n_each = 4, 250
    with McapRecorder(path, flush_interval_s=0.01, chunk_size=4096) as rec:

        def work(w: int) -> None:
            for i in range(n_each):
                rec.write(f"k/{w}", "dagcraft.v1.Frame", _frame(i, w).SerializeToString())

        threads = [threading.Thread(target=work, args=(w,)) for w in range(n_threads)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert rec.messages == n_threads * n_each
    got = list(read_messages(path))
    assert len(got) == n_threads * n_each
    for w in range(n_threads):
        mine = [decode(r).step for r in got if r.key == f"k/{w}"]
        assert sorted(mine) == list(range(n_each))


# --------------------------------------------------------------------------------------------
# flushing and crash recovery


def test_timer_flush_puts_messages_on_disk_while_open(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    rec = McapRecorder(path, flush_interval_s=0.05)
    try:
        for i in range(20):
            rec.write("k/a", "dagcraft.v1.Frame", _frame(i).SerializeToString())
        assert rec.pending > 0  # big chunk_size: nothing is written yet by size
        deadline = time.monotonic() + 5.0
        while rec.pending and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rec.pending == 0  # the background thread ended the chunk
        live = info(path)  # the file is still open: no footer, scanned as a stream
        assert live["indexed"] is False and live["truncated"] is True
        assert live["messages"] == 20
    finally:
        rec.close()
    assert info(path)["indexed"] is True


def test_flush_interval_from_write(tmp_path: Path) -> None:
    path = tmp_path / "w.mcap"
    with McapRecorder(path, flush_interval_s=0, background_flush=False) as rec:
        for i in range(3):
            rec.write("k/a", "dagcraft.v1.Frame", _frame(i).SerializeToString())
            assert rec.pending == 0  # interval 0: every write ends its chunk
        assert info(path)["messages"] == 3
    assert info(path)["chunks"] == 3


def _crash_message(i: int) -> tuple[str, str, bytes]:
    """Deterministic message i of the crash test (its source runs in the subprocess too)."""
    from dagcraft.proto import pb as _pb

    if i % 5 == 4:
        msg = _pb.Heartbeat(service="sim", pid=i, counters={"pub": i})
        return (
            f"dagcraft/crash/sim/{i % 2}/heartbeat",
            "dagcraft.v1.Heartbeat",
            msg.SerializeToString(),
        )
    msg = _pb.Frame(env_id=i % 8, step=i, agent_x=[i, i + 1], reward=i / 7)
    return f"dagcraft/crash/sim/{i % 3}/frame", "dagcraft.v1.Frame", msg.SerializeToString()


CRASH_SCRIPT = textwrap.dedent(inspect.getsource(_crash_message)) + textwrap.dedent(
    """
        import os, signal, sys
        from dagcraft.services.monitor.recorder import McapRecorder

        path, n_flushed, n_more = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
        rec = McapRecorder(path, flush_interval_s=0.2, metadata={"run_id": "crash"})
        for i in range(n_flushed + n_more):
            rec.write(*_crash_message(i), log_time_ns=1_000_000 + i)
            if i + 1 == n_flushed:
                rec.flush()
        os.kill(os.getpid(), signal.SIGKILL)
        """
)


def _mcap_reader_refuses(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is None
    except Exception:
        return True


def test_crash_recovery_after_sigkill(tmp_path: Path) -> None:
    src, dst = tmp_path / "crashed.mcap", tmp_path / "recovered.mcap"
    n_flushed, n_more = 300, 120
    proc = subprocess.run(
        [sys.executable, "-c", CRASH_SCRIPT, str(src), str(n_flushed), str(n_more)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        check=False,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr

    assert _mcap_reader_refuses(src)
    with pytest.raises(ValueError, match="recover"):
        list(read_messages(src))
    crashed = info(src)
    assert crashed["indexed"] is False and crashed["truncated"] is True
    assert crashed["messages"] >= n_flushed

    result = recover(src, dst)
    assert result["truncated"] is True
    assert n_flushed <= result["messages"] <= n_flushed + n_more
    got = list(read_messages(dst))
    assert len(got) == result["messages"]
    expected = [_crash_message(i) for i in range(len(got))]
    assert [(r.key, r.message_type, r.payload) for r in got] == expected
    assert [r.log_time_ns for r in got] == [1_000_000 + i for i in range(len(got))]
    assert result["channels"] == len({k for k, _, _ in expected})
    fixed = info(dst)
    assert fixed["indexed"] is True and fixed["messages"] == len(got)
    assert fixed["metadata"] == {"run_id": "crash"}
    with open(dst, "rb") as f:  # still decodable Foxglove-style
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        steps = [
            m.decoded_message.step
            for m in reader.iter_decoded_messages()
            if "frame" in m.channel.topic
        ]
    assert steps == [i for i in range(len(got)) if i % 5 != 4]


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_recover_any_truncation(tmp_path: Path, compression: str) -> None:
    """Cut a file anywhere: recover() never raises and keeps a prefix of whole messages."""
    full = tmp_path / "full.mcap"
    with McapRecorder(full, flush_interval_s=0, compression=compression) as rec:
        for i in range(40):
            rec.write(*_crash_message(i), log_time_ns=10 + i)
    data = full.read_bytes()
    expected = [_crash_message(i) for i in range(40)]
    seen = set()
    cut_file, out = tmp_path / "cut.mcap", tmp_path / "out.mcap"
    for cut in np.linspace(0, len(data), 41).astype(int):
        cut_file.write_bytes(data[:cut])
        result = recover(cut_file, out)
        got = [(r.key, r.message_type, r.payload) for r in read_messages(out)]
        assert got == expected[: len(got)] and result["messages"] == len(got)
        assert result["truncated"] == bool(cut < len(data))
        assert info(cut_file)["messages"] == len(got)
        seen.add(len(got))
    assert 40 in seen and len(seen) > 5
    # a clean file recovers to itself, message for message
    assert recover(full, out) == {"messages": 40, "truncated": False, "channels": 5}
    assert [r.payload for r in read_messages(out)] == [p for _, _, p in expected]


def test_recover_refuses_in_place(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    McapRecorder(path).close()
    with pytest.raises(ValueError, match="other than its source"):
        recover(path, path)


def test_every_dagcraft_type_can_be_recorded(tmp_path: Path) -> None:
    path = tmp_path / "all.mcap"
    with McapRecorder(path) as rec:
        for name, cls in MESSAGE_TYPES.items():
            rec.write(f"t/{name}", name, cls().SerializeToString())
    assert {t["message_type"] for t in info(path)["topics"]} == set(MESSAGE_TYPES)
    assert os.path.getsize(path) == info(path)["file_size"]
