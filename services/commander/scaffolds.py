"""Scaffolds: the reply's reasoning fields in the fine-tuning data's form, as steps.

A scaffold writes a reasoning field one step at a time: the names (items, needs, options,
weight keys, subtasks) are literals taken from the world / the report, in their order; every
count, verdict, status and logit is a choice among the values that form allows. The hf
decoder (``hf.ConstrainedDecoder``, ``commander.scaffold``) lets the model make each choice;
the labellers make them from the truth, so the training label and the scaffold are one form
(``truth`` below; docs/finetune.md, "Scaffolded decoding"). Plain Python: no model, no bus.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

# A step is ("lit", text) or ("choice", strings[, truth]); the driver sends the chosen string
# back. Steps made with the truth (the ``truth`` argument) carry the labeller's answer with each
# choice, so ``drive_steps(steps)`` writes the training label: label and scaffold are one form.

CHECK_COUNTS = (" 0", " 1")
CHECK_VERDICTS = (" blocked", " ready")
WEIGHT_STATUSES = (" trap", " locked", " mastered", " ready", " opening")
WEIGHT_LOGITS = (" -3", " 0", " 1", " 3")
FLAGS = (" 0", " 1")  # yes / no facts: the walk's needed flags, the weights checklist's


def _choice(choices: tuple[str, ...], answer: str | None = None):
    """A choice step; with the labeller's ``answer`` when the steps know the truth."""
    return ("choice", choices) if answer is None else ("choice", choices, answer)


@dataclass(frozen=True)
class Checklist:
    """What an assignment scaffold writes: ``items`` = (item, needs, option, agents, how many
    together) per subtask in topological order; with ``plan`` the allocation trace follows
    (:func:`plan_steps`) and the options fields are the plan's."""

    items: tuple
    n_agents: int
    idle: str
    plan: bool = False
    copy_needs: bool = False
    """Each need's count is the count this checklist gave that item above (the bookkeeping of
    the model's own counts, as the plan's free agents are), not a second choice."""
    walk: bool = False
    """Between the checklist and the plan, the walk back from the goal (:func:`walk_steps`):
    which items the goal still needs, one flag per item; the plan's ``not needed`` / ``by``
    then repeats that flag, and each leftover agent's line lists the subtasks it may join."""
    goal: tuple[str, ...] = ()
    """The goal's items (the walk's roots); empty: every item is a root (a world without a
    terminal subtask, as ``WorldSpec.still_needed``)."""


def checklist_items(spec) -> tuple[tuple, ...]:
    """(item, needs, option, agents, how many together) per subtask of ``spec`` (a
    ``WorldSpec``) in topological order: what the checklist takes from the world."""
    order = [spec.subtask_by_name[n] for n in spec.topo_order]
    return tuple(
        (s.produces, tuple(s.requires), s.option, tuple(s.agents), s.agents_required) for s in order
    )


def checklist(spec, *, plan: bool = False, copy_needs: bool = False,
              walk: bool = False) -> Checklist:  # fmt: skip
    """The checklist of ``spec``; ``walk`` implies ``plan``."""
    goal = tuple(spec.subtask_by_name[g].produces for g in spec.goal_subtasks)
    return Checklist(checklist_items(spec), spec.n_agents, spec.idle_option, plan=plan or walk,
                     copy_needs=copy_needs, walk=walk, goal=goal)  # fmt: skip


def checklist_truth(spec, bits: int) -> tuple[frozenset[str], frozenset[str]]:
    """The labeller's facts for the inventory ``bits``: (the items had, the options whose
    subtask the goal still needs: ``WorldSpec.still_needed``)."""
    needed = spec.still_needed(bits)
    return frozenset(spec.names(bits)), frozenset(
        s.option for s in spec.subtasks if s.name in needed
    )


