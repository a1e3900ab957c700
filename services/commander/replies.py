"""Reading an LLM's assignment reply: JSON extracted, keys and option names checked, each option
checked against the DAG initiation set (thesis 6.2, Table 4).

:func:`parse_assignment` either returns a valid, feasible assignment or raises
:class:`ReplyError` with a message meant to be quoted back to the model in the repair attempt.
It never raises anything else, whatever the text (a property test feeds it arbitrary strings).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

from dagcraft.services.commander.prompts import DAG_CHECK, REFLECTION, option_key
from dagcraft.world import WorldSpec

_FENCE = re.compile(r"```(?:json)?\s*(.*?)```", re.S | re.I)


class ReplyError(ValueError):
    """The reply is unusable; ``str(err)`` says why, in words a model can act on."""


@dataclass(frozen=True)
class ParsedReply:
    options: tuple[int, ...]
    reasoning: str
    reflection: str = ""

    def as_json(self, spec: WorldSpec) -> str:
        out = {option_key(a): spec.options[o].name for a, o in enumerate(self.options)}
        return json.dumps(out, sort_keys=True)


def _keep_constant(name: str) -> str:
    return name  # NaN / Infinity / -Infinity stay strings: non-numeric, so an error if used


_DECODER = json.JSONDecoder(parse_constant=_keep_constant)
MAX_REPLY_CHARS = 32_768
"""Only this many characters of a reply are examined (a reply at the default 256-token limit
is ~1k characters; one that runs on past 32k is unusable whatever it holds)."""
MAX_CANDIDATES = 256
"""At most this many ``{`` positions are tried per reply."""
MAX_SCAN_CHARS = 262_144
"""At most about this many characters are read by all tries of one reply together (each try
counts what it read: up to its object's end or its error). With :data:`MAX_REPLY_CHARS` this
bounds the work per reply whatever the generation limit: text such as ``{"a":[{"a":[...1,1,1``
(every try reads to the end) would otherwise cost tries x length."""


def json_objects(text: str):
    """Yield the JSON objects embedded in ``text``, in order: those of its fenced code blocks
    first, then those of the whole text. Models wrap JSON in prose and code fences; the thesis's
    replies did too. The one JSON extractor of the commander (assignments and Mixing Board
    weights): each try is one ``raw_decode`` from a ``{`` (a parse never rescans what it
    accepted); the first :data:`MAX_REPLY_CHARS` characters are examined, with at most
    :data:`MAX_CANDIDATES` tries reading at most about :data:`MAX_SCAN_CHARS` in all."""
    if not isinstance(text, str):
        return
    text = text[:MAX_REPLY_CHARS]
    tries, scanned = MAX_CANDIDATES, 0
    for chunk in [m.group(1) for m in _FENCE.finditer(text)] + [text]:
        i = chunk.find("{")
        while i != -1 and tries > 0 and scanned < MAX_SCAN_CHARS:
            tries -= 1
            try:
                obj, end = _DECODER.raw_decode(chunk, i)
                scanned += end - i
            except json.JSONDecodeError as exc:
                obj, end = None, i + 1
                scanned += max(exc.pos - i, 1)
            except (ValueError, RecursionError):  # too deep: count it as read to the end
                obj, end = None, i + 1
                scanned += len(chunk) - i
            if isinstance(obj, dict):
                yield obj
            else:
                end = i + 1
            i = chunk.find("{", end)


def extract_json(text: str) -> dict:
    """The first JSON object in ``text`` (see :func:`json_objects`)."""
    if not isinstance(text, str):
        raise ReplyError(f"the reply is {type(text).__name__}, not text")
    for obj in json_objects(text):
        return obj
    if not text.strip():
        raise ReplyError("the reply was empty")
    raise ReplyError("no JSON object found in the reply")


def _text(value) -> str:
    return value.strip()[:500] if isinstance(value, str) else ""


def parse_assignment(text: str, spec: WorldSpec, bits: int) -> ParsedReply:
    """Options per agent from the reply ``text`` for the inventory ``bits``."""
    obj = extract_json(text)
    by_upper = {o.name.upper(): o.index for o in spec.options}
    options: list[int] = []
    errors: list[str] = []  # every problem at once: the repair attempt can fix them all
    for a in range(spec.n_agents):
        key = option_key(a)
        if key not in obj:
            errors.append(f'the key "{key}" is missing')
            continue
        value = obj[key]
        if not isinstance(value, str):
            errors.append(
                f'"{key}" must be an option name (a string), got {json.dumps(value)[:40]}'
            )
            continue
        name = value.strip().strip("\"'").upper().replace(" ", "_")
        if name not in by_upper:
            errors.append(f'"{key}": "{value[:40]}" is not one of the Available Options')
            continue
        idx = by_upper[name]
        if not spec.option_feasible(idx, bits):
            errors.append(_infeasible(spec, idx, bits, key))
        options.append(idx)
    if errors:
        raise ReplyError("; ".join(errors))
    return ParsedReply(tuple(options), _text(obj.get(DAG_CHECK)), _text(obj.get(REFLECTION)))


def _infeasible(spec: WorldSpec, option: int, bits: int, key: str) -> str:
    opt = spec.options[option]
    if bits & opt.produces_bit:
        return f'"{key}": {opt.name} is done already (the inventory has its item)'
    missing = [n for n in spec.names(opt.requires_bits) if not bits & spec.bits([n])]
    return f'"{key}": {opt.name} needs {", ".join(missing)} first (missing from the inventory)'
