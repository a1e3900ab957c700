"""MCAP recorder of the dagcraft bus: every message, as the bytes it travelled as.

The monitor subscribes to ``dagcraft/<run>/**`` and hands each sample to
:meth:`McapRecorder.write` with its key, its protobuf type (``"dagcraft.v1.Frame"``, ...) and its
payload bytes. The recorder does not decode or re-encode anything (one exception: the ``token``
of ``dagcraft.v1.Control`` is blanked, as the schema asks recorders to do). This module imports
nothing of Zenoh, so it can be used and tested on its own.

File layout (what Foxglove and the ``mcap`` CLI expect for protobuf):

* one Schema per message type, name = full type name, encoding ``"protobuf"``, data = the
  serialized ``FileDescriptorSet`` of ``dagcraft/v1/dagcraft.proto``
  (:func:`dagcraft.proto.file_descriptor_set`);
* one Channel per Zenoh key (topic = the key), message encoding ``"protobuf"``;
* Messages with ``log_time`` = the recorder's clock at receipt (or the caller's), ``publish_time``
  = the caller's (e.g. ``Header.stamp_ns``; defaults to ``log_time``) and ``sequence`` = the
  message's index on its channel (0, 1, 2, ...);
* chunks (zstd by default), message indexes and a summary with statistics, written by
  :meth:`McapRecorder.close`.

Crash safety. A writer killed before ``close()`` leaves a file without a footer: the indexed
reader refuses it and the chunk still in memory is lost. The recorder bounds that loss: no
message stays buffered much longer than ``flush_interval_s``. ``maybe_flush()`` (called by
every ``write()`` and every ``flush_interval_s / 4`` by a background daemon thread, so a quiet
bus is covered too) ends the current chunk with ``mcap.writer.Writer.flush()`` (mcap >= 1.6: finishes the chunk in progress and its
message indexes, writes them out and flushes the stream), then ``os.fsync``-s the file. A SIGKILL
thus loses at most ~``flush_interval_s`` of messages; :func:`recover` stream-reads such a file up
to its first truncated or corrupt record and re-emits everything into a fresh indexed file.

Reading: :func:`read_messages` (indexed reader, log-time order, Zenoh-style topic wildcards),
:func:`decode`, :func:`info`. :class:`SegmentedRecorder` writes
``<root>/runs/<run_id>/segment-NNN.mcap`` and never overwrites a segment: a restarted monitor
continues at the next free number.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import struct
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Self

from google.protobuf.message import DecodeError, Message
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Footer, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from dagcraft.proto import MESSAGE_TYPES, file_descriptor_set
from dagcraft.text import clean_text

try:  # the exception zstandard raises on a corrupt frame
    from zstandard import ZstdError
except ImportError:  # pragma: no cover - zstandard is a dependency
    ZstdError = McapError  # type: ignore[assignment,misc]

__all__ = [
    "McapRecorder",
    "RecordedMessage",
    "SegmentedRecorder",
    "decode",
    "info",
    "key_matches",
    "read_messages",
    "recover",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Name of the Metadata records the monitor writes per router outage (a gap in the recording).
OUTAGE_METADATA = "dagcraft.outage"
#: Name of the Metadata record holding the recorder's ``metadata`` argument.
METADATA_NAME = "dagcraft"
LIBRARY = "dagcraft-recorder (mcap-python)"
CONTROL_TYPE = "dagcraft.v1.Control"

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
    "": CompressionType.NONE,
}
# What a stream read of a truncated / torn / corrupt file can raise: EndOfFile, InvalidMagic and
# RecordLengthLimitExceeded (McapError), struct.error on a short read, CRCValidationError and
# UnicodeDecodeError (ValueError), ZstdError / lz4's RuntimeError on a torn compressed chunk,
# KeyError/IndexError/OverflowError/MemoryError on a garbage record body.
_STREAM_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    struct.error,
    ValueError,
    ZstdError,
    RuntimeError,
    EOFError,
    KeyError,
    IndexError,
    OverflowError,
    MemoryError,
)


# --------------------------------------------------------------------------------------------
# writing


class McapRecorder:
    """Thread-safe MCAP writer for raw protobuf payloads of the dagcraft bus.

    :param path: the ``.mcap`` file to create (parent folders are created). An existing file is
        never overwritten unless ``overwrite=True`` (``FileExistsError``).
    :param flush_interval_s: upper bound on how long a written message may stay in memory before
        its chunk is ended and written out (and fsync-ed); 0 = after every message.
    :param chunk_size: a chunk also ends when its uncompressed size exceeds this many bytes.
    :param compression: ``"zstd"`` (default), ``"lz4"`` (needs the lz4 package) or ``"none"``.
    :param metadata: optional string pairs stored in a Metadata record named ``"dagcraft"``.
    :param clock: nanosecond clock for ``log_time`` when ``write()`` is given none.
    :param background_flush: run a daemon thread that calls :meth:`maybe_flush`, so the bound
        holds when the bus goes quiet (no ``write()`` to trigger it).
    :param fsync: ``os.fsync`` the file on every flush (survives power loss, not only SIGKILL).
    :param redact_control_tokens: blank ``Control.token`` before writing (the schema asks it).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        flush_interval_s: float = 2.0,
        chunk_size: int = 1 << 20,
        compression: str = "zstd",
        metadata: dict[str, str] | None = None,
        clock: Callable[[], int] = time.time_ns,
        background_flush: bool = True,
        fsync: bool = True,
        overwrite: bool = False,
        redact_control_tokens: bool = True,
    ) -> None:
        if compression not in _COMPRESSION:
            raise ValueError(
                f"compression {compression!r} is not supported; use one of "
                f"{sorted(k for k in _COMPRESSION if k)}"
            )
        if flush_interval_s < 0:
            raise ValueError(f"flush_interval_s must be >= 0, got {flush_interval_s}")
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self.compression = compression if compression else "none"
        self._clock = clock
        self._fsync = fsync
        self._redact = redact_control_tokens
        self._lock = threading.Lock()
        self._schema_data = file_descriptor_set()
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        self._channel_types: dict[str, str] = {}
        #: Messages written so far, in total and per key.
        self.messages = 0
        self.counts: dict[str, int] = {}
        self._pending = 0  # messages written since the last flush
        self._pending_since = 0.0  # time.monotonic() of the oldest of them
        self._closed = False
        self._final_size = 0
        #: The first OSError writing or flushing this file (disk full, read-only, I/O error);
        #: once set, the file is given up (:meth:`abandon`) and :meth:`write` raises it again.
        self.error: OSError | None = None

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115
        try:
            self._writer = Writer(
                self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression]
            )
            self._writer.start(profile="", library=LIBRARY)
            if metadata:
                self._writer.add_metadata(  # MCAP strings are UTF-8: made valid (dagcraft.text)
                    METADATA_NAME, {clean_text(k): clean_text(v) for k, v in metadata.items()}
                )
            self._file.flush()
        except BaseException:
            self._file.close()
            self.path.unlink(missing_ok=True)  # e.g. lz4 requested but not installed
            raise

        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if background_flush and self.flush_interval_s > 0:
            period = max(self.flush_interval_s / 4, 0.01)
            self._thread = threading.Thread(
                target=_flush_loop,
                args=(weakref.ref(self), self._stop, period),
                name=f"mcap-flush:{self.path.name}",
                daemon=True,
            )
            self._thread.start()

    # -- public API ---------------------------------------------------------------------------

    def write(
        self,
        key: str,
        message_type: str,
        payload: bytes,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
    ) -> None:
        """Record one message: ``payload`` (serialized ``message_type``) received on ``key``.

        The schema of ``message_type`` and the channel of ``key`` are registered on first use.
        Raises ``ValueError`` for a type outside :data:`dagcraft.proto.MESSAGE_TYPES`, for a key
        already recorded with another type, or for an unparsable Control payload (its token must
        be blanked); ``RuntimeError`` after :meth:`close`.
        """
        cls = MESSAGE_TYPES.get(message_type)
        if cls is None:
            raise ValueError(
                f"unknown message type {message_type!r} on {key!r}; known: {sorted(MESSAGE_TYPES)}"
            )
        data = bytes(payload)
        if self._redact and message_type == CONTROL_TYPE:
            data = _blank_control_token(cls, data, key)
        with self._lock:
            if self.error is not None:
                raise self.error
            if self._closed:
                raise RuntimeError(f"recorder {self.path} is closed")
            try:
                self._write_locked(key, message_type, data, log_time_ns, publish_time_ns)
            except OSError as exc:
                self.error = exc
                raise

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A Metadata record (e.g. ``dagcraft.outage``: a gap in the recording and why)."""
        with self._lock:
            if self._closed or self.error is not None:
                return
            self._writer.add_metadata(clean_text(name),
                                      {clean_text(k): clean_text(v) for k, v in data.items()})  # fmt: skip

    def _write_locked(self, key: str, message_type: str, data: bytes, log_time_ns: int | None,
                      publish_time_ns: int | None) -> None:  # fmt: skip
        """The body of :meth:`write` (the caller holds the lock)."""
        channel_id = self._channel_ids.get(key)
        if channel_id is None:
            schema_id = self._schema_ids.get(message_type)
            if schema_id is None:
                schema_id = self._writer.register_schema(
                    name=message_type, encoding=SchemaEncoding.Protobuf, data=self._schema_data
                )
                self._schema_ids[message_type] = schema_id
            channel_id = self._writer.register_channel(
                topic=clean_text(key),
                message_encoding=MessageEncoding.Protobuf,
                schema_id=schema_id,
            )
            self._channel_ids[key] = channel_id
            self._channel_types[key] = message_type
        elif self._channel_types[key] != message_type:
            raise ValueError(
                f"key {key!r} is recorded as {self._channel_types[key]}, got {message_type}"
            )
        log_time = self._clock() if log_time_ns is None else int(log_time_ns)
        publish_time = log_time if publish_time_ns is None else int(publish_time_ns)
        sequence = self.counts.get(key, 0)
        self._writer.add_message(
            channel_id=channel_id,
            log_time=log_time,
            data=data,
            publish_time=publish_time,
            sequence=sequence & 0xFFFFFFFF,
        )
        self.counts[key] = sequence + 1
        self.messages += 1
        if self._pending == 0:
            self._pending_since = time.monotonic()
        self._pending += 1
        self._maybe_flush_locked()

    def maybe_flush(self) -> bool:
        """Flush (see :meth:`flush`) if a message has waited ``flush_interval_s`` or longer.

        Returns whether it flushed. Called by :meth:`write` and by the background thread.
        """
        with self._lock:
            return self._maybe_flush_locked()

    def flush(self) -> None:
        """End the current chunk now, write it out, flush and (by default) fsync the file."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def close(self) -> None:
        """Finish the file (last chunk, summary, indexes, footer) and close it. Idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
            finally:
                self._final_size = self._file.tell()
                self._file.close()
            self._pending = 0

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def bytes_written(self) -> int:
        """Size of the file so far (bytes handed to it; the final size once closed)."""
        with self._lock:
            return self._final_size if self._closed else self._file.tell()

    @property
    def pending(self) -> int:
        """Messages written since the last flush (what a SIGKILL now would lose)."""
        return self._pending

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"McapRecorder({str(self.path)!r}, {state}, messages={self.messages})"

    # -- internals (caller holds self._lock) --------------------------------------------------

    def _maybe_flush_locked(self) -> bool:
        if self._closed or self._pending == 0:
            return False
        if time.monotonic() - self._pending_since < self.flush_interval_s:
            return False
        self._flush_locked()
        return True

    def _flush_locked(self) -> None:
        # Writer.flush(): finalize the chunk in progress (+ its message indexes), write every
        # buffered record and flush the stream; it does not fsync.
        if self.error is not None:
            raise self.error
        try:
            self._writer.flush()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        except OSError as exc:  # ENOSPC, EROFS, EIO ...: kept, so a background flush's is seen
            self.error = exc
            raise
        self._pending = 0

    def abandon(self) -> None:
        """Give the file up after a disk error: close the handle without finishing it (no
        footer; :func:`recover` reads what was flushed). Idempotent; never raises."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            with contextlib.suppress(Exception):
                self._final_size = self._file.tell()
            with contextlib.suppress(Exception):
                self._file.close()
            self._pending = 0


