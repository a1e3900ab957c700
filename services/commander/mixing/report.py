"""The Mixing Board's prompt space (thesis 5.4): weight keys under display names, the situation
report, and reading a weights reply (through the commander's one JSON extractor)."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dagcraft.services.commander.mixing.budget import finite
from dagcraft.services.commander.mixing.trigger import TriggerResult
from dagcraft.services.commander.replies import json_objects
from dagcraft.world import WorldSpec

# The instruction of thesis 5.4, quoted verbatim in every situation report.
INSTRUCTION = (
    "Your output values represent unnormalized log-probabilities (logits). They will be "
    "processed via a temperature-scaled softmax function and scaled to maintain a constant total "
    "reward budget. Focus on the RELATIVE MAGNITUDE and PRIORITY RANKING of subtasks."
)


_NON_ALNUM = re.compile(r"[^0-9a-z]")


def weight_key(display: str) -> str:
    """The JSON key of a target: ``w_`` + its display name lowercased, every character that is
    not an ASCII letter or digit replaced by ``_`` ("Furnace" -> ``w_furnace``)."""
    return "w_" + _NON_ALNUM.sub("_", display.lower())


def weight_keys(spec: WorldSpec, display_names: Mapping[str, str] | None = None) -> dict[str, int]:
    """JSON key -> target index under the given display names (a target name missing from
    ``display_names`` keeps the spec's display). ValueError when two targets share a key."""
    names = {**spec.display_names, **(display_names or {})}
    out: dict[str, int] = {}
    for t in spec.targets:
        key = weight_key(names[t.name])
        if key in out:
            other = spec.targets[out[key]].name
            raise ValueError(f"targets '{other}' and '{t.name}' share the weight key '{key}'")
        out[key] = t.index
    return out


def target_depths(spec: WorldSpec) -> np.ndarray:
    """Depth of each target in the DAG: the least depth of its subtasks, a subtask's depth being
    the longest chain of prerequisites below it (roots 0, ``WorldSpec.subtask_depths``)."""
    depth = spec.subtask_depths
    return np.array([min(depth[s] for s in t.subtasks) for t in spec.targets], dtype=np.int64)


@dataclass
class Intervention:
    """One applied commander reply (the episodic memory of 5.4 and the WeightVector record)."""

    id: int
    update: int
    trigger: str  # the trigger's reason text ("" when none)
    stage: str  # "plateau" / "failsafe" (the trigger's gate), or "" when none
    reasoning: str
    raw_logits: np.ndarray  # as parsed (missing targets 0)
    clipped_logits: np.ndarray
    softmax: np.ndarray  # eq. 20 on the clipped logits, sums to K
    guarded: np.ndarray  # after the DAG guardrails, sums to K
    weights: np.ndarray  # applied (after the EMA when enabled), sums to K
    previous: np.ndarray  # the weights active before
    td_mean_before: float
    td_var_before: float
    td_mean_after: float | None = None  # the latest TD stats while this was the last one
    td_var_after: float | None = None
    unknown_keys: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    cached: bool = False
    rolled_back: bool = False

    def as_dict(self, spec: WorldSpec) -> dict[str, Any]:
        return {
            "intervention_id": self.id,
            "update": self.update,
            "subtasks": [t.name for t in spec.targets],
            "raw_logits": self.raw_logits.tolist(),
            "clipped_logits": self.clipped_logits.tolist(),
            "softmax_weights": self.softmax.tolist(),
            "guarded_weights": self.guarded.tolist(),
            "ema_weights": self.weights.tolist(),
            "previous_weights": self.previous.tolist(),
            "reasoning": self.reasoning,
            "trigger": self.trigger,
            "stage": self.stage,
            "unknown_keys": list(self.unknown_keys),
            "missing": list(self.missing),
            "cached": self.cached,
            "rolled_back": self.rolled_back,
        }


def _agents(x: float | Sequence[float] | np.ndarray) -> np.ndarray:
    return np.atleast_1d(np.asarray(x, np.float64)).reshape(-1)


def situation_report(
    spec: WorldSpec,
    *,
    trigger: TriggerResult | str | None,
    completion: Mapping[str, float],
    td_mean: float | Sequence[float],
    td_var: float | Sequence[float],
    weights: Sequence[float] | np.ndarray,
    memory: Sequence[Intervention],
    display_names: Mapping[str, str] | None = None,
    allowed: Sequence[bool] | np.ndarray | None = None,
    budget: float | None = None,
    memory_size: int = 3,
    logit_clip: float = 3.0,
) -> str:
    """The prompt of thesis 5.4: (1) the trigger reason with its z-score, (2) completion per
    target's subtasks noting mastered (>= 95%) ones, (3) per-agent TD-error statistics, (4) the
    current weights, (5) the last ``memory_size`` interventions with their TD-error deltas; then
    the logit instruction and the JSON schema, keyed ``w_<display>`` under the *current*
    display names (aliases), so the original name of an aliased target never appears."""
    names = {**spec.display_names, **(display_names or {})}
    keys = {t.index: weight_key(names[t.name]) for t in spec.targets}
    w = np.asarray(weights, np.float64)
    k = float(w.sum()) if budget is None else float(budget)
    lines = [
        f"You are the Commander of {spec.n_agents} cooperative agents in a crafting grid-world. "
        "Each target below is a place where subtasks are done; a planner sends the agents to the "
        "feasible target with the highest base reward x weight. You set the weights.",
        "",
        "## 1. Why you are asked",
    ]
    if isinstance(trigger, TriggerResult):
        lines.append(f"{trigger.reason} (stage: {trigger.stage}, z = {trigger.z:.2f}).")
    else:
        lines.append(str(trigger) if trigger else "Periodic check (no trigger).")
    lines += ["", "## 2. Subtask completion rates (fraction of episodes; >= 95% = mastered)"]
    for t in spec.targets:
        parts = []
        for s in t.subtasks:
            rate = finite(completion.get(s, 0.0))
            tag = " (mastered)" if rate >= 0.95 else ""
            parts.append(f"{rate:.1%}{tag}" if t.subtasks == (t.name,) else f"{s} {rate:.1%}{tag}")
        locked = allowed is not None and not bool(allowed[t.index])
        suffix = " [locked: prerequisites not reached yet]" if locked else ""
        lines.append(f"- {names[t.name]}: {', '.join(parts)}{suffix}")
    tm, tv = _agents(td_mean), _agents(td_var)
    lines += ["", "## 3. Critic TD-error statistics"]
    lines.append(f"mean {float(tm.mean()):.4g}, variance {float(tv.mean()):.4g} (over agents)")
    for a in range(max(tm.size, tv.size)):
        m = f"{tm[a]:.4g}" if a < tm.size else "n/a"
        v = f"{tv[a]:.4g}" if a < tv.size else "n/a"
        lines.append(f"- agent {a}: mean {m}, variance {v}")
    lines += ["", f"## 4. Current weights (sum = budget {k:g})"]
    lines += [f"- {keys[t.index]}: {w[t.index]:.3f}" for t in spec.targets]
    lines += ["", f"## 5. Your last {memory_size} interventions"]
    recent = list(memory)[-memory_size:] if memory_size > 0 else []
    if not recent:
        lines.append("None yet.")
    for it in recent:
        top = sorted(spec.targets, key=lambda t: -it.weights[t.index])[:3]
        applied = ", ".join(f"{keys[t.index]} {it.weights[t.index]:.2f}" for t in top)
        if it.td_var_after is None:
            delta = "TD-error change not measured yet"
        else:
            dv = it.td_var_after - it.td_var_before
            dm = (it.td_mean_after or 0.0) - it.td_mean_before
            delta = (
                f"TD-error variance {it.td_var_before:.4g} -> {it.td_var_after:.4g} "
                f"(delta {dv:+.4g}), mean delta {dm:+.4g}"
            )
        flag = " [rolled back]" if it.rolled_back else ""
        lines.append(f"- #{it.id} at update {it.update}: top weights {applied}; {delta}{flag}")
        if it.reasoning:
            lines.append(f"  reasoning: {it.reasoning}")
    lines += [
        "",
        "## Your answer",
        INSTRUCTION,
        f"Values outside [-{logit_clip:g}, {logit_clip:g}] are clipped. Locked targets get no "
        "weight whatever you answer. Reply with exactly one JSON object:",
        "{",
        '  "reasoning": "<1-2 sentences>",',
    ]
    body = [f'  "{keys[t.index]}": <float, logit>' for t in spec.targets]
    lines += [b + ("," if i < len(body) - 1 else "") for i, b in enumerate(body)]
    lines.append("}")
    return "\n".join(lines)


@dataclass
class ParsedWeights:
    """A parsed commander reply: one logit per ``spec.targets`` (missing ones 0)."""

    logits: np.ndarray
    reasoning: str
    unknown_keys: list[str]
    missing: list[str]  # target names the reply gave no value for


_TRAILING_COMMA = re.compile(r",(\s*[}\]])")


def _number(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float | str):
        raise ValueError(f"'{key}' has a non-numeric value (a {type(v).__name__})")
    try:
        f = float(v)  # numeric strings ("1.5") are accepted
    except (ValueError, OverflowError):
        raise ValueError(f"'{key}' has a non-numeric value: {str(v)[:60]!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"'{key}' has a non-finite value: {str(v)[:60]!r}")
    return f


def parse_weights_reply(
    text: str, spec: WorldSpec, display_names: Mapping[str, str] | None = None
) -> ParsedWeights:
    """Parse a commander reply (5.4) into one logit per target.

    Takes the first JSON object in ``text`` that holds a known key (code fences and prose
    around it are fine; a trailing comma is forgiven; if the object nests the weights one
    level down, e.g. under "weights", they are used). Keys match ``w_<display>`` of the
    *current* display names case-insensitively; other keys (but "reasoning") are ignored
    and reported in ``unknown_keys``; targets without a key get logit 0 and are listed in
    ``missing``. A known key with a non-numeric or non-finite value is an error. Raises
    ``ValueError`` (and nothing else) when there is no JSON object, no known key, or a bad
    value; the logits returned are always finite."""
    if not isinstance(text, str):
        raise ValueError(f"the reply is not text but {type(text).__name__}")
    key_map = weight_keys(spec, display_names)
    try:
        return _parse(text, spec, key_map)
    except RecursionError:
        raise ValueError("the reply's JSON is nested too deeply") from None


def _parse(text: str, spec: WorldSpec, key_map: dict[str, int]) -> ParsedWeights:
    def known(d: dict) -> bool:
        return any(k.strip().lower() in key_map for k in d)

    chosen: dict | None = None
    found = False
    for candidate in (text, _TRAILING_COMMA.sub(r"\1", text)):
        for obj in json_objects(candidate):
            found = True
            if known(obj):
                chosen = obj
                break
            inner = next((v for v in obj.values() if isinstance(v, dict) and known(v)), None)
            if inner is not None:
                chosen = {**obj, **inner}
                break
        if chosen is not None:
            break
    if not found:
        raise ValueError("no JSON object found in the reply")
    if chosen is None:
        expected = ", ".join(key_map)
        raise ValueError(f"the reply's JSON has no known weight key (expected {expected})")
    logits = np.zeros(len(spec.targets), np.float64)
    seen: set[int] = set()
    unknown: list[str] = []
    reasoning = ""
    for raw_key, v in chosen.items():
        key = raw_key.strip().lower()
        if key == "reasoning":
            reasoning = v if isinstance(v, str) else json.dumps(v)
        elif key in key_map:
            j = key_map[key]
            logits[j] = _number(raw_key, v)
            seen.add(j)
        elif not isinstance(v, dict) or not known(v):
            unknown.append(raw_key)
    missing = [t.name for t in spec.targets if t.index not in seen]
    return ParsedWeights(logits, reasoning, unknown, missing)
