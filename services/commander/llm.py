"""LLM commanders: chat clients (Ollama, a local transformers model, any OpenAI-compatible
endpoint) behind one :class:`LLMBackend` that turns states into validated, DAG-feasible options.

The pieces, each replaceable:

- a :class:`ChatClient` sends a chat and a :class:`ReplyFormat` (the reply's fields: free text,
  a choice among names, a number) and returns the raw reply text. Ollama and OpenAI-compatible
  servers get the format as a JSON schema; the local model decodes under it (``hf.py``).
- :class:`LLMBackend` (the commander's ``Backend``) renders the thesis's prompts, answers from its
  LRU cache when the canonical prompt was seen (6.3.3/5.7), otherwise asks the client, parses
  and validates the reply (``replies.py``), makes one repair attempt quoting the error, and falls
  back (previous options or the oracle's, per setting) when that fails too. A backend that keeps
  failing (connection refused, timeouts, 5xx) opens a :class:`CircuitBreaker`: queries fall back
  at once until its exponentially growing cool-down ends, then one trial query closes it again.
  Nothing here raises into the training loop: every failure is counted and recorded.

Every backend call, cache hit and fallback is kept as a :class:`QueryRecord` that the commander
service publishes as a ``CommanderQueryLog`` message (and so lands in the MCAP recording).
API keys are read from the environment at call time and never stored in a record or message.
A reply is made valid UTF-8 where it comes in (``QueryRecord.set_reply``: a lone surrogate, what
a server's ``"\\udcff"`` escape decodes to, becomes U+FFFD), so what is parsed, cached, sent back
in a repair turn and recorded is text; the original is kept losslessly as the record's bytes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from dagcraft.config import CommanderConfig
from dagcraft.contracts import Decision, QueryRecord, Source, State
from dagcraft.services.commander import prompts
from dagcraft.services.commander.core import Backend
from dagcraft.services.commander.oracle import oracle_plan
from dagcraft.services.commander.replies import ParsedReply, ReplyError, parse_assignment
from dagcraft.services.commander.scaffolds import checklist, weights_check
from dagcraft.text import clean_text, clean_tree
from dagcraft.world import WorldSpec

log = logging.getLogger("dagcraft.commander.llm")

TEXT, CHOICE, NUMBER = "text", "choice", "number"
CHECKLIST, WCHECK, STATUSES, PLANNED = "checklist", "wcheck", "statuses", "planned"
"""Fields the hf decoder writes as a scaffold (``commander.scaffold``; ``scaffolds.py``):
reasoning (to a schema-driven server a plain string) and an option the plan trace chose (a
choice)."""
SCAFFOLDS = ("off", "named", "plan", "walk")


class BackendError(RuntimeError):
    """The backend could not answer (refused, timed out, HTTP error): counts toward the breaker."""


@dataclass(frozen=True)
class ReplyFormat:
    """The reply's JSON fields in order: (key, kind, choices) with kind text/choice/number."""

    fields: tuple[tuple[str, str, tuple[str, ...]], ...]

    def schema(self) -> dict:
        props = {}
        for key, kind, choices in self.fields:
            if kind in (CHOICE, PLANNED):
                props[key] = {"type": "string", "enum": list(choices)}
            elif kind == NUMBER:
                props[key] = {"type": "number"}
            else:
                props[key] = {"type": "string"}
        return {"type": "object", "properties": props, "required": [f[0] for f in self.fields]}


def constrained_segments(fmt: ReplyFormat, text_tokens: int) -> list:
    """The :class:`~dagcraft.services.commander.hf.ConstrainedDecoder` template of a reply
    format: literal keys, free text (up to ``text_tokens``), a choice of names, or a number."""
    from dagcraft.services.commander.hf import Segment

    segs: list = []
    scaffolded: set[str] = set()  # keys whose numbers a statuses scaffold writes
    for i, (key, kind, choices) in enumerate(fmt.fields):
        sep = "{" if i == 0 else ", "
        if kind in (CHECKLIST, WCHECK, STATUSES):
            segs += [Segment("literal", f'{sep}"{key}": "'), Segment(kind, items=choices),
                     Segment("literal", '"')]  # fmt: skip
            if kind == STATUSES:
                scaffolded.update(choices)
        elif kind == NUMBER and key in scaffolded:
            segs += [Segment("literal", f'{sep}"{key}": '), Segment("copy", value=key)]
        elif kind == PLANNED:  # the option the plan trace gave this agent
            segs += [Segment("literal", f'{sep}"{key}": "'),
                     Segment("copy", value=key, value_end='"')]  # fmt: skip
        elif kind == TEXT:
            segs += [Segment("literal", f'{sep}"{key}": "'),
                     Segment("text", max_tokens=text_tokens), Segment("literal", '"')]  # fmt: skip
        elif kind == CHOICE:
            segs += [Segment("literal", f'{sep}"{key}": "'),
                     Segment("choice", choices=tuple(c + '"' for c in choices))]  # fmt: skip
        else:
            segs += [Segment("literal", f'{sep}"{key}": '), Segment("number", max_tokens=6)]
    segs.append(Segment("literal", "}"))
    return segs