def _flush_loop(ref: weakref.ref[McapRecorder], stop: threading.Event, period: float) -> None:
    """Background thread: call ``maybe_flush`` every ``period`` s until stopped or collected."""
    while not stop.wait(period):
        recorder = ref()
        if recorder is None:
            return
        with contextlib.suppress(Exception):  # a failing flush must not kill the thread
            recorder.maybe_flush()
        del recorder


def _blank_control_token(cls: type[Message], data: bytes, key: str) -> bytes:
    msg = cls()
    try:
        msg.ParseFromString(data)
    except DecodeError as exc:
        raise ValueError(f"unparsable {CONTROL_TYPE} payload on {key!r}: {exc}") from exc
    if not msg.token:  # type: ignore[attr-defined]
        return data  # nothing to blank: keep the bytes exactly as they travelled
    msg.token = ""  # type: ignore[attr-defined]
    return msg.SerializeToString()


_SEGMENT = re.compile(r"^segment-(\d+)\.mcap$")
_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]+$")


class SegmentedRecorder:
    """Records a run into ``<root>/runs/<run_id>/segment-NNN.mcap``, one segment at a time.

    The first segment is the next free number in the run folder (``000`` in a new run), so a
    restarted monitor continues where the previous one stopped and never overwrites a segment
    (files are created exclusively). :meth:`new_segment` closes the current segment cleanly and
    opens the next; with ``max_bytes``, so does the first write after the segment reached that
    size (the writer's chunk index, held in memory until its file closes, stays bounded). Keyword
    arguments go to :class:`McapRecorder`; the metadata of each segment also holds ``run_id``
    and ``segment``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        run_id: str,
        *,
        directory: str | os.PathLike[str] | None = None,
        max_bytes: int | None = None,
        **recorder_kwargs: Any,
    ) -> None:
        """``directory`` overrides ``<root>/runs/<run_id>`` (a run directory chosen by the user);
        ``max_bytes``: the size at which a segment is closed and the next one opened (None or
        0: never)."""
        if not _RUN_ID.match(run_id) or run_id in {".", ".."}:
            raise ValueError(f"run id {run_id!r} is not a valid folder name")
        if max_bytes is not None and max_bytes < 0:
            raise ValueError(
                f"a segment's size bound must be >= 0 bytes (0: none), got {max_bytes}"
            )
        recorder_kwargs.pop("overwrite", None)
        self.run_id = run_id
        self.max_bytes = max_bytes or None
        self.directory = Path(directory) if directory is not None else Path(root) / "runs" / run_id
        self._kwargs = recorder_kwargs
        self._lock = threading.Lock()
        self._earlier_bytes = 0
        self.segment = -1
        self.recorder: McapRecorder = self._open_next()

    @property
    def path(self) -> Path:
        """The segment being written."""
        return self.recorder.path

    def segments(self) -> list[Path]:
        """Every segment file of the run folder, in segment order."""
        return [p for _, p in _list_segments(self.directory)]

    def write(
        self,
        key: str,
        message_type: str,
        payload: bytes,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
    ) -> None:
        """:meth:`McapRecorder.write` on the current segment; first on to the next one when the
        current one holds messages and has reached ``max_bytes`` (so no segment is empty)."""
        with self._lock:
            rec = self.recorder
            if self.max_bytes is not None and rec.messages and rec.bytes_written >= self.max_bytes:
                self._next_locked()
            self.recorder.write(key, message_type, payload, log_time_ns, publish_time_ns)

    def flush(self) -> None:
        with self._lock:
            self.recorder.flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """:meth:`McapRecorder.add_metadata` on the current segment (under the lock: a note
        made while another thread rotates goes to the new segment, not the closed one)."""
        with self._lock:
            self.recorder.add_metadata(name, data)

    def new_segment(self) -> Path:
        """Close the current segment and open the next free one; returns its path."""
        with self._lock:
            self._next_locked()
            return self.recorder.path

    @property
    def bytes_written(self) -> int:
        """Bytes of every segment this recorder wrote, the current one so far included."""
        return self._earlier_bytes + self.recorder.bytes_written

    def _next_locked(self, abandon: bool = False) -> None:
        """Finish (or abandon) the current segment and open the next; if that raises, the old
        one stays current (and is not counted twice)."""
        old = self.recorder
        if abandon:
            old.abandon()
        else:
            old.close()
        self.recorder = self._open_next()
        self._earlier_bytes += old.bytes_written

    def close(self) -> None:
        """Finish the current segment; one that failed (a disk error) is only abandoned."""
        if self.recorder.error is not None:
            self.recorder.abandon()
        else:
            self.recorder.close()

    def reopen(self) -> Path:
        """After a disk error: abandon the current segment and open the next free one (raises
        ``OSError`` while the disk is still full / read-only; the old segment stays current)."""
        with self._lock:
            self._next_locked(abandon=True)
            return self.recorder.path

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _open_next(self) -> McapRecorder:
        self.directory.mkdir(parents=True, exist_ok=True)
        existing = [n for n, _ in _list_segments(self.directory)]
        number = max([*existing, self.segment]) + 1
        while True:
            path = self.directory / f"segment-{number:03d}.mcap"
            metadata = {**(self._kwargs.get("metadata") or {})}
            metadata.update(run_id=self.run_id, segment=str(number))
            kwargs = {**self._kwargs, "metadata": metadata}
            try:
                recorder = McapRecorder(path, overwrite=False, **kwargs)
            except FileExistsError:  # another process took it meanwhile
                number += 1
                continue
            self.segment = number
            return recorder


def recording_files(path: str | os.PathLike[str]) -> list[Path]:
    """The MCAP files of a recording given as one file or as a run folder, in reading order:
    a folder's ``segment-NNN.mcap`` by number (then any other ``*.mcap`` by name); ``[]`` when
    there are none."""
    path = Path(path)
    if path.is_file():
        return [path]
    segments = [p for _, p in _list_segments(path)]
    others = sorted(p for p in path.glob("*.mcap") if p not in segments) if path.is_dir() else []
    return segments + others


def _list_segments(directory: Path) -> list[tuple[int, Path]]:
    if not directory.is_dir():
        return []
    found = []
    for p in directory.iterdir():
        m = _SEGMENT.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


# --------------------------------------------------------------------------------------------
# reading


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One recorded message: its key, type, payload bytes and MCAP times / sequence."""

    key: str
    message_type: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int


