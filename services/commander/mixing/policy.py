"""The frontier policy: a programmed Mixing Board commander whose replies depend on the state
(the fine-tuning dataset's weights labeller, and a scripted backend to compare a fine-tuned
model with).

It reads what a situation report (5.4) shows about each target, which subtasks carry the
"(mastered)" tag (completion >= 95%) and which targets are "[locked: ...]" (the board's DAG
guardrail), and adds what the world spec says about the DAG. Each target gets one status and
the logit of that status:

========== ===== ===========================================================================
status     logit  when
========== ===== ===========================================================================
trap        -3    none of its subtasks is goal-relevant (``WorldSpec.goal_relevant``): it pays
                  and leads nowhere the goal needs; the lowest priority there is
locked       0    the guardrail locks it (its weight is zeroed whatever the reply says)
mastered     0    every goal-relevant subtask of it is mastered: no weight needed any more
ready        3    a goal-relevant subtask of it is not mastered and every item it needs comes
                  from a mastered subtask: the DAG frontier, what to learn now
opening      1    not mastered, unlocked, but some item it needs is not mastered yet: the
                  frontier's next layer (its prerequisites come first)
========== ===== ===========================================================================

With the board's temperature (tau 0.5) a ready target gets e^4 ~ 55 times an opening one's
weight and e^6 ~ 400 times a mastered one's: the budget goes to the frontier. Integer logits
make a reply an exact target for a model. The reply's ``reasoning`` names each target's key
and status in target order ("w_quarry mastered 0; w_forge ready 3; w_mine opening 1; ..."),
so a model can copy each logit from the status it wrote (as the HRL dataset's checklist).

Only the trap status and the prerequisites of the ready/opening split come from the spec; the
5.4 report itself does not show the DAG. Derived from the spec alone: no world is named here.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from dagcraft.contracts import QueryRecord
from dagcraft.services.commander.core import ScriptedWeights
from dagcraft.services.commander.mixing.budget import finite, guardrail_mask
from dagcraft.services.commander.mixing.report import weight_key
from dagcraft.services.commander.scaffolds import drive_steps, weights_check, weights_check_steps
from dagcraft.world import WorldSpec

MASTERED = 0.95
"""The situation report's "(mastered)" threshold."""
STATUSES = ("trap", "locked", "mastered", "ready", "opening")
LOGITS = {"trap": -3, "locked": 0, "mastered": 0, "ready": 3, "opening": 1}
"""The logit of each status (integers: an exact target for a model)."""
LOCKED_TAG = "[locked: prerequisites not reached yet]"
_RATES_HEADER = "## 2. Subtask completion rates"


@dataclass(frozen=True)
class TargetView:
    """What a situation report shows of the targets: the mastered subtasks and the locked
    targets (by index)."""

    mastered: frozenset[str]
    locked: frozenset[int]


def view_from_completion(
    spec: WorldSpec, completion: Mapping[str, float], threshold: float = 0.01
) -> TargetView:
    """The view a report rendered from ``completion`` shows (the guardrail at ``threshold``,
    the board's ``guardrail_threshold``)."""
    mastered = frozenset(
        s.name for s in spec.subtasks if finite(completion.get(s.name, 0.0)) >= MASTERED
    )
    mask = guardrail_mask(spec, completion, threshold)
    return TargetView(mastered, frozenset(t.index for t in spec.targets if not mask[t.index]))


def view_from_report(
    report: str, spec: WorldSpec, display_names: Mapping[str, str] | None = None
) -> TargetView:
    """Read the view back from a situation report's section 2 (one line per target, in
    ``spec.targets`` order). ValueError when the text is not such a report."""
    names = {**spec.display_names, **(display_names or {})}
    lines = report.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.startswith(_RATES_HEADER)) + 1
    except StopIteration:
        raise ValueError("not a situation report: no completion-rate section") from None
    mastered: set[str] = set()
    locked: set[int] = set()
    for t, line in zip(spec.targets, lines[start : start + len(spec.targets)], strict=False):
        head = f"- {names[t.name]}: "
        if not line.startswith(head):
            raise ValueError(f"the report's line for target '{names[t.name]}' is missing")
        body = line[len(head) :]
        if body.endswith(LOCKED_TAG):
            locked.add(t.index)
            body = body[: -len(LOCKED_TAG)].rstrip()
        if t.subtasks == (t.name,):  # one subtask of the target's name: the rate alone
            if body.endswith("(mastered)"):
                mastered.add(t.name)
            continue
        for s in t.subtasks:
            m = re.search(rf"(?:^|, ){re.escape(s)} [-\d.]+%( \(mastered\))?(?=, |$)", body)
            if m is None:
                raise ValueError(f"the report gives no rate for subtask '{s}'")
            if m.group(1):
                mastered.add(s)
    if len(lines) < start + len(spec.targets):
        raise ValueError("the report's completion-rate section is cut short")
    return TargetView(frozenset(mastered), frozenset(locked))


