"""The Meta-Controller's prompts (thesis 6.3.2 assignment, 6.7.2 counterfactual reflection),
rendered from the world spec, and the reply format they ask for.

Everything is derived from the spec: the DAG line, the option list, the agents. Items and
options keep their spec names (they are what the agents and the parser know); targets are shown
under their *display* names (``display_names`` overrides, e.g. after a semantic shift).

The prompt is *canonical*: it depends only on what a decision should depend on (inventory, each
agent's current option and trigger), never on clocks, so identical states give identical prompt
text and the commander's cache keys on it. The reflection prompt quotes the configured
``stale_steps`` (T_stale) rather than each env's exact option age for the same reason.

The same functions render the fine-tuning dataset (``finetune/``), so the adapter is trained on
exactly the text it is asked at run time.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from dagcraft.contracts import Trigger
from dagcraft.world import WorldSpec

# The reply's keys (6.3.2 / 6.7.2): "reflection" only in the reflection variant.
DAG_CHECK, REFLECTION = "dag_check", "reflection"


def option_key(agent: int) -> str:
    return f"agent_{agent}_option"


@dataclass(frozen=True)
class PromptState:
    """What one prompt shows: the team inventory, each agent's current option and trigger."""

    bits: int
    options: tuple[int, ...]
    triggers: tuple[int, ...]

    @property
    def stale(self) -> bool:
        """A staleness trigger with no success beside it: the reflection case of 6.7.2."""
        return Trigger.STALE in self.triggers and Trigger.SUCCESS not in self.triggers


def dag_lines(spec: WorldSpec, display_names: Mapping[str, str] | None = None) -> list[str]:
    """One line per subtask in topological order: ``PICKAXE <- wood + stone (at Workbench)``."""
    names = {**spec.display_names, **(display_names or {})}
    out = []
    for name in spec.topo_order:
        s = spec.subtask_by_name[name]
        needs = " + ".join(s.requires) if s.requires else "nothing"
        who = ", ".join(f"agent {a}" for a in s.agents)
        together = " together" if s.agents_required > 1 else ""
        uses = f"; uses up {' + '.join(s.consumes)}" if s.consumes else ""
        out.append(
            f"- {s.option}: gets {s.produces}; needs {needs}{uses}; at {names[s.target]}; "
            f"by {who}{together}"
        )
    return out


def system_prompt(spec: WorldSpec, display_names: Mapping[str, str] | None = None) -> str:
    """The Commander's role and the DAG rules (the ChatML system turn of 6.9.2)."""
    goal = ", ".join(spec.goal_subtasks)
    return "\n".join(
        [
            f"You are the high-level Cognitive Orchestrator for {spec.n_agents} MARL agents.",
            f"The team shares one inventory. The goal is: {goal}.",
            "Strict Dependency DAG (an option can start only when its needs are in the "
            "inventory and its item is not):",
            *dag_lines(spec, display_names),
            f"- {spec.idle_option}: wait (always allowed).",
            "Answer with one JSON object and nothing else.",
        ]
    )


def weights_system_prompt(spec: WorldSpec, display_names: Mapping[str, str] | None = None) -> str:
    """The world's rules for a Mixing Board weight query (``commander.weights_dag``): the DAG
    as the HRL system prompt shows it, each subtask at its target (``w_<target>`` is that
    target's weight). The situation report (5.4) does not show the DAG: on the thesis world a
    model may know that wood comes before a pickaxe, but on a world it never saw it cannot tell
    a trap from the frontier, or the frontier from the layer after it, without this turn."""
    goal = ", ".join(spec.goal_subtasks)
    return "\n".join(
        [
            f"You set the reward weights of {spec.n_agents} cooperative agents in a crafting "
            f"grid-world. The team shares one inventory. The goal is: {goal}.",
            "Dependency DAG (a subtask can start only when its needs are in the inventory; "
            "each is done at a target, and w_<target> is that target's weight):",
            *dag_lines(spec, display_names),
        ]
    )


def weights_messages(spec: WorldSpec, report: str, *, dag: bool,
                     display_names: Mapping[str, str] | None = None) -> list[dict]:  # fmt: skip
    """The chat of a weight query: the report as the user turn, after the DAG's system turn
    when ``dag`` (``commander.weights_dag``)."""
    user = {"role": "user", "content": report}
    if not dag:
        return [user]
    return [{"role": "system", "content": weights_system_prompt(spec, display_names)}, user]


def _status(spec: WorldSpec, option: int, trigger: int) -> str:
    name = spec.options[option].name
    if trigger == Trigger.SUCCESS:
        return f"finished {name} (awaiting a new order)"
    if trigger == Trigger.STALE:
        return f"still on {name}, no success yet (stale)"
    return f"working on {name}"