def key_matches(expr: str, key: str) -> bool:
    """Whether Zenoh-style key expression ``expr`` matches the concrete ``key``.

    ``*`` matches exactly one (non-empty) chunk, ``**`` any number of chunks (also none);
    any other chunk must be equal.
    """
    return _match(expr.split("/"), key.split("/"))


def _match(pat: list[str], parts: list[str]) -> bool:
    if not pat:
        return not parts
    head, rest = pat[0], pat[1:]
    if head == "**":
        return any(_match(rest, parts[i:]) for i in range(len(parts) + 1))
    if not parts:
        return False
    if head == "*":
        return bool(parts[0]) and _match(rest, parts[1:])
    return head == parts[0] and _match(rest, parts[1:])


def _select_topics(channels: Iterable[Channel], topics: list[str] | None) -> list[str] | None:
    if topics is None:
        return None
    if isinstance(topics, str):
        topics = [topics]
    return sorted(
        {c.topic for c in channels if any(t == c.topic or key_matches(t, c.topic) for t in topics)}
    )


def _indexed_summary(f: BinaryIO) -> Summary | None:
    """The summary of an MCAP file with a valid footer and summary section, else ``None``."""
    size = f.seek(0, io.SEEK_END)
    if size < 2 * MAGIC_SIZE:
        return None
    f.seek(size - MAGIC_SIZE)
    if f.read(MAGIC_SIZE) != MCAP_MAGIC:
        return None  # no trailing magic: the writer did not reach finish()
    f.seek(0)
    try:
        summary = SeekingReader(f).get_summary()
    except _STREAM_ERRORS:
        return None
    if summary is None or summary.statistics is None:
        return None
    return summary


