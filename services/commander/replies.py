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


def extract_json(text: str) -> dict:
    """The first JSON object in ``text``: a fenced block's, else the first balanced ``{...}``
    that parses. Models wrap JSON in prose and code fences; the thesis's replies did too."""
    if not isinstance(text, str):
        raise ReplyError(f"the reply is {type(text).__name__}, not text")
    candidates = [m.group(1) for m in _FENCE.finditer(text)] + [text]
    for chunk in candidates:
        start = chunk.find("{")
        while start != -1:
            obj = _balanced_object(chunk, start)
            if obj is not None:
                try:
                    value = json.loads(obj)
                except (json.JSONDecodeError, RecursionError):
                    value = None
                if isinstance(value, dict):
                    return value
            start = chunk.find("{", start + 1)
    if not text.strip():
        raise ReplyError("the reply was empty")
    raise ReplyError("no JSON object found in the reply")


def _balanced_object(s: str, start: int) -> str | None:
    """``s[start:end]`` where the brace at ``start`` closes (strings respected), or None."""
    depth, in_str, esc = 0, False, False
    for i in range(start, len(s)):
        c = s[i]
        if in_str:
            if esc:
                esc = False
            elif c == "\\":
                esc = True
            elif c == '"':
                in_str = False
        elif c == '"':
            in_str = True
        elif c == "{":
            depth += 1
        elif c == "}":
            depth -= 1
            if depth == 0:
                return s[start : i + 1]
    return None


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
