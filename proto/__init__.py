"""Wire schemas of dagcraft (package ``dagcraft.v1``) and helpers around them.

The schemas live in ONE file, ``proto/dagcraft/v1/dagcraft.proto`` (installed as
``dagcraft/proto/dagcraft/v1/dagcraft.proto``); ``dagcraft_pb2.py`` and ``dagcraft_pb2.pyi`` next
to this file are generated from it by ``scripts/gen_proto.py`` and must never be edited by hand
(``scripts/gen_proto.py --check`` fails when they are stale).

Usage::

    from dagcraft.proto import pb, pack_array, unpack_array

    msg = pb.PolicyWeights(version=7, tensors=[pack_array(k, v.numpy()) for k, v in sd.items()])
    blob = msg.SerializeToString()
    back = pb.PolicyWeights.FromString(blob)
    tensors = {t.name: unpack_array(t) for t in back.tensors}

Messages (all carry ``Header header = 1`` except the building blocks ``Array``, ``SubtaskSpec``
and ``ZoneSpec``): ``WorldSpec``, ``InventoryReport``, ``OptionAssignment``, ``WeightVector``,
``TrainingStats``, ``PolicyWeights``, ``RolloutBatch``, ``EpisodeSummary``, ``Frame``,
``Heartbeat``, ``CommanderQueryLog``, ``Control``. Per-env batches are parallel packed arrays;
per-env-per-agent arrays are flattened row-major (entry ``i * n_agents + a``). See the comments
in the ``.proto`` for units and index conventions of every field.

Helpers:

* :func:`pack_array` / :func:`unpack_array` convert numpy arrays to/from ``pb.Array``
  (C order, little endian, dtype from :data:`ALLOWED_DTYPES`); unpacking validates dtype, shape
  and buffer length before touching the bytes.
* :data:`MESSAGE_TYPES` maps full names (``"dagcraft.v1.Frame"``) to message classes, e.g. for
  a Zenoh subscriber or MCAP reader that dispatches on the schema name.
* :func:`file_descriptor_set` returns the serialized ``google.protobuf.FileDescriptorSet`` of the
  schema file (the MCAP ``protobuf`` schema encoding, as Foxglove expects).
"""

from __future__ import annotations

import math

import numpy as np
from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.message import Message

from dagcraft.proto import dagcraft_pb2
from dagcraft.proto import dagcraft_pb2 as pb

__all__ = [
    "ALLOWED_DTYPES",
    "MESSAGE_TYPES",
    "PROTO_FILE",
    "dagcraft_pb2",
    "file_descriptor_set",
    "pack_array",
    "pb",
    "unpack_array",
]

#: Name of the schema file inside the descriptor pool (and the MCAP schema's file).
PROTO_FILE: str = pb.DESCRIPTOR.name

#: dtype names ``pb.Array.dtype`` may hold, mapped to their little-endian numpy dtype.
ALLOWED_DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in (
        "bool",
        "int8",
        "uint8",
        "int16",
        "uint16",
        "int32",
        "uint32",
        "int64",
        "uint64",
        "float16",
        "float32",
        "float64",
    )
}

#: Full message name (e.g. ``"dagcraft.v1.Frame"``) -> generated message class, for every
#: top-level message of the schema file (map-entry helper types are not messages of their own).
MESSAGE_TYPES: dict[str, type[Message]] = {
    desc.full_name: getattr(pb, name) for name, desc in pb.DESCRIPTOR.message_types_by_name.items()
}


def pack_array(name: str, a: np.ndarray) -> pb.Array:
    """Pack a numpy array (any memory layout / byte order) into a ``pb.Array``.

    The data is written in C order, little endian. Raises ``ValueError`` for dtypes outside
    :data:`ALLOWED_DTYPES` (object, strings, complex, datetimes, structured ...).
    """
    arr = np.asarray(a)
    dtype_name = arr.dtype.name
    if dtype_name not in ALLOWED_DTYPES or arr.dtype.fields is not None:
        raise ValueError(
            f"pack_array({name!r}): dtype {arr.dtype!s} is not supported; "
            f"allowed: {', '.join(ALLOWED_DTYPES)}"
        )
    le = np.ascontiguousarray(arr, dtype=ALLOWED_DTYPES[dtype_name])
    return pb.Array(name=name, dtype=dtype_name, shape=list(arr.shape), data=le.tobytes(order="C"))


def unpack_array(msg: pb.Array, *, copy: bool = True) -> np.ndarray:
    """Unpack a ``pb.Array`` into a numpy array of its dtype and shape (native byte order).

    Validates before reading the buffer: the dtype must be in :data:`ALLOWED_DTYPES`, every
    dimension must be >= 0, ``len(data)`` must equal ``prod(shape) * itemsize`` and bool data
    must hold only bytes 0 and 1; otherwise ``ValueError`` is raised.

    With ``copy=True`` (default) the result is a fresh writable array; with ``copy=False`` it is
    a read-only view of the message's bytes (no copy on little-endian hosts).
    """
    label = f"Array {msg.name!r}" if msg.name else "Array"
    dtype = ALLOWED_DTYPES.get(msg.dtype)
    if dtype is None:
        raise ValueError(
            f"{label}: dtype {msg.dtype!r} is not supported; allowed: {', '.join(ALLOWED_DTYPES)}"
        )
    shape = tuple(int(d) for d in msg.shape)
    if any(d < 0 for d in shape):
        raise ValueError(f"{label}: negative dimension in shape {list(shape)}")
    expected = math.prod(shape) * dtype.itemsize
    if len(msg.data) != expected:
        raise ValueError(
            f"{label}: data has {len(msg.data)} bytes but shape {list(shape)} of {msg.dtype} "
            f"needs {expected} ({math.prod(shape)} x {dtype.itemsize})"
        )
    arr = np.frombuffer(msg.data, dtype=dtype).reshape(shape)
    if dtype.kind == "b" and arr.size and arr.view(np.uint8).max() > 1:
        raise ValueError(f"{label}: bool data holds bytes other than 0 and 1")
    if not dtype.isnative:
        return arr.astype(dtype.newbyteorder("="))
    return arr.copy() if copy else arr


def file_descriptor_set() -> bytes:
    """Serialized ``google.protobuf.FileDescriptorSet`` holding the schema file.

    Dependencies (none today: the schema imports nothing) come first, as protoc's
    ``--include_imports`` orders them, so the set is self-contained for MCAP / Foxglove.
    """
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(pb.DESCRIPTOR)
    return fds.SerializeToString()
