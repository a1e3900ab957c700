"""Every Zenoh key expression of dagcraft, and the message type each one carries.

One module owns the names (the Zenoh examples' convention): services build keys only through
these functions. Keys are hierarchical, ``dagcraft/<run>/<service>/...``; a run id keeps
concurrent runs on one router apart. The payload of every key is the serialized protobuf of
its type (``dagcraft.v1.*``); the Zenoh encoding names that type, so a recorder or a replay
needs nothing but the key and the encoding to decode it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "dagcraft"
_CHUNK = re.compile(r"^[A-Za-z0-9_.-]+$")


def _chunk(value: str | int, what: str) -> str:
    text = str(value)
    if not _CHUNK.match(text):
        raise ValueError(f"{what} {text!r} is not a valid key chunk (letters, digits, _ . - only)")
    return text


@dataclass(frozen=True)
class Topic:
    """A kind of topic: its key pattern and the protobuf type of its payload."""

    name: str
    pattern: str  # with {run}, {worker} and {service} placeholders
    message: str  # full protobuf name, e.g. "dagcraft.v1.RolloutBatch"
    reliable: bool = True  # training data: reliable + congestion control BLOCK
    express: bool = False  # small latency-sensitive messages: no batching

    def key(self, run: str, **parts: str | int) -> str:
        values = {"run": _chunk(run, "run id")}
        for k, v in parts.items():
            values[k] = _chunk(v, k)
        return self.pattern.format(**values)

    def subscription(self, run: str) -> str:
        """Key expression matching this topic for every worker/service of a run."""
        return (
            self.pattern.replace("{worker}", "*")
            .replace("{service}", "*")
            .format(run=_chunk(run, "run id"))
        )


WORLD = Topic("world", ROOT + "/{run}/world", "dagcraft.v1.WorldSpec")
ROLLOUT = Topic("rollout", ROOT + "/{run}/sim/{worker}/rollout", "dagcraft.v1.RolloutBatch")
INVENTORY = Topic(
    "inventory", ROOT + "/{run}/sim/{worker}/inventory", "dagcraft.v1.InventoryReport", express=True
)
EPISODE = Topic("episode", ROOT + "/{run}/sim/{worker}/episode", "dagcraft.v1.EpisodeSummary")
FRAME = Topic("frame", ROOT + "/{run}/sim/{worker}/frame", "dagcraft.v1.Frame", reliable=False)
ASSIGNMENT = Topic(
    "assignment",
    ROOT + "/{run}/commander/assignment/{worker}",
    "dagcraft.v1.OptionAssignment",
    express=True,
)
QUERY_LOG = Topic("query_log", ROOT + "/{run}/commander/query_log", "dagcraft.v1.CommanderQueryLog")
WEIGHTS = Topic("weights", ROOT + "/{run}/commander/weights", "dagcraft.v1.WeightVector")
POLICY = Topic("policy", ROOT + "/{run}/learner/policy", "dagcraft.v1.PolicyWeights")
STATS = Topic("stats", ROOT + "/{run}/learner/stats", "dagcraft.v1.TrainingStats")
# Heartbeats are reliable and express: they are small and once a second, and the monitor, the
# launcher and the soak read their counters and the goodbye (STOPPING) one; best effort dropped
# one now and then on a loaded 2-core machine.
HEARTBEAT = Topic(
    "heartbeat", ROOT + "/{run}/{service}/heartbeat", "dagcraft.v1.Heartbeat", express=True
)
CONTROL = Topic("control", ROOT + "/{run}/control", "dagcraft.v1.Control", express=True)

TOPICS: tuple[Topic, ...] = (
    WORLD, ROLLOUT, INVENTORY, EPISODE, FRAME, ASSIGNMENT, QUERY_LOG, WEIGHTS, POLICY, STATS,
    HEARTBEAT, CONTROL,
)  # fmt: skip


# The key a bus queries to flush its link before it closes (Bus.flush): nothing declares a
# queryable on it, so the router answers "no replies" once it has taken in everything sent
# before the query. Outside every run's key space.
FLUSH = ROOT + "/_flush"


def everything(run: str) -> str:
    """The key expression of every message of a run (what the recorder subscribes to)."""
    return f"{ROOT}/{_chunk(run, 'run id')}/**"


def topic_of(key: str) -> Topic | None:
    """The topic kind a concrete key belongs to (None for a foreign key)."""
    parts = key.split("/")
    for t in TOPICS:
        pat = t.pattern.split("/")
        if len(pat) == len(parts) and all(
            p.startswith("{") or p == k for p, k in zip(pat, parts, strict=True)
        ):
            return t
    return None
