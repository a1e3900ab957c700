"""The commander's core: answers option requests, deduplicating identical states (6.3.3).

A backend decides for one *state*; this core groups the envs of a request batch by state
(inventory, current options, triggers), asks once per distinct state and broadcasts the
decision. Plain Python: the commander service (and the in-process trainer) call it.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from dagcraft.contracts import Answer, Decision, Source, State
from dagcraft.services.commander.oracle import OraclePlanner
from dagcraft.world import WorldSpec


class Backend(Protocol):
    name: str

    def decide(self, states: list[State]) -> list[Decision]: ...


class OracleBackend:
    name = "oracle"
    fast = True  # a table lookup: answered inline, no queue

    def __init__(self, spec: WorldSpec):
        self.planner = OraclePlanner(spec)

    def decide(self, states: list[State]) -> list[Decision]:
        plans = self.planner.plan(np.array([s.bits for s in states], np.intp))
        return [Decision(tuple(int(o) for o in p), Source.ORACLE) for p in plans]


class FakeBackend:
    """Scripted decisions for tests: a function of the state, or a fixed answer."""

    name = "fake"

    def __init__(self, spec: WorldSpec, script=None):
        self.spec = spec
        self.script = script
        self.calls: list[State] = []

    def decide(self, states: list[State]) -> list[Decision]:
        self.calls.extend(states)
        out = []
        for s in states:
            opts = self.script(s) if callable(self.script) else self.script
            out.append(
                Decision(tuple(opts) if opts is not None else s.options, Source.LLM, "scripted")
            )
        return out


class Commander:
    """Groups a request batch by state, asks the backend once per distinct state."""

    def __init__(self, spec: WorldSpec, backend: Backend, *, dedup_triggers: bool = False):
        self.spec = spec
        self.backend = backend
        # The oracle ignores options and triggers; an LLM prompt contains them, so by default
        # they are part of the state key (dedup_triggers=False keeps them).
        self.key_on_inventory_only = backend.name == "oracle" or dedup_triggers
        self.counters = {"requests": 0, "states": 0}

    def _group(self, bits, options, triggers, ages) -> dict[State, list[int]]:
        """The distinct states of a request batch and the rows of each."""
        keys: dict[State, list[int]] = {}
        for i in range(len(bits)):
            if self.key_on_inventory_only:
                st = State(int(bits[i]), (), ())
            else:
                st = State(int(bits[i]), tuple(int(o) for o in options[i]), tuple(int(t) for t in triggers[i]),
                           tuple(int(a) for a in ages[i]) if ages is not None else ())  # fmt: skip
            keys.setdefault(st, []).append(i)
        return keys

    def _part(self, decided, keys, env_ids, request_ids) -> Answer:
        """The Answer for the rows of the ``decided`` (state, decision) pairs, in request order."""
        n = len(env_ids)
        out = np.empty((n, self.spec.n_agents), np.intp)
        src = np.empty(n, np.int8)
        rows: list[int] = []
        for st, dec in decided:
            out[keys[st]] = dec.options
            src[keys[st]] = dec.source
            rows += keys[st]
        env_ids, request_ids = np.asarray(env_ids), np.asarray(request_ids)
        if len(rows) == n:  # the whole batch
            return Answer(env_ids, request_ids, out, src, len(decided))
        r = np.sort(np.asarray(rows, np.intp))
        return Answer(env_ids[r], request_ids[r], out[r], src[r], len(decided))

    def answer(self, env_ids, request_ids, bits, options, triggers, ages=None) -> Answer:
        """One Answer for the whole batch (rows in request order)."""
        self.counters["requests"] += len(env_ids)
        keys = self._group(bits, options, triggers, ages)
        states = list(keys)
        decisions = self.backend.decide(states)
        self.counters["states"] += len(states)
        return self._part(list(zip(states, decisions, strict=True)), keys, env_ids, request_ids)

    def answer_parts(self, env_ids, request_ids, bits, options, triggers, ages=None):
        """The batch's answers in parts, each yielded as soon as it is decided: first every
        state the backend answers without a query (its ``peek``: an LLM's prompt cache), then
        one part per remaining state. A slow backend's service publishes each part, so an env
        waits for its own state's query only, not for the whole batch's."""
        self.counters["requests"] += len(env_ids)
        keys = self._group(bits, options, triggers, ages)
        self.counters["states"] += len(keys)
        peek = getattr(self.backend, "peek", None)
        known = {st: peek(st) for st in keys} if peek is not None else {}
        hits = [(st, d) for st, d in known.items() if d is not None]
        if hits:
            yield self._part(hits, keys, env_ids, request_ids)
        for st in keys:
            if known.get(st) is None:
                yield self._part([(st, self.backend.decide([st])[0])], keys, env_ids, request_ids)


def make_backend(name: str, spec: WorldSpec, cfg=None) -> Backend:
    """The option backend ``name``; LLM backends (hf, ollama, openai) take their settings from
    the ``TrainConfig`` ``cfg``."""
    if name == "oracle":
        return OracleBackend(spec)
    if name == "fake":
        return FakeBackend(spec)
    if name in ("hf", "ollama", "openai"):
        from dagcraft.config import TrainConfig
        from dagcraft.services.commander import llm

        cfg = cfg or TrainConfig()
        client = llm.client_from_config(dataclasses.replace(cfg.commander, backend=name))
        return llm.LLMBackend(spec, client, llm.settings_from_config(cfg))
    raise ValueError(f"unknown commander backend {name!r}")


def make_weights_asker(cfg):
    """The Mixing Board's ``ask`` for an LLM commander config (None for scripted/none)."""
    if cfg.commander.backend not in ("hf", "ollama", "openai"):
        return None
    from dagcraft.services.commander import llm

    return llm.WeightsAsker(llm.client_from_config(cfg.commander), cfg.commander.timeout_s)
