"""The sim role, with the commander it asks, in a child process of an in-process run
(``dagcraft train --overlap process``): rollout k+1 is collected on one core while the learner
updates on rollout k on the other, as the services run, without the GIL that the thread
overlap shares (docs/benchmarks.md, issue 21).

The child runs a :class:`SimDriver` and a :class:`CommanderDriver` on its own
:class:`LocalTransport`, wired by :func:`dagcraft.wiring.connect` as in process, and loops like
the sim service (wait for a policy within ``max_policy_lag`` 1, collect, publish). A pipe joins
the two transports: what the learner publishes on POLICY and STATS goes to the child; what the
child publishes goes to the parent's transport (the learner's ROLLOUT, and whatever the
parent's sinks record), never back the other way. Like a services run, the checkpoint holds
the learner's part only (the envs start afresh on a resume), and a run is not a function of
its seed (the lag depends on timing). At its end the child sends its counters and its
commander's state (the backend's counters and cache, the Mixing Board's weights and
interventions), which the parent's local copies take over for the run's summary and its
evaluation. An LLM backend is loaded in both processes (the parent's for evaluation).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import threading
import traceback
from typing import Any

from dagcraft import topics
from dagcraft.config import TrainConfig
from dagcraft.transport import LocalTransport

log = logging.getLogger("dagcraft.simproc")

#: what the parent's learner publishes and the child's roles read
TO_CHILD = (topics.POLICY, topics.STATS)
_BY_NAME = {t.name: t for t in topics.TOPICS}
_STOP, _DONE, _ERROR = "__stop__", "__done__", "__error__"


class _PipeSink:
    """A sink of the child's transport: every message on a topic the parent wants goes up."""

    def __init__(self, conn, lock: threading.Lock, wanted: set[str]):
        self.conn, self.lock, self.wanted = conn, lock, wanted

    def wants(self, topic: topics.Topic) -> bool:
        return topic.name in self.wanted

    def __call__(self, topic: topics.Topic, data: Any, sender: str, parts: dict) -> None:
        with self.lock:
            self.conn.send((topic.name, data, sender, parts))


def _child_main(cfg: TrainConfig, conn) -> None:
    import torch

    from dagcraft.services.commander.driver import CommanderDriver
    from dagcraft.services.sim.driver import SimDriver
    from dagcraft.wiring import connect
    from dagcraft.world import load_world

    lock = threading.Lock()
    commander = None
    try:
        torch.set_num_threads(1)
        spec = load_world(cfg.world)
        wanted: set[str] = set()  # the parent's first message (SimProcess.attach)
        transport = LocalTransport(spec, cfg.name, sinks=[_PipeSink(conn, lock, wanted)])
        sim = SimDriver(spec, cfg, transport, max_policy_lag=1)
        commander = CommanderDriver(spec, cfg, transport, inline=True)
        connect(transport, sims=[sim], commander=commander)
        stop = threading.Event()
        first = conn.recv()
        if first == _STOP:
            return
        wanted.update(first)

        def read() -> None:  # the parent's messages, into this process's transport
            while True:
                msg = conn.recv()
                if msg == _STOP:
                    break
                name, data, sender, parts = msg
                transport.publish(_BY_NAME[name], data, sender=sender, **parts)
            stop.set()

        threading.Thread(target=read, name="from-learner", daemon=True).start()
        while not stop.is_set():
            if sim.wait_ready(stop, 0.1):
                sim.step()
        final = {  # what the run's summary reads: counters, the board, the backend's state
            "controller": dict(sim.worker.controller.counters),
            "sim": dict(sim.counters),
            "commander": commander.state_dict(),
        }
        with lock:
            conn.send((_DONE, final))
    except BaseException:  # reported to the parent, which raises it
        with lock:
            conn.send((_ERROR, traceback.format_exc()))
    finally:
        if commander is not None:
            commander.close()


class SimProcess:
    """The parent's end: starts the child (a fresh interpreter: its imports take about a
    second, so start it first and build the rest meanwhile), then, on :meth:`attach`, forwards
    POLICY and STATS to it and publishes what it sends on the parent's transport (from a reader
    thread). Attach before the learner publishes its first policy. :attr:`failed` is set when
    the child dies or raises."""

    def __init__(self, cfg: TrainConfig):
        ctx = mp.get_context("spawn")  # a clean interpreter: no forked OpenMP or torch state
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_child_main, args=(cfg, child), daemon=True,
                                name="dagcraft-sim-0")  # fmt: skip
        self.proc.start()
        child.close()
        self.transport: LocalTransport | None = None
        self._lock = threading.Lock()
        self.failed = threading.Event()
        self.error: str | None = None
        self.done = threading.Event()
        self.final: dict = {}
        """The child's state at its end: its options controller's and sim driver's counters,
        and its commander driver's ``state_dict`` (counters, the backend's, the board's)."""
        self._reader: threading.Thread | None = None

    def attach(self, transport: LocalTransport) -> None:
        """Join the child to ``transport``, whose learner and sinks are wired: the child is told
        which topics anyone reads here (the learner's ROLLOUT and what the sinks record)."""
        self.transport = transport
        wanted = {t.name for t in topics.TOPICS if t not in TO_CHILD and transport.wants(t)}
        wanted.add(topics.ROLLOUT.name)
        try:
            with self._lock:
                self.conn.send(wanted)
        except OSError as exc:
            self.error = f"the sim process ended before it started ({exc!r})"
            self.failed.set()
        for topic in TO_CHILD:
            transport.subscribe(topic, self._forwarder(topic))
        self._reader = threading.Thread(target=self._read, name="from-sim", daemon=True)
        self._reader.start()

    def _forwarder(self, topic: topics.Topic):
        def send(data: Any) -> None:
            if self.failed.is_set() or self.done.is_set():
                return
            try:
                with self._lock:
                    self.conn.send((topic.name, data, "learner", {}))
            except OSError as exc:  # the child is gone (BrokenPipeError): the next step raises
                self.error = self.error or f"the sim process ended without a word ({exc!r})"
                self.failed.set()

        return send

    def _read(self) -> None:
        try:
            while True:
                msg = self.conn.recv()
                if msg[0] == _DONE:
                    self.final = msg[1]
                    self.done.set()
                    return
                if msg[0] == _ERROR:
                    self.error = msg[1]
                    self.failed.set()
                    return
                name, data, sender, parts = msg
                self.transport.publish(_BY_NAME[name], data, sender=sender, **parts)
        except (EOFError, OSError) as exc:
            if not self.done.is_set():
                self.error = f"the sim process ended without a word ({exc!r})"
                self.failed.set()

    def check(self) -> None:
        """RuntimeError with the child's traceback when it failed."""
        if self.failed.is_set():
            raise RuntimeError(f"the sim process failed:\n{self.error}")

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the child after its rollout in collection (not trained on), and join it."""
        if self.proc.is_alive() and not self.failed.is_set():
            with self._lock, contextlib.suppress(BrokenPipeError, OSError):
                self.conn.send(_STOP)
            if self._reader is not None:  # never attached: the child stops without a word
                self.done.wait(timeout_s)
        self.proc.join(timeout_s)
        if self.proc.is_alive():
            log.warning("the sim process did not stop in %.0f s: terminating it", timeout_s)
            self.proc.terminate()
            self.proc.join(5)
        if self._reader is not None:
            self._reader.join(5)
        self.conn.close()