def read_messages(
    path: str | os.PathLike[str], topics: list[str] | None = None
) -> Iterator[RecordedMessage]:
    """Messages of an indexed (cleanly closed or recovered) MCAP file, in log-time order.

    ``topics``: exact keys and/or Zenoh-style key expressions (``*``, ``**``); ``None`` = all.
    Messages with equal log times keep their file order. A file without a valid footer/summary
    (a recorder that crashed) raises ``ValueError``: run :func:`recover` on it first.
    """
    with open(path, "rb") as f:
        summary = _indexed_summary(f)
        if summary is None:
            raise ValueError(f"{path} has no valid footer/summary (not closed?); use recover()")
        selected = _select_topics(summary.channels.values(), topics)
        if selected is not None and not selected:
            return
        f.seek(0)
        reader = SeekingReader(f)
        for schema, channel, message in reader.iter_messages(topics=selected, log_time_order=True):
            yield RecordedMessage(
                key=channel.topic,
                message_type=schema.name if schema is not None else "",
                payload=message.data,
                log_time_ns=message.log_time,
                publish_time_ns=message.publish_time,
                sequence=message.sequence,
            )


def decode(rec: RecordedMessage) -> Message:
    """The protobuf message of a recorded message (via :data:`dagcraft.proto.MESSAGE_TYPES`)."""
    cls = MESSAGE_TYPES.get(rec.message_type)
    if cls is None:
        raise ValueError(f"unknown message type {rec.message_type!r} on {rec.key!r}")
    return cls.FromString(rec.payload)