def statuses(spec: WorldSpec, view: TargetView) -> list[str]:
    """One status per target (``spec.targets`` order); see the module's table."""
    out = []
    for t in spec.targets:
        relevant = [s for s in t.subtasks if s in spec.goal_relevant]
        todo = [s for s in relevant if s not in view.mastered]
        if not relevant:
            out.append("trap")
        elif t.index in view.locked:
            out.append("locked")
        elif not todo:
            out.append("mastered")
        elif any(
            all(spec.producer[r].name in view.mastered for r in spec.subtask_by_name[s].requires)
            for s in todo
        ):
            out.append("ready")
        else:
            out.append("opening")
    return out


def frontier_logits(
    spec: WorldSpec, view: TargetView, display_names: Mapping[str, str] | None = None
) -> tuple[np.ndarray, str]:
    """(one logit per target, the reasoning line) of the frontier policy."""
    names = {**spec.display_names, **(display_names or {})}
    st = statuses(spec, view)
    logits = np.array([LOGITS[s] for s in st], np.float64)
    reasoning = "; ".join(
        f"{weight_key(names[t.name])} {s} {LOGITS[s]}"
        for t, s in zip(spec.targets, st, strict=True)
    )
    return logits, reasoning + "."


def weights_check_text(
    spec: WorldSpec, view: TargetView, display_names: Mapping[str, str] | None = None,
    *, status: bool = False,
) -> str:  # fmt: skip
    """The facts checklist of a weights reply (``commander.weights_check``): the scaffold's
    steps (``scaffolds.weights_check_steps``) answered with the truth (the spec's
    goal-relevant subtasks, the view's mastered ones; with ``status`` also the locked targets
    and each target's status and logit after its facts), so label and scaffold are one form."""
    names = {**spec.display_names, **(display_names or {})}
    keys = [weight_key(names[t.name]) for t in spec.targets]
    check = weights_check(spec, keys, status=status)
    locked = frozenset(k for k, t in zip(keys, spec.targets, strict=True) if t.index in view.locked)
    verdicts = {k: (s, LOGITS[s]) for k, s in zip(keys, statuses(spec, view), strict=True)}
    truth = (spec.goal_relevant, view.mastered, locked, verdicts)
    return drive_steps(weights_check_steps(check, truth=truth))[0]


def weights_reply(
    spec: WorldSpec, view: TargetView, display_names: Mapping[str, str] | None = None,
    *, check: bool = False, status: bool = False,
) -> str:  # fmt: skip
    """The policy's JSON reply (reasoning first, then one integer logit per ``w_<display>`` key
    in target order: the order the hf backend's constrained format writes); with ``check`` the
    facts checklist (:func:`weights_check_text`, with ``status`` its verdicts form) comes
    first, as ``dag_check``."""
    names = {**spec.display_names, **(display_names or {})}
    logits, reasoning = frontier_logits(spec, view, display_names)
    out: dict[str, object] = {"reasoning": reasoning}
    if check:
        text = weights_check_text(spec, view, display_names, status=status)
        out = {"dag_check": text, **out}
    for t in spec.targets:
        out[weight_key(names[t.name])] = int(logits[t.index])
    return json.dumps(out)


class FrontierWeights(ScriptedWeights):
    """The frontier policy as a commander backend: it reads each situation report (what an
    LLM is shown) and answers the policy's reply, through the same parsing as an LLM's;
    with ``check`` the reply starts with the facts checklist (the ``weights_check`` data;
    ``status``: its verdicts form, ``weights_check_status``)."""

    name = "scripted-frontier"

    def __init__(self, spec: WorldSpec, *, check: bool = False, status: bool = False):
        super().__init__(spec)
        self.check, self.status = check, status

    def scripted_logits(self) -> tuple[np.ndarray, str]:
        """The policy before any progress (nothing mastered, the guardrail's locks)."""
        return frontier_logits(self.spec, view_from_completion(self.spec, {}), self.display_names)

    def ask_weights(self, prompt: str) -> tuple[str, bool]:
        self.calls += 1
        view = view_from_report(prompt, self.spec, self.display_names)
        text = weights_reply(self.spec, view, self.display_names, check=self.check,
                             status=self.status)  # fmt: skip
        self._records.append(QueryRecord("weights", self.name, prompt=prompt, raw_reply=text))
        return text, False
