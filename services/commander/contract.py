"""The commander backend contract as a check anyone can run on a backend, in the spirit of
PettingZoo's ``parallel_api_test``: ``backend_contract_test(backend, spec)`` raises
``AssertionError`` naming the first broken promise. The project's tests run it on every
backend it ships (``tests/test_backend_contract.py``); a user's own backend can run it too.

What it checks (see :class:`~dagcraft.services.commander.core.Backend`):

- the descriptive attributes have their types, and a backend offers options or weights;
- ``decide`` returns one well-formed Decision per state, in order, for any inventory the world
  can reach and for an empty list; ``peek`` returns None or the decision ``decide`` gives;
  an ``inventory_only`` backend ignores options and triggers;
- ``ask_weights`` returns (text, cached) whose text parses into one logit per target under
  the current display names, before and after a rename (``set_alias``), and
  ``forget_weights`` is harmless;
- a capability a backend does not declare raises NotImplementedError;
- ``drain_records`` returns QueryRecords (some, once asked, for a ``records_queries``
  backend) and empties; ``counters`` maps names to ints; ``close`` may be called twice.
"""

from __future__ import annotations

import itertools
import random

from dagcraft.contracts import Decision, QueryRecord, Source, State, Trigger
from dagcraft.services.commander.core import Backend
from dagcraft.services.commander.mixing.report import parse_weights_reply, situation_report
from dagcraft.world import WorldSpec


def sample_states(spec: WorldSpec, n: int = 12, seed: int = 0) -> list[State]:
    """``n`` states over reachable inventories (from none to all), with random current
    options and triggers; the first is the empty inventory after a reset."""
    rng = random.Random(seed)
    reachable = sorted(spec.reachable_inventories(), key=lambda b: (bin(b).count("1"), b))
    picks = [reachable[0], reachable[-1], *rng.sample(reachable, min(n - 2, len(reachable)))]
    out = [State(reachable[0], spec.initial_option_indices, (Trigger.RESET,) * spec.n_agents)]
    for bits in picks[: n - 1]:
        opts = tuple(rng.randrange(len(spec.options)) for _ in range(spec.n_agents))
        trig = tuple(rng.choice(list(Trigger)[:3]) for _ in range(spec.n_agents))
        out.append(State(bits, opts, trig))
    return out


def _check_decisions(spec: WorldSpec, states: list[State], decisions) -> None:
    assert isinstance(decisions, list), f"decide returned {type(decisions).__name__}, not list"
    assert len(decisions) == len(states), f"{len(decisions)} decisions for {len(states)} states"
    for st, dec in zip(states, decisions, strict=True):
        assert isinstance(dec, Decision), f"decide returned a {type(dec).__name__}"
        assert len(dec.options) == spec.n_agents, f"{dec.options} is not one option per agent"
        for o in dec.options:
            assert -1 <= int(o) < len(spec.options), f"option {o} out of range for {st}"
        assert int(dec.source) in {s.value for s in Source}, f"unknown source {dec.source}"
        assert isinstance(dec.reasoning, str)


def backend_contract_test(
    backend: Backend, spec: WorldSpec, *, states: list[State] | None = None
) -> None:
    """Run every check of the module docstring on ``backend`` (for world ``spec``)."""
    assert isinstance(backend, Backend), "a backend subclasses commander.core.Backend"
    assert isinstance(backend.name, str) and backend.name, "a backend has a non-empty name"
    assert isinstance(backend.model, str)
    for flag in ("fast", "options", "weights", "inventory_only", "records_queries"):
        assert isinstance(getattr(backend, flag), bool), f"{flag} must be a bool"
    assert backend.options or backend.weights, "a backend offers options, weights or both"
    states = states or sample_states(spec)
    asked = False

    if backend.options:
        assert backend.decide([]) == [], "decide([]) is []"
        decisions = backend.decide(states)
        asked = True
        _check_decisions(spec, states, decisions)
        for st, dec in zip(states, decisions, strict=True):
            peeked = backend.peek(st)
            assert peeked is None or isinstance(peeked, Decision), "peek returns None or a Decision"
            if peeked is not None:
                assert tuple(peeked.options) == tuple(dec.options), f"peek({st}) != decide"
        if backend.inventory_only:
            st = states[-1]
            other = State(st.bits, tuple(reversed(st.options)), (Trigger.STALE,) * spec.n_agents)
            (a,), (b,) = backend.decide([st]), backend.decide([other])
            assert tuple(a.options) == tuple(b.options), "inventory_only, yet options mattered"
    else:
        try:
            backend.decide(states[:1])
        except NotImplementedError:
            pass
        else:
            raise AssertionError("a backend without options must raise NotImplementedError")

    if backend.weights:
        completion = {s.name: 0.3 for s in spec.subtasks}
        target = spec.targets[-1].name
        for names in ({}, {target: "Zylorg"}):
            for t, d in names.items():
                backend.set_alias(t, d)
            display = {**backend.display_names, **names}
            prompt = situation_report(
                spec, trigger="plateau (contract test)", completion=completion, td_mean=0.1,
                td_var=0.2, weights=[1.0] * len(spec.targets), memory=[], display_names=display,
            )  # fmt: skip
            reply = backend.ask_weights(prompt)
            asked = True
            assert isinstance(reply, tuple) and len(reply) == 2, "ask_weights -> (text, cached)"
            text, cached = reply
            assert isinstance(text, str) and isinstance(cached, bool)
            parsed = parse_weights_reply(text, spec, display)
            assert len(parsed.logits) == len(spec.targets)
            backend.forget_weights(prompt)
        backend.set_alias(target, spec.display_names[target])
    else:
        try:
            backend.ask_weights("a situation report")
        except NotImplementedError:
            pass
        else:
            raise AssertionError("a backend without weights must raise NotImplementedError")

    records = backend.drain_records()
    assert isinstance(records, list) and all(isinstance(r, QueryRecord) for r in records)
    if backend.records_queries and asked:
        assert records, "a records_queries backend records what it was asked"
    assert backend.drain_records() == [], "drain_records empties the records"
    assert all(
        isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool)
        for k, v in backend.counters.items()
    ), "counters map names to ints"
    for target, display in itertools.islice(spec.display_names.items(), 1):
        backend.set_alias(target, display)  # setting the current name is harmless
    backend.close()
    backend.close()
