"""The two transports the role drivers run on. A driver publishes data on a topic and is handed
the data it subscribed to; it never knows which transport carries it.

- :class:`LocalTransport`: one process, direct calls. ``publish`` hands the data to every
  subscriber of the topic at once (synchronously, in the publisher's thread) and to every
  *sink* that wants the topic: :class:`RecordingSink` writes each message to MCAP as the
  monitor would, encoded by the same codec; a :class:`Tap` hands the data itself to a function. With ``roundtrip=True`` every
  delivery goes through the codec (encode, serialize, parse, decode), so a driver gets exactly
  what it would get over Zenoh (``--deterministic`` runs use it).
- :class:`ZenohTransport`: ``codec.encode`` + the service's bus; a subscription decodes each
  sample with ``codec.decode`` and rejects (counts, warns once) what does not decode or what
  the handler refuses with ``ValueError``. Only this class (through ``dagcraft.bus``) touches
  Zenoh.

Topics and key parts (``worker=``) come from ``dagcraft.topics``: ``subscribe(topic, handler)``
matches every worker, ``subscribe(topic, handler, worker=1)`` only that one.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from dagcraft import codec, topics
from dagcraft.proto import MESSAGE_TYPES
from dagcraft.world import WorldSpec

log = logging.getLogger("dagcraft.transport")

Handler = Callable[[Any], None]


class Transport(Protocol):
    """What a role driver needs from a transport."""

    def publish(self, topic: topics.Topic, data: Any, **parts: int | str) -> None: ...

    def subscribe(self, topic: topics.Topic, handler: Handler, **parts: int | str) -> None: ...

    def wants(self, topic: topics.Topic) -> bool:
        """Whether anyone may read ``topic`` (a driver skips building unwanted records)."""
        ...


# ---- local: one process ---------------------------------------------------------------------------
class LocalTransport:
    def __init__(self, spec: WorldSpec, run_id: str = "run", *, roundtrip: bool = False,
                 sinks: list | None = None):  # fmt: skip
        self.spec, self.run_id, self.roundtrip = spec, run_id, roundtrip
        self.sinks: list = list(sinks or [])
        self._subs: dict[str, list[tuple[dict, Handler]]] = {}

    def subscribe(self, topic: topics.Topic, handler: Handler, **parts: int | str) -> None:
        self._subs.setdefault(topic.name, []).append((parts, handler))

    def wants(self, topic: topics.Topic) -> bool:
        return topic.name in self._subs or any(_sink_wants(s, topic) for s in self.sinks)

    def publish(self, topic: topics.Topic, data: Any, sender: str = "", **parts: int | str) -> None:
        for sink in self.sinks:
            if _sink_wants(sink, topic):
                sink(topic, data, sender or topic.name, parts)
        for want, handler in self._subs.get(topic.name, ()):
            if all(parts.get(k) == v for k, v in want.items()):
                handler(self._through_codec(topic, data) if self.roundtrip else data)

    def _through_codec(self, topic: topics.Topic, data: Any) -> Any:
        (msg,) = codec.encode(topic, data, self.spec, run_id=self.run_id, sender="local")
        wire = type(msg).FromString(msg.SerializeToString())
        return codec.decode(topic, wire, self.spec)


def _sink_wants(sink, topic: topics.Topic) -> bool:
    return sink.wants(topic)


class Tap:
    """A sink that hands the data published on some topics to ``fn(topic, data, parts)``
    (benchmarks and tests read a run's traffic this way)."""

    def __init__(self, fn: Callable[[topics.Topic, Any, dict], None], *names: str):
        self.fn, self.names = fn, set(names)

    def wants(self, topic: topics.Topic) -> bool:
        return topic.name in self.names

    def __call__(self, topic: topics.Topic, data: Any, sender: str, parts: dict) -> None:
        self.fn(topic, data, parts)


class RecordingSink:
    """Writes what a local run publishes to MCAP, through the monitor's recorder, on the keys and
    with the message types the services publish (so one report reads both kinds of run).
    ``skip`` names topics left out (by default the rollouts, frames and policy weights: the
    report needs none of them and they are 90% of a recording's size)."""

    DEFAULT_SKIP = ("rollout", "frame", "policy")

    def __init__(self, spec: WorldSpec, run_dir: Path, run_id: str, *,
                 metadata: dict[str, str] | None = None, skip=DEFAULT_SKIP):  # fmt: skip
        from dagcraft.services.monitor.recorder import SegmentedRecorder

        self.spec, self.run_id, self.skip = spec, run_id, set(skip)
        self.recorder = SegmentedRecorder(".", run_id, directory=run_dir, metadata=metadata or {})

    @property
    def path(self) -> Path:
        return self.recorder.path

    def wants(self, topic: topics.Topic) -> bool:
        return topic.name not in self.skip

    def __call__(self, topic: topics.Topic, data: Any, sender: str, parts: dict) -> None:
        key = topic.key(self.run_id, **parts)
        for msg in codec.encode(topic, data, self.spec, run_id=self.run_id, sender=sender):
            self.write(key, msg)

    def write(self, key: str, msg) -> None:
        """One message as it was published (the local runner adds heartbeats this way)."""
        name = msg.DESCRIPTOR.full_name
        assert name in MESSAGE_TYPES
        self.recorder.write(key, name, msg.SerializeToString(), publish_time_ns=msg.header.stamp_ns)

    def close(self) -> None:
        self.recorder.close()


# ---- Zenoh: every role its own process ---------------------------------------------------------------
#: Per topic: the counter a service bumps for a sample it rejects, and what the log calls it.
REJECTED = {"rollout": ("rejected_rollouts", "rollout"),
            "policy": ("rejected_policy", "policy weights"),
            "assignment": ("rejected_assignment", "assignment"),
            "weights": ("rejected_weights", "weight vector"),
            "inventory": ("rejected_reports", "inventory report"),
            "stats": ("rejected_stats", "training stats")}  # fmt: skip


class ZenohTransport:
    """A service's transport: its ``ServiceContext`` (bus, metrics, heartbeat counters)."""

    def __init__(self, ctx, spec: WorldSpec):
        self.ctx, self.spec = ctx, spec

    def wants(self, topic: topics.Topic) -> bool:
        return True  # the monitor records every topic

    def publish(self, topic: topics.Topic, data: Any, sender: str = "", **parts: int | str) -> None:
        ctx = self.ctx
        if topic is topics.CONTROL:  # a run-wide command carries the run's token
            from dagcraft.proto import pb
            from dagcraft.service import control_token, send_control

            send_control(ctx.bus, ctx.cfg.run_id, pb.Control.COMMAND_STOP, reason=data.reason,
                         token=control_token(ctx.cfg))  # fmt: skip
            return
        for msg in codec.encode(topic, data, self.spec, run_id=ctx.cfg.run_id, sender=ctx.name):
            ctx.publish(topic, msg, **parts)

    def subscribe(self, topic: topics.Topic, handler: Handler, **parts: int | str) -> None:
        ctx = self.ctx
        key = ctx.key(topic, **parts) if parts else topic.subscription(ctx.cfg.run_id)
        counter, what = REJECTED.get(topic.name, (f"rejected_{topic.name}", topic.name))

        def on_sample(key: str, msg) -> None:
            try:
                handler(codec.decode(topic, msg, self.spec))
            except ValueError as exc:
                from dagcraft.bus import warn_once

                ctx.count(counter)
                warn_once(log, (ctx.name, key, topic.name), "%s: rejected %s on %s: %s",
                          ctx.name, what, key, exc)  # fmt: skip

        ctx.bus.subscribe(key, on_sample)