def assignment_format(spec: WorldSpec, *, reflection: bool, bits: int | None = None,
                      scaffold: str = "off", copy_needs: bool = False) -> ReplyFormat:  # fmt: skip
    """The assignment reply; with ``bits`` the choices are only the DAG-feasible options; with
    ``scaffold`` ``named`` the dag_check is the world's checklist (hf: names fixed, counts
    chosen), with ``plan`` the allocation trace follows and the options are the trace's, with
    ``walk`` the goal's needs come before that trace."""
    if scaffold not in SCAFFOLDS:
        raise ValueError(f"scaffold must be one of {', '.join(SCAFFOLDS)}, got {scaffold!r}")
    fields = []
    for key in prompts.reply_keys(spec, reflection=reflection):
        if key.startswith("agent_"):
            names = tuple(
                o.name for o in spec.options if bits is None or spec.option_feasible(o.index, bits)
            )
            fields.append((key, PLANNED if scaffold in ("plan", "walk") else CHOICE, names))
        elif scaffold != "off" and key == prompts.DAG_CHECK:
            check = checklist(spec, plan=scaffold == "plan", walk=scaffold == "walk",
                              copy_needs=copy_needs)  # fmt: skip
            fields.append((key, CHECKLIST, (check,)))
        else:
            fields.append((key, TEXT, ()))
    return ReplyFormat(tuple(fields))


class ChatClient:
    """A chat endpoint: :meth:`complete` sends a chat and the reply's format, returns the raw
    reply text (raising on failure: the backend counts it toward its breaker)."""

    name = "client"
    model = ""

    def complete(self, messages: list[dict], fmt: ReplyFormat, timeout_s: float) -> str:
        raise NotImplementedError

    def close(self) -> None:
        """Release connections (default: nothing to release)."""


# ---- settings ----------------------------------------------------------------------------------


@dataclass
class LLMSettings:
    """How the LLM backend asks and what it does when an answer is unusable (from
    ``CommanderConfig``; defaults in parentheses)."""

    reflection: bool = True
    stale_steps: int = 150
    fallback: str = "previous"  # "previous" | "oracle"
    repair: bool = True
    constrain: str = "names"  # "names" | "feasible" (hf/ollama/openai schema choices)
    scaffold: str = "off"  # hf: "named" | "plan" | "walk": the reasoning as the data's checklists
    weights_dag: bool = True  # a weight query's chat starts with the DAG's system turn
    weights_check: bool = False  # a weights reply starts with the facts checklist (dag_check)
    weights_check_status: bool = False  # ... with each target's verdict after its facts
    scaffold_needs: str = "choose"  # "copy": a need's count repeats the item's own line
    timeout_s: float = 30.0
    cache_size: int = 4096
    cache_path: str | None = None
    cache_invalid: bool = True
    breaker_failures: int = 3
    breaker_cooldown_s: float = 5.0
    breaker_max_cooldown_s: float = 300.0


# ---- cache and breaker -------------------------------------------------------------------------


