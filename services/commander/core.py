"""The commander's core: backends, and the dedup of identical states (6.3.3).

A backend decides for one *state*; :class:`Commander` groups the envs of a request batch by
state (inventory, current options, triggers), asks once per distinct state and broadcasts the
decision. :class:`Backend` is the contract every backend fulfils (the oracle, the scripted
weights, the test fake, every LLM): each optional capability has a default here, so callers
never probe (``tests/test_backend_contract.py`` runs every backend through it). Plain Python.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
from typing import Any

import numpy as np

from dagcraft.contracts import Answer, Decision, QueryRecord, Source, State
from dagcraft.services.commander.mixing.report import target_depths, weight_key
from dagcraft.services.commander.oracle import OraclePlanner
from dagcraft.world import WorldSpec


class Backend:
    """What a commander backend is. Subclasses set the class attributes that describe them and
    implement the capabilities they have:

    - ``options``: :meth:`decide` (HRL assignments), and :meth:`peek` if it can answer some
      states without work (an LLM's prompt cache);
    - ``weights``: :meth:`ask_weights` / :meth:`forget_weights` (the Mixing Board's queries).

    Everything else has a working default: no aliases kept beyond ``display_names``, no query
    records, no counters, nothing to close.
    """

    name = "backend"
    model = ""
    fast = False
    """Answers in microseconds: the commander answers it inline (no queue, no thread)."""
    options = False
    """Decides option assignments (:meth:`decide`)."""
    weights = False
    """Answers the Mixing Board's weight queries (:meth:`ask_weights`)."""
    inventory_only = False
    """Its decisions depend on the inventory alone: the commander dedups on the inventory."""
    records_queries = False
    """It logs its own queries (:meth:`drain_records`); else the commander logs one summary
    record per answer."""

    def __init__(self, spec: WorldSpec):
        self.spec = spec
        self.display_names: dict[str, str] = dict(spec.display_names)
        self.counters: dict[str, int] = {}

    def decide(self, states: list[State]) -> list[Decision]:
        """One decision per state, in order."""
        raise NotImplementedError(f"commander backend {self.name!r} does not decide options")

    def peek(self, state: State) -> Decision | None:
        """The decision for ``state`` if it costs nothing (a cache hit), else None."""
        return None

    def ask_weights(self, prompt: str) -> tuple[str, bool]:
        """The reply text to a Mixing Board situation report, and whether it came from a cache.
        Raises on failure (the board's bridge retries)."""
        raise NotImplementedError(f"commander backend {self.name!r} does not answer weights")

    def forget_weights(self, prompt: str) -> None:
        """Drop a cached reply to ``prompt`` (the board could not parse it)."""

    def set_alias(self, target: str, display: str) -> None:
        """Show ``target`` under ``display`` in prompts and replies from now on (7.4.3)."""
        self.display_names[target] = display

    def drain_records(self) -> list[QueryRecord]:
        """The query records since the last call (``records_queries`` backends)."""
        return []

    def close(self) -> None:
        """Persist what should outlive the run and release clients."""

    def state_dict(self) -> dict[str, Any]:
        """What a resumed run needs from the backend (checkpointed with the learner's part, in
        process): the counters, the display names and, for a backend with a prompt cache
        (``self.cache``, whose ``data`` maps keys to replies in LRU order, as the LLM
        backend's), the cached replies. Subclasses add their own state."""
        # a backend answering on another thread (the LLM's, behind the board's bridge) guards
        # its cache with ``_lock``: copy under it
        with getattr(self, "_lock", None) or contextlib.nullcontext():
            state: dict[str, Any] = {"counters": dict(self.counters),
                                     "display_names": dict(self.display_names)}  # fmt: skip
            cache = getattr(self, "cache", None)
            if cache is not None:
                state["cache"] = copy.deepcopy(list(cache.data.items()))
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`. Cached replies are put back in their LRU order, after
        whatever the backend loaded itself (a persisted cache file keeps its other entries)."""
        with getattr(self, "_lock", None) or contextlib.nullcontext():
            self.counters.update(state.get("counters", {}))
            self.display_names.update(state.get("display_names", {}))
            cache = getattr(self, "cache", None)
            if cache is not None:
                for key, value in copy.deepcopy(state.get("cache", [])):
                    cache.put(key, value)


class OracleBackend(Backend):
    """The DAG oracle: a table lookup over inventories (the thesis's programmed commander)."""

    name = "oracle"
    fast = True
    options = True
    inventory_only = True  # the plan is a function of the inventory

    def __init__(self, spec: WorldSpec):
        super().__init__(spec)
        self.planner = OraclePlanner(spec)

    def decide(self, states: list[State]) -> list[Decision]:
        plans = self.planner.plan(np.array([s.bits for s in states], np.intp))
        return [Decision(tuple(int(o) for o in p), Source.ORACLE) for p in plans]


class FakeBackend(Backend):
    """Scripted decisions for tests: a function of the state, or a fixed answer (None keeps
    the agents' options)."""

    name = "fake"
    options = True

    def __init__(self, spec: WorldSpec, script=None):
        super().__init__(spec)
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


class RandomFeasibleBackend(Backend):
    """A commander without judgement: for each state, each agent gets an option drawn uniformly
    among the DAG-feasible options it is responsible for (traps included; IDLE only when
    nothing else is feasible). The baseline that shows whether a commander's choices matter."""

    name = "random"
    fast = True
    options = True

    def __init__(self, spec: WorldSpec, seed: int = 0):
        super().__init__(spec)
        self.rng = np.random.default_rng(seed)
        n = 1 << len(spec.items)
        # per inventory and agent: the feasible options it may take (IDLE when none)
        self.choices = [[[o.index for o in spec.options if not o.is_idle and a in o.agents
                          and spec.option_feasible(o.index, bits)] or [spec.idle_index]
                         for a in range(spec.n_agents)] for bits in range(n)]  # fmt: skip

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        if "rng" in state:
            self.rng.bit_generator.state = state["rng"]

    def decide(self, states: list[State]) -> list[Decision]:
        out = []
        for st in states:
            row = self.choices[st.bits]
            opts = tuple(int(c[self.rng.integers(len(c))]) for c in row)
            out.append(Decision(opts, Source.ORACLE, "random feasible"))
        return out


class ScriptedWeights(Backend):
    """The Mixing Board's programmed commander: a fixed priority hierarchy from the DAG, so the
    loop runs with no LLM. A target's logit is ``max(top - step * depth, 0)``
    (:func:`target_depths`), so deeper targets get lower logits than their prerequisites, and
    a target that serves nothing the goal needs (a trap) gets ``-top``, the lowest. In the default world (top 3,
    step 0.5, tau 0.5) the softmax weights are about 2.42 for each root target, 0.89 one layer
    down, 0.33 two down, ...: the thesis's Qwen profile (wood = stone 2.33, workbench 1.51,
    iron 0.38). The reply is rendered as JSON under the current display names, so it goes
    through the same parsing as an LLM's."""

    name = "scripted"
    fast = True
    weights = True
    records_queries = True

    def __init__(self, spec: WorldSpec, top: float = 3.0, step: float = 0.5):
        super().__init__(spec)
        honest = np.maximum(top - step * target_depths(spec).astype(np.float64), 0.0)
        useful = np.array([any(s in spec.goal_relevant for s in t.subtasks) for t in spec.targets])
        self.logits = np.where(useful, honest, -top)  # a trap: the lowest priority there is
        self.calls = 0
        self._records: list[QueryRecord] = []

    def scripted_logits(self) -> tuple[np.ndarray, str]:
        """The fixed logits (one per target) and a reasoning line."""
        return self.logits.copy(), "Scripted DAG hierarchy: prerequisites before what they unlock."

    def ask_weights(self, prompt: str) -> tuple[str, bool]:
        self.calls += 1
        logits, reasoning = self.scripted_logits()
        reply: dict[str, Any] = {"reasoning": reasoning}
        for t in self.spec.targets:
            reply[weight_key(self.display_names[t.name])] = round(float(logits[t.index]), 6)
        text = json.dumps(reply)
        self._records.append(QueryRecord("weights", self.name, prompt=prompt, raw_reply=text))
        return text, False

    def drain_records(self) -> list[QueryRecord]:
        out, self._records = self._records, []
        return out

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "calls": self.calls}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.calls = state.get("calls", self.calls)


class Commander:
    """Groups a request batch by state, asks the backend once per distinct state."""

    def __init__(self, spec: WorldSpec, backend: Backend, *, dedup_triggers: bool = False):
        if not backend.options:
            raise ValueError(f"commander backend {backend.name!r} does not decide options")
        self.spec = spec
        self.backend = backend
        # The oracle ignores options and triggers; an LLM prompt contains them, so by default
        # they are part of the state key (dedup_triggers=False keeps them).
        self.key_on_inventory_only = backend.inventory_only or dedup_triggers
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
        known = {st: self.backend.peek(st) for st in keys}
        hits = [(st, d) for st, d in known.items() if d is not None]
        if hits:
            yield self._part(hits, keys, env_ids, request_ids)
        for st in keys:
            if known[st] is None:
                yield self._part([(st, self.backend.decide([st])[0])], keys, env_ids, request_ids)


BACKENDS = ("oracle", "random", "fake", "scripted", "hf", "ollama", "openai")


def make_backend(name: str, spec: WorldSpec, cfg=None) -> Backend:
    """The backend ``name``; LLM backends (hf, ollama, openai) take their settings from the
    ``TrainConfig`` ``cfg``."""
    if name == "oracle":
        return OracleBackend(spec)
    if name == "fake":
        return FakeBackend(spec)
    if name == "random":
        return RandomFeasibleBackend(spec, seed=cfg.seed + 7 if cfg is not None else 0)
    if name == "scripted":
        if cfg is not None and cfg.commander.scripted_policy == "frontier":
            from dagcraft.services.commander.mixing.policy import FrontierWeights

            return FrontierWeights(spec)
        return ScriptedWeights(spec)
    if name in ("hf", "ollama", "openai"):
        from dagcraft.config import TrainConfig
        from dagcraft.services.commander import llm

        cfg = cfg or TrainConfig()
        client = llm.client_from_config(dataclasses.replace(cfg.commander, backend=name))
        return llm.LLMBackend(spec, client, llm.settings_from_config(cfg))
    raise ValueError(f"unknown commander backend {name!r} (one of {', '.join(BACKENDS)})")