def inventory_text(spec: WorldSpec, bits: int) -> str:
    return json.dumps(spec.inventory_dict(bits))


def user_prompt(
    spec: WorldSpec,
    state: PromptState,
    *,
    reflection: bool,
    stale_steps: int,
    prior: str | None = None,
) -> str:
    """The user turn: 6.3.2's state and task, or 6.7.2's reflection request when ``reflection``
    and the state is stale. ``prior`` is a free text put first (the fine-tuning dataset's
    reflection augmentation: "You previously chose X. It failed after N steps.")."""
    names = json.dumps([o.name for o in spec.options])
    lines = [prior, ""] if prior else []
    lines += ["### CURRENT STATE:", f"Inventory: {inventory_text(spec, state.bits)}"]
    for a in range(spec.n_agents):
        lines.append(f"Agent {a} Status: {_status(spec, state.options[a], state.triggers[a])}")
    keys = [option_key(a) for a in range(spec.n_agents)]
    if reflection and state.stale:
        assigned = " and ".join(
            f'Agent {a} was assigned "{spec.options[state.options[a]].name}"'
            for a in range(spec.n_agents)
        )
        lines += [
            "",
            "### REFLECTION REQUIRED:",
            f"{assigned}.",
            f"After {stale_steps} steps, NEITHER has succeeded.",
            "",
            "### YOUR TASK:",
            "1. First, diagnose what prerequisite is MISSING.",
            "2. Then assign corrected options that respect the DAG.",
            f"Available Options: {names}",
            "",
            "Respond ONLY with JSON:",
            _schema_text([REFLECTION, DAG_CHECK, *keys]),
        ]
    else:
        lines += [
            "",
            "### YOUR TASK:",
            "Assign exactly ONE discrete Option to each agent.",
            f"Available Options: {names}",
            "",
            "Respond ONLY with valid JSON:",
            _schema_text([DAG_CHECK, *keys]),
        ]
    return "\n".join(lines)


def _schema_text(keys: Sequence[str]) -> str:
    hint = {REFLECTION: "<diagnosis>", DAG_CHECK: "<1 sentence reasoning>"}
    body = ",\n".join(f'  "{k}": "{hint.get(k, "<Option>")}"' for k in keys)
    return "{\n" + body + "\n}"


def messages(
    spec: WorldSpec,
    state: PromptState,
    *,
    reflection: bool,
    stale_steps: int,
    display_names: Mapping[str, str] | None = None,
    prior: str | None = None,
) -> list[dict[str, str]]:
    """The chat (system + user) sent to a backend for ``state``."""
    return [
        {"role": "system", "content": system_prompt(spec, display_names)},
        {
            "role": "user",
            "content": user_prompt(
                spec, state, reflection=reflection, stale_steps=stale_steps, prior=prior
            ),
        },
    ]


def reply_keys(spec: WorldSpec, *, reflection: bool) -> list[str]:
    """The reply's keys in order (free-text keys first, then one option per agent)."""
    head = [REFLECTION, DAG_CHECK] if reflection else [DAG_CHECK]
    return head + [option_key(a) for a in range(spec.n_agents)]


def reply_text(
    spec: WorldSpec,
    options: Sequence[int],
    *,
    dag_check: str,
    reflection: str | None = None,
) -> str:
    """The assistant's JSON reply (the format the parser reads and the dataset teaches)."""
    out: dict[str, str] = {}
    if reflection is not None:
        out[REFLECTION] = reflection
    out[DAG_CHECK] = dag_check
    for a, o in enumerate(options):
        out[option_key(a)] = spec.options[int(o)].name
    return json.dumps(out)


def reply_schema(spec: WorldSpec, *, reflection: bool) -> dict:
    """The reply's JSON schema (options as enums, one per agent): Ollama's ``format`` and an
    OpenAI-compatible ``response_format``. Servers do not always enforce it: every reply is
    still validated."""
    names = [o.name for o in spec.options]
    props: dict[str, dict] = {}
    for k in reply_keys(spec, reflection=reflection):
        props[k] = (
            {"type": "string", "enum": names} if k.startswith("agent_") else {"type": "string"}
        )
    return {"type": "object", "properties": props, "required": list(props)}


def repair_prompt(error: str, spec: WorldSpec) -> str:
    """The one repair attempt after an invalid reply: quote the error, ask again."""
    keys = ", ".join(f'"{option_key(a)}"' for a in range(spec.n_agents))
    return (
        f"Your reply was invalid: {error}\n"
        f"Reply again with ONLY the JSON object, with the keys {keys}, each one of the "
        "Available Options, respecting the DAG."
    )