class PromptCache:
    """LRU of canonical prompt -> validated reply (options by name, reasoning). Only valid
    replies are cached, so a failure is asked again later. ``save``/``load`` persist it as JSON
    (keys are SHA-256 of the prompt, so the file holds no prompt text)."""

    def __init__(self, size: int = 4096, path: str | Path | None = None):
        self.size = size
        self.path = Path(path) if path else None
        self.data: OrderedDict[str, dict] = OrderedDict()
        self.hits = self.misses = 0
        if self.path is not None and self.path.exists():
            self.load(self.path)

    @staticmethod
    def key(model: str, messages: list[dict]) -> str:
        blob = json.dumps([model, messages], sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()

    def get(self, key: str) -> dict | None:
        hit = self.data.get(key)
        if hit is None:
            self.misses += 1
            return None
        self.hits += 1
        self.data.move_to_end(key)
        return hit

    def put(self, key: str, value: dict) -> None:
        if self.size <= 0:
            return
        self.data[key] = value
        self.data.move_to_end(key)
        while len(self.data) > self.size:
            self.data.popitem(last=False)

    def save(self, path: str | Path | None = None) -> None:
        target = Path(path or self.path) if (path or self.path) else None
        if target is None:
            return
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_text(json.dumps(list(self.data.items())))
        os.replace(tmp, target)

    def load(self, path: str | Path) -> None:
        try:
            # a file is text from outside: bad bytes and "\udcff" escapes made valid UTF-8
            items = clean_tree(json.loads(clean_text(Path(path).read_bytes())))
            for k, v in items:
                if (
                    isinstance(k, str)
                    and isinstance(v, dict)
                    and (isinstance(v.get("options"), list) or isinstance(v.get("text"), str))
                ):
                    self.put(k, v)
        except (OSError, ValueError, TypeError) as exc:
            log.warning("commander cache %s not loaded: %s", path, exc)


class CircuitBreaker:
    """Closed -> open after ``failures`` consecutive backend failures; open for a cool-down
    that doubles at each re-opening (up to ``max_cooldown_s``); then half-open: one trial
    call, which closes it on success or re-opens it on failure."""

    def __init__(self, failures: int = 3, cooldown_s: float = 5.0, max_cooldown_s: float = 300.0,
                 clock: Callable[[], float] = time.monotonic):  # fmt: skip
        self.failures, self.base, self.max = failures, cooldown_s, max_cooldown_s
        self.clock = clock
        self.consecutive = 0
        self.opened_at: float | None = None
        self.cooldown = cooldown_s
        self.opens = 0

    @property
    def state(self) -> str:
        if self.opened_at is None:
            return "closed"
        return "half-open" if self.clock() - self.opened_at >= self.cooldown else "open"

    def allow(self) -> bool:
        return self.state != "open"

    def success(self) -> None:
        self.consecutive = 0
        self.opened_at = None
        self.cooldown = self.base

    def failure(self) -> None:
        self.consecutive += 1
        if self.opened_at is not None:  # the half-open trial failed: back off further
            self.cooldown = min(self.cooldown * 2, self.max)
            self.opened_at = self.clock()
            self.opens += 1
        elif self.consecutive >= self.failures:
            self.opened_at = self.clock()
            self.opens += 1


# ---- the backend -------------------------------------------------------------------------------


@dataclass
class _Outcome:
    parsed: ParsedReply | None
    records: list[QueryRecord] = field(default_factory=list)


class LLMBackend(Backend):
    """The commander's backend for an LLM: see the module docstring. It answers both query
    kinds through the same machinery: option assignments (:meth:`decide`) and the Mixing
    Board's weights (:meth:`ask_weights`): one bounded prompt cache, one circuit breaker, one
    JSON extractor (``replies.json_objects``), one stream of query records."""

    options = True
    weights = True
    records_queries = True

    def __init__(self, spec: WorldSpec, client: ChatClient, settings: LLMSettings | None = None,
                 display_names: dict[str, str] | None = None):  # fmt: skip
        super().__init__(spec)
        self.client = client
        self.s = settings or LLMSettings()
        if self.s.fallback not in ("previous", "oracle"):
            raise ValueError(f"fallback must be 'previous' or 'oracle', got {self.s.fallback!r}")
        if self.s.constrain not in ("names", "feasible"):
            raise ValueError(f"constrain must be 'names' or 'feasible', got {self.s.constrain!r}")
        if self.s.scaffold not in SCAFFOLDS:
            raise ValueError(
                f"scaffold must be one of {', '.join(SCAFFOLDS)}, got {self.s.scaffold!r}"
            )
        self.name = client.name
        self.model = client.model
        self.display_names.update(display_names or {})
        self.cache = PromptCache(self.s.cache_size, self.s.cache_path)
        self.breaker = CircuitBreaker(
            self.s.breaker_failures, self.s.breaker_cooldown_s, self.s.breaker_max_cooldown_s
        )
        self.records: deque[QueryRecord] = deque(maxlen=10_000)
        self.counters = dict.fromkeys(
            ("decisions", "queries", "cache_hits", "parse_failures", "repairs", "repaired",
             "fallbacks", "backend_errors", "breaker_open_skips", "weight_queries",
             "model_decisions", "oracle_agree", "renamed_decisions", "renamed_fallbacks",
             "renamed_model_decisions", "renamed_oracle_agree"), 0,
        )  # fmt: skip
        self._lock = threading.Lock()

    # ---- option assignments (HRL) -------------------------------------------------------------
    def decide(self, states: list[State]) -> list[Decision]:
        with self._lock:
            return [self._scored(s, self._decide_one(s)) for s in states]

    def _scored(self, st: State, dec: Decision | None) -> Decision | None:
        """Count a decision the model's own reply made (not a fallback) and whether it equals
        the oracle's plan for the state (the label of the fine-tuning data): the in-loop
        counterpart of ``finetune eval``'s exact match. While an alias is in force (a
        semantic shift, 7.4.3) the same counts go to ``renamed_*`` as well, so a run can say
        whether the model kept deciding right under the new names."""
        if dec is None:
            return dec
        renamed = self.display_names != self.spec.display_names
        own = dec.source != Source.FALLBACK
        agree = own and tuple(dec.options) == oracle_plan(self.spec, st.bits)
        self.counters["model_decisions"] += own
        self.counters["oracle_agree"] += agree
        if renamed:
            self.counters["renamed_decisions"] += 1
            self.counters["renamed_fallbacks"] += not own
            self.counters["renamed_model_decisions"] += own
            self.counters["renamed_oracle_agree"] += agree
        return dec

    def peek(self, st: State) -> Decision | None:
        """The decision for ``st`` if the cache holds it (no query), else None (counted as
        nothing: ``decide`` asks later). The commander service answers these at once."""
        with self._lock:
            msgs = self._prompt(st)[2]
            key = PromptCache.key(self.client.model, msgs)
            if key not in self.cache.data:
                return None
            dec = self._cached(st, msgs, key)
            self.counters["decisions"] += dec is not None
            return self._scored(st, dec)

    def _prompt(self, st: State):
        ps = prompts.PromptState(st.bits, tuple(st.options) or self.spec.initial_option_indices,
                                 tuple(st.triggers) or (0,) * self.spec.n_agents)  # fmt: skip
        reflect = self.s.reflection and ps.stale
        msgs = prompts.messages(self.spec, ps, reflection=reflect, stale_steps=self.s.stale_steps,
                                display_names=self.display_names)  # fmt: skip
        return ps, reflect, msgs

    def _cached(self, st: State, msgs: list[dict], key: str) -> Decision | None:
        """The cache's decision for the prompt ``key`` if it holds a usable one."""
        hit = self.cache.get(key)
        if hit is None:
            return None
        idx = self.spec.option_index
        if not all(n in idx for n in hit["options"]):
            return None
        opts = tuple(idx[n] for n in hit["options"])
        if not all(self.spec.option_feasible(o, st.bits) for o in opts):
            return None
        self.counters["cache_hits"] += 1
        fell_back = bool(hit.get("fallback"))
        self.counters["fallbacks"] += fell_back
        self._record(QueryRecord("assignment", self.name, self.client.model,
                                 msgs[-1]["content"], cache_hit=True,
                                 reasoning=hit.get("reasoning", ""), fallback=fell_back,
                                 parsed_json=json.dumps(hit["options"])))  # fmt: skip
        # a cached fallback is still a fallback (the report counts those)
        source = Source.FALLBACK if fell_back else Source.CACHE
        return Decision(opts, source, hit.get("reasoning", ""))

    def _decide_one(self, st: State) -> Decision:
        self.counters["decisions"] += 1
        ps, reflect, msgs = self._prompt(st)
        key = PromptCache.key(self.client.model, msgs)
        dec = self._cached(st, msgs, key)
        if dec is not None:
            return dec
        if not self.breaker.allow():
            self.counters["breaker_open_skips"] += 1
            return self._fallback(st, msgs, "the backend's circuit breaker is open")
        out = self._ask(msgs, ps, reflect)
        for r in out.records:
            self._record(r)
        if out.parsed is None:
            err = out.records[-1].error if out.records else "no reply"
            dec = self._fallback(st, msgs, err, logged=True)
            if self.s.cache_invalid and err.startswith("invalid reply"):
                # the model answered, wrongly: at temperature 0 it answers this prompt the same
                # way next time, so its fallback is cached (a backend error is not: retried)
                names = [self.spec.options[o].name for o in dec.options]
                self.cache.put(
                    key, {"options": names, "reasoning": dec.reasoning, "fallback": True}
                )
            return dec
        names = [self.spec.options[o].name for o in out.parsed.options]
        self.cache.put(key, {"options": names, "reasoning": out.parsed.reasoning})
        return Decision(out.parsed.options, Source.LLM, out.parsed.reasoning)

    def _ask(self, msgs: list[dict], ps: prompts.PromptState, reflect: bool) -> _Outcome:
        fmt = assignment_format(
            self.spec,
            reflection=reflect,
            bits=ps.bits if self.s.constrain == "feasible" else None,
            scaffold=self.s.scaffold,
            copy_needs=self.s.scaffold_needs == "copy",
        )
        out = _Outcome(None)
        convo = list(msgs)
        attempts = 2 if self.s.repair else 1
        for attempt in range(1, attempts + 1):
            kind = "assignment" if attempt == 1 else "repair"
            rec = QueryRecord(
                kind, self.name, self.client.model, convo[-1]["content"], attempt=attempt
            )
            self.counters["queries"] += 1
            if attempt > 1:
                self.counters["repairs"] += 1
            t0 = time.perf_counter()
            try:
                raw = self.client.complete(convo, fmt, self.s.timeout_s)
                if not isinstance(raw, str):
                    raise BackendError(f"the client returned {type(raw).__name__}, not text")
            except Exception as exc:  # any client failure: counted, breaker, fallback
                rec.latency_s = time.perf_counter() - t0
                rec.error = f"backend error: {_describe(exc)}"
                self.counters["backend_errors"] += 1
                self.breaker.failure()
                out.records.append(rec)
                return out
            rec.latency_s = time.perf_counter() - t0
            raw = rec.set_reply(raw)  # valid UTF-8 from here on; the original kept as bytes
            self.breaker.success()
            try:
                parsed = parse_assignment(raw, self.spec, ps.bits)
            except ReplyError as exc:
                rec.error = f"invalid reply: {exc}"
                self.counters["parse_failures"] += 1
                out.records.append(rec)
                convo = [*convo, {"role": "assistant", "content": raw[:2000]},
                         {"role": "user", "content": prompts.repair_prompt(str(exc), self.spec)}]  # fmt: skip
                continue
            rec.parsed_json = parsed.as_json(self.spec)
            rec.reasoning = parsed.reasoning
            rec.repaired = attempt > 1
            if rec.repaired:
                self.counters["repaired"] += 1
            out.records.append(rec)
            out.parsed = parsed
            return out
        return out

    def _fallback(
        self, st: State, msgs: list[dict], reason: str, *, logged: bool = False
    ) -> Decision:
        self.counters["fallbacks"] += 1
        oracle = oracle_plan(self.spec, st.bits)
        if self.s.fallback == "oracle" or not st.options:
            opts = oracle
        else:  # keep each agent's option while it is still feasible, else the oracle's
            opts = tuple(o if self.spec.option_feasible(o, st.bits) else oracle[a]
                         for a, o in enumerate(st.options))  # fmt: skip
        if logged and self.records:
            self.records[-1].fallback = True
        else:
            self._record(QueryRecord("assignment", self.name, self.client.model,
                                     msgs[-1]["content"], error=reason, fallback=True))  # fmt: skip
        log_once(f"fallback: {reason[:80]}")
        return Decision(opts, Source.FALLBACK, f"fallback ({self.s.fallback}): {reason}")

    def _record(self, rec: QueryRecord) -> None:
        self.records.append(rec)

    def drain_records(self) -> list[QueryRecord]:
        with self._lock:
            out = list(self.records)
            self.records.clear()
        return out

    # ---- the Mixing Board's weight queries ----------------------------------------------------
    def ask_weights(self, prompt: str) -> tuple[str, bool]:
        """The reply to a situation report (5.4): the report as the user turn (after the DAG's
        system turn, ``weights_dag``: ``prompts.weights_messages``); the reply format
        is a reasoning string then one number per ``w_<display>`` key the report lists (read
        from the report itself, so aliases after a semantic shift apply). Cached by prompt
        (:meth:`forget_weights` drops a reply that did not parse); a failure raises
        :class:`BackendError` (the board's bridge retries) and counts toward the breaker."""
        msgs = self._weights_messages(prompt)
        with self._lock:
            key = PromptCache.key(self.client.model, msgs)
            hit = self.cache.get(key)
            if hit is not None and isinstance(hit.get("text"), str):
                self.counters["cache_hits"] += 1
                self._record(QueryRecord("weights", self.name, self.client.model, prompt,
                                         raw_reply=hit["text"], cache_hit=True))  # fmt: skip
                return hit["text"], True
            rec = QueryRecord("weights", self.name, self.client.model, prompt)
            if not self.breaker.allow():
                self.counters["breaker_open_skips"] += 1
                rec.error = "backend error: the circuit breaker is open"
                self._record(rec)
                raise BackendError("the backend's circuit breaker is open")
            try:
                fmt = weights_format(prompt, scaffold=self.s.scaffold != "off",
                                     spec=self.spec if self.s.weights_check else None,
                                     status=self.s.weights_check_status)  # fmt: skip
            except ValueError as exc:  # a report that does not list this world's targets
                rec.error = f"bad report: {exc}"
                self._record(rec)
                raise BackendError(rec.error) from None
            self.counters["queries"] += 1
            self.counters["weight_queries"] += 1
            t0 = time.perf_counter()
            try:
                raw = self.client.complete(msgs, fmt, self.s.timeout_s)
                if not isinstance(raw, str):
                    raise BackendError(f"the client returned {type(raw).__name__}, not text")
            except Exception as exc:  # counted, breaker, re-raised for the bridge's retry
                rec.latency_s = time.perf_counter() - t0
                rec.error = f"backend error: {_describe(exc)}"
                self.counters["backend_errors"] += 1
                self.breaker.failure()
                self._record(rec)
                raise BackendError(rec.error) from None
            rec.latency_s = time.perf_counter() - t0
            raw = rec.set_reply(raw)  # valid UTF-8 from here on; the original kept as bytes
            self.breaker.success()
            self._record(rec)
            self.cache.put(key, {"text": raw})
            return raw, False

    def _weights_messages(self, prompt: str) -> list[dict]:
        return prompts.weights_messages(self.spec, prompt, dag=self.s.weights_dag,
                                        display_names=self.display_names)  # fmt: skip

    def forget_weights(self, prompt: str) -> None:
        with self._lock:
            key = PromptCache.key(self.client.model, self._weights_messages(prompt))
            self.cache.data.pop(key, None)

    def close(self) -> None:
        if self.s.cache_path:
            self.cache.save()
        self.client.close()


_logged: set[str] = set()


def log_once(msg: str) -> None:
    """Log a warning the first time this message (kind) is seen in the process."""
    if msg not in _logged:
        _logged.add(msg)
        log.warning("%s (logged once; see the query log for every case)", msg)


def _describe(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    return clean_text(redact(text)[:300])


_SECRET = re.compile(r"(Bearer\s+)[A-Za-z0-9._\-]+|(sk-)[A-Za-z0-9._\-]+")


def redact(text: str) -> str:
    """Blank anything that looks like a bearer token or API key."""
    return _SECRET.sub(lambda m: (m.group(1) or m.group(2)) + "***", text)


# ---- clients -----------------------------------------------------------------------------------


class OllamaClient(ChatClient):
    """The official ``ollama`` client; the reply format goes as a JSON schema in ``format``.
    The client's own timeout is None (waits forever) unless given: it is always given here."""

    name = "ollama"

    def __init__(self, s: CommanderConfig):
        import ollama

        self.ollama = ollama
        self.s = s
        self.model = s.model or "qwen2.5:7b"
        self._clients: dict[float, object] = {}

    def _client(self, timeout_s: float):
        c = self._clients.get(timeout_s)
        if c is None:
            c = self._clients[timeout_s] = self.ollama.Client(host=self.s.host, timeout=timeout_s)
        return c

    def complete(self, messages: list[dict], fmt: ReplyFormat, timeout_s: float) -> str:
        try:
            resp = self._client(timeout_s).chat(
                model=self.model, messages=messages, format=fmt.schema(), stream=False,
                keep_alive=self.s.keep_alive,
                options={"temperature": self.s.temperature, "seed": self.s.seed,
                         "num_predict": self.s.num_predict},
            )  # fmt: skip
        except self.ollama.ResponseError as exc:
            raise BackendError(f"ollama HTTP {exc.status_code}: {str(exc.error)[:200]}") from None
        except ConnectionError as exc:
            raise BackendError(f"ollama unreachable at {self.s.host}: {exc}") from None
        except Exception as exc:  # httpx timeouts and transport errors come through raw
            raise BackendError(f"ollama: {type(exc).__name__}: {exc}") from None
        return resp.message.content or ""

    def models(self, timeout_s: float = 5.0) -> list[str]:
        """The server's models (/api/tags): a health check."""
        try:
            listed = self._client(timeout_s).list()
        except Exception as exc:
            raise BackendError(f"ollama: {type(exc).__name__}: {exc}") from None
        return [m.model for m in listed.models]


class OpenAIClient(ChatClient):
    """Any OpenAI-compatible ``/chat/completions`` endpoint (vLLM, llama.cpp server, cloud
    gateways such as Gemini's OpenAI-compatible API). The key is read from the environment
    variable named ``api_key_env`` at each call; it never enters a log or record."""

    name = "openai"

    def __init__(self, s: CommanderConfig):
        import httpx

        self.httpx = httpx
        self.s = s
        self.model = s.model or "gpt-4o-mini"
        self.http = httpx.Client()

    def complete(self, messages: list[dict], fmt: ReplyFormat, timeout_s: float) -> str:
        body: dict = {"model": self.model, "messages": messages, "temperature": self.s.temperature,
                      "seed": self.s.seed, "max_tokens": self.s.num_predict}  # fmt: skip
        if self.s.json_mode == "schema":
            body["response_format"] = {
                "type": "json_schema",
                "json_schema": {"name": "reply", "schema": fmt.schema(), "strict": True},
            }
        elif self.s.json_mode == "object":
            body["response_format"] = {"type": "json_object"}
        headers = {}
        key = os.environ.get(self.s.api_key_env, "")
        if key:
            headers["Authorization"] = f"Bearer {key}"
        url = self.s.base_url.rstrip("/") + "/chat/completions"
        try:
            r = self.http.post(url, json=body, headers=headers, timeout=timeout_s)
        except self.httpx.HTTPError as exc:
            raise BackendError(f"openai endpoint: {type(exc).__name__}: {exc}") from None
        if r.status_code != 200:
            raise BackendError(f"openai endpoint HTTP {r.status_code}: {redact(r.text[:200])}")
        try:
            return r.json()["choices"][0]["message"]["content"] or ""
        except (ValueError, KeyError, IndexError, TypeError) as exc:
            raise BackendError(f"openai endpoint: unexpected response shape ({exc})") from None

    def close(self) -> None:
        self.http.close()


class HFClient(ChatClient):
    """A local transformers model (default SmolLM2-135M-Instruct), decoding under the reply
    format (``hf.ConstrainedDecoder``): every reply is valid JSON with allowed option names.
    The timeout is not enforced mid-generation (it is bounded by ``reasoning_tokens`` and the
    option tries); the sims' own assignment timeout still applies."""

    name = "hf"

    def __init__(self, s: CommanderConfig):
        self.s = s
        self.model = s.model or "smollm2"
        if s.adapter:
            self.model += f"+{Path(s.adapter).name}"
        self._decoder = None
        self._init_lock = threading.Lock()

    @property
    def decoder(self):
        with self._init_lock:
            if self._decoder is None:
                from dagcraft.services.commander import hf

                t0 = time.perf_counter()
                net, tok = hf.load_model(self.s.model or hf.SMOLLM2, adapter=self.s.adapter,
                                         load_in_4bit=self.s.load_in_4bit)  # fmt: skip
                log.info("hf model %s loaded in %.1f s", self.model, time.perf_counter() - t0)
                self._decoder = hf.ConstrainedDecoder(net, tok)
            return self._decoder

    def complete(self, messages: list[dict], fmt: ReplyFormat, timeout_s: float) -> str:
        segs = constrained_segments(fmt, self.s.reasoning_tokens)
        decoder = self.decoder
        import torch

        before = torch.get_num_threads()
        if self.s.torch_threads:  # scoped: an in-process learner keeps its own thread count
            torch.set_num_threads(self.s.torch_threads)
        try:
            return decoder.render(messages, segs)
        finally:
            torch.set_num_threads(before)


class ScriptedClient(ChatClient):
    """A client whose replies are scripted: a list (cycled), or ``fn(messages) -> text``;
    an Exception instance in the list is raised. For tests and the fake backend."""

    name = "scripted"

    def __init__(self, replies: Sequence | Callable, model: str = "scripted"):
        self.replies, self.model = replies, model
        self.calls: list[list[dict]] = []

    def complete(self, messages: list[dict], fmt: ReplyFormat, timeout_s: float) -> str:
        self.calls.append(messages)
        if callable(self.replies):
            out = self.replies(messages)
        else:
            out = self.replies[(len(self.calls) - 1) % len(self.replies)]
        if isinstance(out, BaseException):
            raise out
        return out


CLIENTS = {"ollama": OllamaClient, "openai": OpenAIClient, "hf": HFClient}


def make_client(kind: str, s: CommanderConfig) -> ChatClient:
    try:
        return CLIENTS[kind](s)
    except KeyError:
        raise ValueError(f"unknown LLM client {kind!r} (one of {', '.join(CLIENTS)})") from None


# ---- the Mixing Board's weight query -------------------------------------------------------------

_WEIGHT_KEY = re.compile(r'^\s*"(w_[^"]+)":\s*<float', re.M)


def weights_format(prompt: str, *, scaffold: bool = False, spec: WorldSpec | None = None,
                   status: bool = False) -> ReplyFormat:  # fmt: skip
    """The weights reply of a situation report: a reasoning string, then one number per
    ``w_<display>`` key the report lists (read from the report itself, so aliases apply). With
    ``scaffold`` the reasoning is ``key status logit; ...`` per key (hf: keys fixed, statuses
    and logits chosen) and each number field is the logit its line chose. With ``spec``
    (``commander.weights_check``) a ``dag_check`` comes first: the facts the statuses are
    read from (``scaffolds.weights_check_steps``; free text without ``scaffold``); with
    ``status`` (``commander.weights_check_status``) each target's verdict follows its facts
    there, and the reasoning line repeats them."""
    keys = tuple(_WEIGHT_KEY.findall(prompt))
    reasoning = ("reasoning", STATUSES, keys) if scaffold else ("reasoning", TEXT, ())
    fields = [reasoning, *((k, NUMBER, ()) for k in keys)]
    if spec is not None:
        if len(keys) != len(spec.targets):
            raise ValueError(f"the report names {len(keys)} weights, the world has "
                             f"{len(spec.targets)} targets")  # fmt: skip
        check = ("dag_check", WCHECK, (weights_check(spec, keys, status=status),)) if scaffold else (
            "dag_check", TEXT, ())  # fmt: skip
        fields.insert(0, check)
    return ReplyFormat(tuple(fields))


# ---- from a config ---------------------------------------------------------------------------


def client_from_config(c: CommanderConfig) -> ChatClient:
    """The chat client a ``CommanderConfig`` names (backend hf / ollama / openai); the client
    reads its settings (model, host, base_url, sampling, adapter, ...) from the config itself."""
    return make_client(c.backend, c)


def settings_from_config(cfg) -> LLMSettings:
    """LLMSettings from a ``TrainConfig`` (its commander and hrl sections)."""
    c = cfg.commander
    return LLMSettings(
        reflection=cfg.hrl.reflection, stale_steps=cfg.hrl.stale_steps, fallback=c.fallback,
        repair=c.repair, constrain=c.constrain, scaffold=c.scaffold, weights_dag=c.weights_dag,
        weights_check=c.weights_check, weights_check_status=c.weights_check_status,
        scaffold_needs=c.scaffold_needs,
        timeout_s=c.timeout_s,
        cache_size=c.cache_size,
        cache_path=c.cache_path, cache_invalid=c.cache_invalid, breaker_failures=c.breaker_failures,
        breaker_cooldown_s=c.breaker_cooldown_s, breaker_max_cooldown_s=c.breaker_max_cooldown_s,
    )  # fmt: skip