def checklist_steps(check: Checklist, copies: dict[str, str] | None = None,
                    truth: tuple | None = None):  # fmt: skip
    """The HRL checklist (``dag_check``, style ``named``, or ``plan``) as scaffold steps, one
    line per subtask in topological order:

        wood 1 done; pickaxe 0 needs wood 1 stone 0 blocked; bridge 0 needs wood 1 ready
        BUILD_BRIDGE; ... Feasible: BUILD_BRIDGE, ...

    The item, its needs and its option are the world's; each count and verdict a choice. The
    "Feasible" list is the options marked ready; with ``plan`` the trace walks them
    (:func:`plan_steps`) and ``copies`` gets each agent's option. With ``copy_needs`` a
    need's count is a literal: the count chosen for that item on its own line above (items
    come in topological order, so a need's line is always above). ``truth``
    (:func:`checklist_truth`) answers each choice as the labeller does."""
    have = truth[0] if truth is not None else None

    def count(item: str):
        return _choice(CHECK_COUNTS, None if have is None else CHECK_COUNTS[item in have])

    ready: list[str] = []
    counts: dict[str, str] = {}  # the count chosen on each item's own line
    for i, (item, needs, option, *_) in enumerate(check.items):
        yield ("lit", ("; " if i else "") + item)
        counts[item] = yield count(item)
        if counts[item] == " 1":
            yield ("lit", " done")
            continue
        if needs:
            yield ("lit", " needs")
            for n in needs:
                yield ("lit", f" {n}")
                if check.copy_needs and n in counts:
                    yield ("lit", counts[n])
                else:
                    yield count(n)
        ok = None if have is None else CHECK_VERDICTS[all(n in have for n in needs)]
        if (yield _choice(CHECK_VERDICTS, ok)) == " ready":
            ready.append(option)
            yield ("lit", f" {option}")
    yield ("lit", f". Feasible: {', '.join(ready) or 'none (all done)'}.")
    needed = None if truth is None else truth[1]
    flags = (yield from walk_steps(check, counts, needed)) if check.walk else None
    if check.plan:
        yield from plan_steps(check, ready, {} if copies is None else copies, needed=needed,
                              flags=flags)  # fmt: skip


def walk_steps(check: Checklist, counts: dict[str, str], needed: frozenset[str] | None = None):
    """The walk back from the goal (``check.walk``), one line per item in reverse topological
    order (the goal's side first), returning each item's flag (`` 1``: the goal still needs it):

        Needed: gold 0 goal -> 1; enemy 0 for gold 1 -> 1; ...; bridge 1 had; wood 0 for
        pickaxe 0 bridge 0 -> 0.

    Each item's count is the checklist's (a literal: the model's own read above); a had item
    is not needed (``had``); a missing one is needed when it is the goal's or when an item that
    needs it is (its users' flags are literals: the model's own flags, above it). So each flag
    is the one choice of its line, an OR of what the line shows (``WorldSpec.still_needed``
    written out). ``needed`` (the options the goal still needs) answers it as the oracle does."""
    option = {item: opt for item, _, opt, *_ in check.items}
    users: dict[str, list[str]] = {item: [] for item, *_ in check.items}
    for item, needs, *_ in check.items:
        for n in needs:
            users[n].append(item)
    roots = set(check.goal) or set(users)
    flags: dict[str, str] = {}
    yield ("lit", " Needed:")
    for i, (item, *_) in enumerate(reversed(check.items)):
        yield ("lit", ("; " if i else " ") + item + counts[item])
        if counts[item] == " 1":
            flags[item] = FLAGS[0]
            yield ("lit", " had")
            continue
        if item in roots:
            yield ("lit", " goal ->")
        else:
            told = "".join(f" {u}{flags[u]}" for u in users[item]) or " none"
            yield ("lit", f" for{told} ->")
        flags[item] = yield _choice(
            FLAGS, None if needed is None else FLAGS[option[item] in needed]
        )
    yield ("lit", ".")
    return flags