@dataclass
class _Scan:
    truncated: bool = True
    error: str = ""
    compressions: set[str] | None = None


def _scan_records(f: BinaryIO, state: _Scan) -> Iterator[Schema | Channel | McapMessage | Metadata]:
    """Stream-read schemas, channels, messages and metadata in file order.

    Stops cleanly at the first truncated or corrupt record (a torn chunk yields none of its
    records: chunk CRCs are checked); ``state.truncated`` stays True unless the footer is read.
    """
    state.compressions = set()
    try:
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                state.compressions.add(record.compression or "none")
                yield from breakup_chunk(record, validate_crc=True)  # type: ignore[misc]
            elif isinstance(record, Schema | Channel | McapMessage | Metadata):
                yield record
            elif isinstance(record, Footer):
                state.truncated = False
    except _STREAM_ERRORS as exc:
        state.error = f"{type(exc).__name__}: {exc}"


def info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Summary of an MCAP file.

    Keys: ``path``, ``indexed`` (valid footer + summary), ``truncated`` (no footer reached; only
    for unindexed files), ``file_size``, ``compression`` (of the chunks: ``"zstd"``, ``"none"``,
    comma-joined if mixed), ``chunks``, ``schemas``, ``messages``, ``start_ns`` / ``end_ns``
    (log times; ``None`` without messages), ``duration_s``, ``metadata`` (merged Metadata
    records), ``outages`` (the ``dagcraft.outage`` records: recording gaps while no Zenoh
    router was up, ``start_ns``/``end_ns``/``seconds``) and ``topics``: ``[{"key", "message_type", "count"}]`` sorted by key. A file
    without summary is stream-scanned up to its first truncated record.
    """
    file_size = os.path.getsize(path)
    topics: dict[str, dict[str, Any]] = {}
    metadata: dict[str, str] = {}
    outages: list[dict[str, str]] = []
    with open(path, "rb") as f:
        summary = _indexed_summary(f)
        if summary is not None:
            stats = summary.statistics
            assert stats is not None
            for cid, channel in summary.channels.items():
                schema = summary.schemas.get(channel.schema_id)
                topics[channel.topic] = {
                    "key": channel.topic,
                    "message_type": schema.name if schema is not None else "",
                    "count": stats.channel_message_counts.get(cid, 0),
                }
            f.seek(0)
            for record in SeekingReader(f).iter_metadata():
                if record.name == OUTAGE_METADATA:
                    outages.append(dict(record.metadata))
                else:
                    metadata.update(record.metadata)
            n = stats.message_count
            start, end = (stats.message_start_time, stats.message_end_time) if n else (None, None)
            compressions = {c.compression or "none" for c in summary.chunk_indexes}
            chunks = len(summary.chunk_indexes)
            schemas = len(summary.schemas)
            truncated = False
            error = ""
        else:
            f.seek(0)
            state = _Scan()
            schema_names: dict[int, str] = {}
            channels: dict[int, str] = {}
            n = 0
            start = end = None
            for record in _scan_records(f, state):
                if isinstance(record, Schema):
                    schema_names[record.id] = record.name
                elif isinstance(record, Channel):
                    channels[record.id] = record.topic
                    topics.setdefault(
                        record.topic,
                        {
                            "key": record.topic,
                            "message_type": schema_names.get(record.schema_id, ""),
                            "count": 0,
                        },
                    )
                elif isinstance(record, Metadata):
                    if record.name == OUTAGE_METADATA:
                        outages.append(dict(record.metadata))
                    else:
                        metadata.update(record.metadata)
                elif record.channel_id in channels:
                    topics[channels[record.channel_id]]["count"] += 1
                    n += 1
                    t = record.log_time
                    start = t if start is None else min(start, t)
                    end = t if end is None else max(end, t)
            compressions = state.compressions or set()
            chunks = -1  # unknown: torn chunks are not counted
            schemas = len(schema_names)
            truncated = state.truncated
            error = state.error
    out: dict[str, Any] = {
        "path": str(path),
        "indexed": summary is not None,
        "truncated": truncated,
        "file_size": file_size,
        "compression": ",".join(sorted(compressions)) if compressions else "none",
        "chunks": chunks,
        "schemas": schemas,
        "messages": n,
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) / 1e9 if start is not None and end is not None else 0.0,
        "metadata": metadata,
        "outages": outages,
        "topics": [topics[k] for k in sorted(topics)],
    }
    if error:
        out["error"] = error
    return out


def recover(
    src: str | os.PathLike[str], dst: str | os.PathLike[str], *, compression: str = "zstd"
) -> dict[str, Any]:
    """Rebuild a valid indexed MCAP file ``dst`` from a possibly truncated ``src``.

    ``src`` is stream-read up to its first truncated or corrupt record; every schema, channel,
    metadata record and message read so far is re-emitted, in file order and with its original
    times, sequence and bytes (schema data included), into ``dst`` (written to ``dst + ".tmp"``
    and renamed, so ``dst`` is never half-written). Returns
    ``{"messages": n, "truncated": bool, "channels": k}``.
    """
    src_path, dst_path = Path(src), Path(dst)
    if src_path.resolve() == dst_path.resolve():
        raise ValueError("recover() needs a destination other than its source")
    if compression not in _COMPRESSION:
        raise ValueError(f"compression {compression!r} is not supported")
    dst_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst_path.with_name(dst_path.name + ".tmp")
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    n = 0
    state = _Scan()
    with open(src_path, "rb") as f, open(tmp, "wb") as out:
        writer = Writer(out, compression=_COMPRESSION[compression])
        writer.start(profile="", library=LIBRARY)
        for record in _scan_records(f, state):
            if isinstance(record, Schema):
                if record.id not in schema_map:
                    schema_map[record.id] = writer.register_schema(
                        name=record.name, encoding=record.encoding, data=record.data
                    )
            elif isinstance(record, Channel):
                if record.id not in channel_map:
                    channel_map[record.id] = writer.register_channel(
                        topic=record.topic,
                        message_encoding=record.message_encoding,
                        schema_id=schema_map.get(record.schema_id, 0),
                        metadata=dict(record.metadata),
                    )
            elif isinstance(record, Metadata):  # data section only: never repeated
                writer.add_metadata(record.name, dict(record.metadata))
            elif record.channel_id in channel_map:
                writer.add_message(
                    channel_id=channel_map[record.channel_id],
                    log_time=record.log_time,
                    data=record.data,
                    publish_time=record.publish_time,
                    sequence=record.sequence,
                )
                n += 1
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, dst_path)
    return {"messages": n, "truncated": state.truncated, "channels": len(channel_map)}