def plan_steps(check: Checklist, ready: Sequence[str], copies: dict[str, str],
               needed: frozenset[str] | None = None,
               flags: dict[str, str] | None = None):  # fmt: skip
    """The allocation trace over the options marked ready, in order, then the agents left
    over (the oracle's allocation, ``oracle.oracle_plan``, written out):

        Plan: MINE_IRON by 0 1 free 0 1 -> 0; BUILD_BRIDGE not needed; CRAFT_SWORD by 0 1 x2
        free 1 -> wait. Rest: 1 joins MINE_IRON.

    For each option the choice is ``not needed`` (the goal does not need its item now: a trap,
    or a prerequisite of an item already had) or ``by``; the responsible agents, the ``xN``
    (how many must work together) and the agents still free are literals (the world's, and the
    bookkeeping of the takes so far); then ``wait`` (too few free: a literal) or the first free
    responsible agents, or ``wait`` by choice. When no agent is left the walk stops (``all
    busy``). Each agent left over joins a subtask taken that it is responsible for, or idles.
    The agents' options go to ``copies`` (``agent_<i>_option``). ``needed`` (the options the
    goal still needs) answers each choice as the oracle does: a needed option takes its agents
    whenever enough are free, a leftover agent joins the first subtask taken that it is
    responsible for.

    With ``flags`` (the walk's, :func:`walk_steps`) ``not needed`` / ``by`` is a literal, the
    walk's flag for that option's item, and a leftover agent's line lists the subtasks taken
    that it may join: ``Rest: 1 may join MINE_IRON, CRAFT_SWORD -> MINE_IRON.`` (or ``idle``)."""
    who = {opt: (agents, req) for _, _, opt, agents, req in check.items}
    item_of = {opt: item for item, _, opt, *_ in check.items}
    free = list(range(check.n_agents))
    taken: list[str] = []
    assign: dict[int, str] = {}
    yield ("lit", " Plan:")
    for i, opt in enumerate(ready):
        sep = " " if i == 0 else "; "
        if not free:
            yield ("lit", f"{sep}all busy")
            break
        yield ("lit", f"{sep}{opt}")
        step = (" not needed", " by")
        if flags is not None:
            said = step[flags[item_of[opt]] == FLAGS[1]]
            yield ("lit", said)
        else:
            said = yield _choice(step, None if needed is None else step[opt in needed])
        if said == step[0]:
            continue
        agents, req = who[opt]
        eligible = [a for a in agents if a in free]
        got = eligible[:req] if len(eligible) >= req else []
        times = f" x{req}" if req > 1 else ""
        yield ("lit", f" {' '.join(map(str, agents))}{times} free {' '.join(map(str, free))} ->")
        take = (" wait", " " + " ".join(map(str, got)))
        if got and (yield _choice(take, None if needed is None else take[1])) != " wait":
            taken.append(opt)
            assign.update(dict.fromkeys(got, opt))
            free = [a for a in free if a not in got]
        elif not got:
            yield ("lit", " wait")
    if not ready:
        yield ("lit", " nothing to do")
    yield ("lit", ".")
    for i, a in enumerate(free):
        yield ("lit", f" Rest: {a}" if i == 0 else f" {a}")  # the choice before ended with ";"
        end = "." if i == len(free) - 1 else ";"
        mine = [o for o in taken if a in who[o][0]]
        if flags is not None:  # the walk's form: the subtasks it may join, then its pick
            if mine:
                yield ("lit", f" may join {', '.join(mine)} ->")
            options = (*(f" {o}{end}" for o in mine), f" idle{end}")
        else:
            options = (*(f" joins {o}{end}" for o in mine), f" idle{end}")
        chosen = yield _choice(options, None if needed is None else options[0])
        name = chosen.split()[-1][:-1]
        assign[a] = check.idle if name == "idle" else name
    for a in range(check.n_agents):
        copies[f"agent_{a}_option"] = assign.get(a, check.idle)


def drive_steps(steps, choose=None) -> tuple[str, str]:
    """Run scaffold ``steps``: ``choose(literal text since the last choice, choices)`` picks
    each choice (``None``: each step's truth, what the labeller answers). Returns (the whole
    text, the literal text after the last choice)."""
    text, lit = "", ""
    try:
        step = next(steps)
        while True:
            kind, value, *truth = step
            if kind == "lit":
                lit += value
                step = next(steps)
                continue
            chosen = truth[0] if choose is None else choose(lit, tuple(value))
            text, lit = text + lit + chosen, ""
            step = steps.send(chosen)
    except StopIteration:
        pass
    return text + lit, lit


def statuses_steps(keys: Sequence[str], numbers: dict[str, str],
                   copies: dict[str, tuple[str, str]] | None = None):  # fmt: skip
    """The Mixing Board's weights reasoning (``key status logit; ...``) as scaffold steps;
    each key's chosen logit is put in ``numbers`` for the ``copy`` segment of its field.
    ``copies`` (key -> (status, logit), what a weights checklist with statuses chose) makes
    each status and logit a literal: the line repeats the checklist's verdicts."""
    for i, key in enumerate(keys):
        yield ("lit", ("; " if i else "") + key)
        if copies is not None and key in copies:
            status, logit = copies[key]
            yield ("lit", status + logit)
        else:
            yield ("choice", WEIGHT_STATUSES)
            logit = yield ("choice", WEIGHT_LOGITS)
        numbers[key] = logit.strip()
    yield ("lit", ".")


# ---- the weights checklist (``commander.weights_check``) ----------------------------------------


@dataclass(frozen=True)
class WeightsCheck:
    """What a weights checklist writes, from the world: ``goal`` the terminal subtasks;
    ``back`` (subtask, the subtasks that need its item) for the others, in reverse
    topological order (the goal's side first); ``targets`` (weight key, ((subtask, the
    subtasks whose items it needs), ...)) in target order."""

    goal: tuple[str, ...]
    back: tuple[tuple[str, tuple[str, ...]], ...]
    targets: tuple[tuple[str, tuple[tuple[str, tuple[str, ...]], ...]], ...]
    status: bool = False
    """Each target's status and logit come right after its facts (and whether the report
    locks it), so each verdict is read off the facts just written; the reasoning line then
    repeats them (``commander.weights_check_status``)."""


def weights_check(spec, keys: Sequence[str], *, status: bool = False) -> WeightsCheck:
    """The checklist of ``spec`` (a ``WorldSpec``) with its targets' weight ``keys`` (in
    ``spec.targets`` order, as the report names them: aliases apply); ``status``: the form
    with each target's verdict after its facts."""
    goal = tuple(spec.goal_subtasks)
    users = {s.name: [] for s in spec.subtasks}
    for s in spec.subtasks:
        for r in s.requires:
            users[spec.producer[r].name].append(s.name)
    back = tuple((n, tuple(users[n])) for n in reversed(spec.topo_order) if n not in goal)
    needs = {s.name: tuple(spec.producer[r].name for r in s.requires) for s in spec.subtasks}
    targets = tuple(
        (key, tuple((n, needs[n]) for n in t.subtasks))
        for key, t in zip(keys, spec.targets, strict=True)
    )
    return WeightsCheck(goal, back if goal else (), targets, status)


def weights_check_steps(check: WeightsCheck, truth: tuple | None = None,
                        chosen: dict[str, tuple[str, str]] | None = None):  # fmt: skip
    """The weights reply's ``dag_check`` as scaffold steps: what the statuses of the reasoning
    that follows are read from (``mixing.policy``'s table), one fact at a time.

    1. Which subtasks lead to the goal, from the goal's side: ``Toward GOAL: s for u1 1 u2 0
       -> 1; t for none -> 0; ...``: each subtask's users (the subtasks that need its item),
       whether each leads to the goal (already decided above it), then whether it does
       (a trap does not). Without a terminal subtask every subtask counts and this part is
       left out.
    2. Per target, its subtasks that lead to the goal (by the model's own part 1), each
       mastered or not (the report's ``(mastered)`` tag) and, when not, whether each subtask
       it needs is mastered: ``w_forge: pickaxe 0 needs wood 1 stone 0, sword 1; w_pond:
       none``.

    With ``check.status`` each target's part ends with its verdict: ``w_forge: locked 0,
    pickaxe 0 needs wood 1 stone 0 -> opening 1; w_mine: locked 1 -> locked 0; w_pond: none
    -> trap -3``. A target with a subtask toward the goal first says whether the report locks
    it (a locked one lists nothing more); then ``-> status logit``, both chosen, and put in
    ``chosen`` (key -> (status, logit)) for the reasoning line to repeat.

    ``truth`` = (the goal-relevant subtasks, the mastered ones[, the locked keys, each key's
    (status, logit)]) gives each choice the labeller's answer (``drive_steps(steps)`` then writes
    the label)."""
    relevant, mastered = truth[:2] if truth is not None else (frozenset(), frozenset())
    locked, verdicts = truth[2:4] if truth is not None and check.status else (frozenset(), {})

    def ask(yes: bool):
        return _choice(FLAGS, None if truth is None else FLAGS[int(yes)])

    useful = set(check.goal)
    if check.goal:
        yield ("lit", f"Toward {' '.join(check.goal)}:")
        for i, (s, users) in enumerate(check.back):
            yield ("lit", f"{' ' if i == 0 else '; '}{s} for" + ("" if users else " none"))
            for u in users:
                yield ("lit", f" {u}")
                yield ask(u in relevant)
            yield ("lit", " ->")
            if (yield ask(s in relevant)) == " 1":
                useful.add(s)
        yield ("lit", ".")
    else:
        useful = {s for _, subs in check.targets for s, _ in subs}
    for j, (key, subs) in enumerate(check.targets):
        yield ("lit", f"{('; ' if j else ' ' if check.goal else '')}{key}:")
        listed = [(s, needs) for s, needs in subs if s in useful]
        if not listed:
            yield ("lit", " none")
        elif check.status:
            yield ("lit", " locked")
            if (yield ask(key in locked)) == " 1":
                listed = []
        for i, (s, needs) in enumerate(listed):
            yield ("lit", f"{',' if i or check.status else ''} {s}")
            if (yield ask(s in mastered)) == " 0" and needs:
                yield ("lit", " needs")
                for r in needs:
                    yield ("lit", f" {r}")
                    yield ask(r in mastered)
        if check.status:
            yield ("lit", " ->")
            verdict = verdicts.get(key)  # the labeller's (status, logit)
            status = yield _choice(WEIGHT_STATUSES, None if verdict is None else f" {verdict[0]}")
            logit = yield _choice(WEIGHT_LOGITS, None if verdict is None else f" {verdict[1]}")
            if chosen is not None:
                chosen[key] = (status, logit)
    yield ("lit", ".")
