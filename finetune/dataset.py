"""The commander's fine-tuning dataset (thesis 6.9.1-6.9.2), derived from the world spec.

Pipeline, each step deterministic for a seed:

1. **States.** The meaningful inventories are the ones a team can actually reach: the closure of
   the empty inventory under "do a feasible subtask" (:func:`reachable_states`). Nothing names an
   item, so another world yields its own states.
2. **Phases.** Each subtask has a DAG depth (0 for a subtask that needs nothing, else one more
   than its deepest requirement). A state's phase is the depth of the shallowest subtask still
   to do (the DAG's frontier): depth 0 = early collection, ..., the last depth = the goal. The
   finished inventory joins the last phase. The default world has depths 0..5: six phases.
3. **Balanced sampling.** The same number of examples per phase (1,200 / 6 = 200), cycling
   through a phase's states in a shuffled order so every state appears before any repeats.
4. **SOA** (Stochastic Oracle Augmentation): with probability 0.1, one *held* item of the state
   is zeroed before labelling (choosing among held items so the corruption changes the state;
   the empty inventory cannot be corrupted). The prompt shows the corrupted inventory and the
   label is the oracle's plan *for the corrupted inventory*: the model learns to recover from
   the inconsistent states that delays and races produce at run time.
5. **Agent statuses.** Each agent gets a trigger (finished / working / stale; at least one
   not "working", since only a trigger makes the commander ask) and a current option consistent
   with it (a finished option's item is in the inventory).
6. **Reflection augmentation** (40%): both agents stale, the thesis's synthetic prior "You
   previously chose X. It failed after N steps." (X a wrong option) put first, the reflection
   prompt of 6.7.2, and a reply with a "reflection" diagnosis. A stale state without the prior
   is rendered half the time with the reflection prompt too (what the commander sends at run
   time with ``hrl.reflection: true``) and half the time with the plain prompt (reflection off).
7. **ChatML** messages rendered by ``services/commander/prompts.py``, the functions the
   commander uses at run time, so the training text is exactly the inference text.
8. **Split** 90/10 at random, then the train part duplicated (x2): 2,160 / 120 for 1,200.

Replies carry a state-derived ``dag_check`` rather than free prose (``DatasetConfig.dag_check``):
by default a checklist over the subtasks in DAG order that names the option of each ready item
("wood 1 done; stone 0 ready COLLECT_STONE; pickaxe 0 needs wood 1 stone 0 blocked; ...
Feasible: COLLECT_STONE, BUILD_BRIDGE."), honest reasoning the model can learn exactly, each
step one lookup of a value it can copy.
"""

from __future__ import annotations

import json
import random
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from dagcraft.contracts import Trigger
from dagcraft.services.commander import prompts
from dagcraft.services.commander.oracle import oracle_plan
from dagcraft.services.commander.scaffolds import (
    checklist,
    checklist_steps,
    checklist_truth,
    drive_steps,
)
from dagcraft.world import WorldSpec, load_world

TRIGGER_NAMES = {Trigger.NONE: "working", Trigger.SUCCESS: "finished", Trigger.STALE: "stale"}
DAG_CHECKS = ("named", "checklist", "inventory", "feasible", "plan", "walk")


@dataclass
class DatasetConfig:
    """How the dataset is drawn (the thesis's values by default)."""

    n: int = 1200
    """Examples before the split and the duplication."""
    seed: int = 0
    """One seed for every random choice: the same seed gives the same files."""
    soa_p: float = 0.1
    """Probability that one held inventory item is zeroed before labelling (SOA)."""
    reflection_p: float = 0.4
    """Share of examples with the synthetic failure prior and the reflection prompt."""
    val_fraction: float = 0.1
    """Held-out share (validation), taken before the duplication."""
    train_copies: int = 2
    """How many times the training part is repeated (the thesis's 2x)."""
    stale_steps: int = 150
    """T_stale quoted by the reflection prompt (the commander's configured value)."""
    dag_check: str = "named"
    """What the reply's ``dag_check`` reasons before naming the feasible options:
    ``named`` (default) walks the subtasks in DAG order, each item's value and, for an item
    not had, the values of what it needs, and names the option of each ready item ("iron 0
    needs pickaxe 1 ready MINE_IRON; sword 0 needs iron 0 blocked; ..."), so every step is one
    lookup and the feasible list a copy; ``checklist`` is the same without the option names;
    ``inventory`` restates the nine values, then the feasible list; ``feasible`` names the
    feasible options only (the thesis's one sentence). SmolLM2-135M learned the format, not
    the decisions, with ``feasible``; copied the values but mapped them to options badly with
    ``inventory``; reached 94.2% with ``checklist`` and 100% with ``named`` (docs/finetune.md).
    ``plan`` is ``named`` followed by the oracle's allocation written step by step
    (``scaffolds.plan_steps``): across worlds a model that reads the checklist right still has to
    allocate, and ``named`` goes from the feasible list straight to the options. ``walk`` is
    ``plan`` with the walk back from the goal before it (``scaffolds.walk_steps``: which items
    the goal still needs, one flag per item, the plan's ``not needed`` repeating it) and each
    leftover agent's line listing the subtasks it may join."""

    def validate(self) -> None:
        checks = [
            (self.n >= 10, "n", "must be >= 10"),
            (0.0 <= self.soa_p <= 1.0, "soa_p", "must be in [0, 1]"),
            (0.0 <= self.reflection_p <= 1.0, "reflection_p", "must be in [0, 1]"),
            (0.0 < self.val_fraction < 1.0, "val_fraction", "must be in (0, 1)"),
            (self.train_copies >= 1, "train_copies", "must be >= 1"),
            (self.dag_check in DAG_CHECKS, "dag_check", f"must be one of {', '.join(DAG_CHECKS)}"),
        ]
        for ok, key, msg in checks:
            if not ok:
                raise ValueError(f"dataset: {key}: {msg}")


@dataclass
class Example:
    """One conversation and what it was drawn from (``meta`` travels in the JSONL for eval)."""

    messages: list[dict[str, str]]
    phase: int
    bits: int
    """The inventory shown in the prompt and labelled (after SOA)."""
    source_bits: int
    """The reachable inventory it was drawn from (before SOA)."""
    label: tuple[int, ...]
    soa: bool
    prior: bool
    reflection_prompt: bool
    options: tuple[int, ...]
    triggers: tuple[int, ...]
    meta: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = asdict(self)
        msgs = d.pop("messages")
        extra = d.pop("meta")  # what a caller adds (the world and its kind, across worlds)
        return {"messages": msgs, "meta": {**extra, **d} if extra else d}


# ---- states and phases ---------------------------------------------------------------------------


def reachable_states(spec: WorldSpec) -> list[int]:
    """Every inventory reachable from the empty one by doing feasible subtasks, sorted."""
    return list(spec.reachable_inventories())


def subtask_depths(spec: WorldSpec) -> dict[str, int]:
    """DAG depth of each subtask (``WorldSpec.subtask_depths``)."""
    return spec.subtask_depths


def n_phases(spec: WorldSpec) -> int:
    return max(subtask_depths(spec).values()) + 1


def phase_of(spec: WorldSpec, bits: int) -> int:
    """The depth of the shallowest subtask whose item is not had yet (the frontier); the
    finished inventory belongs to the last phase."""
    depth = subtask_depths(spec)
    todo = [depth[s.name] for s in spec.subtasks if not bits & spec.bits([s.produces])]
    return min(todo) if todo else n_phases(spec) - 1


def phases(spec: WorldSpec) -> dict[int, list[int]]:
    """Phase -> its reachable inventories (every phase of the DAG, each non-empty)."""
    out: dict[int, list[int]] = {p: [] for p in range(n_phases(spec))}
    for bits in reachable_states(spec):
        out[phase_of(spec, bits)].append(bits)
    return out


# ---- reply texts ---------------------------------------------------------------------------------


def dag_check_text(spec: WorldSpec, bits: int, style: str = "named") -> str:
    """The reply's reasoning for the inventory ``bits`` (``DatasetConfig.dag_check``), ending
    with the options the DAG allows now, in topological order (``plan``: then the oracle's
    allocation; ``walk``: the goal's needs, then the allocation). ``named``, ``plan`` and ``walk`` are the hf scaffold's steps answered with the truth
    (``scaffolds.checklist_steps``, ``plan_steps``): the label and the scaffold are one form."""
    if style in ("named", "plan", "walk"):
        steps = checklist_steps(checklist(spec, plan=style == "plan", walk=style == "walk"),
                                truth=checklist_truth(spec, bits))  # fmt: skip
        return drive_steps(steps)[0]
    order = [spec.subtask_by_name[n] for n in spec.topo_order]
    available = spec.available(bits)
    feasible = [s for s in order if s in available]
    names = ", ".join(s.option for s in feasible) or "none (all done)"
    if style == "feasible":
        return f"Feasible: {names}."
    if style == "inventory":
        held = ", ".join(f"{k}: {v}" for k, v in spec.inventory_dict(bits).items())
        return f"{held}. Feasible: {names}."
    if style != "checklist":
        raise ValueError(f"dag_check: unknown style {style!r} (allowed: {', '.join(DAG_CHECKS)})")
    inv = spec.inventory_dict(bits)
    steps = []
    for s in order:
        if inv[s.produces]:
            steps.append(f"{s.produces} 1 done")
            continue
        needs = "".join(f" {n} {inv[n]}" for n in s.requires)
        verdict = "ready" if all(inv[n] for n in s.requires) else "blocked"
        steps.append(f"{s.produces} 0{' needs' + needs if needs else ''} {verdict}")
    return f"{'; '.join(steps)}. Feasible: {names}."


def diagnosis_text(spec: WorldSpec, option: int, bits: int) -> str:
    """Why ``option`` failed or was the wrong call for the inventory ``bits``."""
    opt = spec.options[option]
    if opt.is_idle:
        return f"{opt.name} makes no progress."
    if bits & opt.produces_bit:
        return f"{opt.name} is done already."
    missing = [n for n in spec.names(opt.requires_bits) if not bits & spec.bits([n])]
    if missing:
        return f"{opt.name} needs {' + '.join(missing)} first."
    return f"{opt.name} was allowed but is not the plan."


def prior_text(spec: WorldSpec, option: int, steps: int) -> str:
    """The thesis's synthetic failure prefix (6.9.1)."""
    return f"You previously chose {spec.options[option].name}. It failed after {steps} steps."


# ---- drawing examples ----------------------------------------------------------------------------


def _soa(spec: WorldSpec, bits: int, rng: random.Random, p: float) -> tuple[int, bool]:
    """Zero one held item with probability ``p`` (drawn for every example, so the random stream
    does not depend on the state)."""
    hit = rng.random() < p
    held = [i for i in range(len(spec.items)) if bits >> i & 1]
    pick = rng.randrange(len(held)) if held else 0
    if hit and held:
        return bits & ~(1 << held[pick]), True
    return bits, False


def _agent_options(spec: WorldSpec, agent: int) -> list[int]:
    """The non-idle options an agent is responsible for (what the commander could give it)."""
    return [o.index for o in spec.options if not o.is_idle and agent in o.agents]


def _statuses(
    spec: WorldSpec, bits: int, rng: random.Random, *, stale_all: bool
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Current option and trigger per agent, consistent with the inventory: a finished option's
    item is had (else that agent is stale instead); at least one agent has a trigger."""
    n = spec.n_agents
    while True:
        if stale_all:
            triggers = [Trigger.STALE] * n
        else:
            triggers = [
                rng.choice((Trigger.NONE, Trigger.SUCCESS, Trigger.SUCCESS, Trigger.STALE))
                for _ in range(n)
            ]
        options = []
        for a in range(n):
            own = _agent_options(spec, a) or [spec.idle_index]
            done = [o for o in own if bits & spec.options[o].produces_bit]
            if triggers[a] == Trigger.SUCCESS and not done:
                triggers[a] = Trigger.STALE
            if triggers[a] == Trigger.SUCCESS:
                options.append(rng.choice(done))
            elif triggers[a] == Trigger.STALE:
                options.append(rng.choice(own))
            else:  # working: on something the DAG allows, or idle
                ok = [o for o in own if spec.option_feasible(o, bits)] or [spec.idle_index]
                options.append(rng.choice(ok))
        if any(t != Trigger.NONE for t in triggers):
            return tuple(options), tuple(triggers)


def draw_example(
    spec: WorldSpec, source_bits: int, phase: int, rng: random.Random, cfg: DatasetConfig
) -> Example:
    """One conversation for a reachable inventory (the random draws in a fixed order)."""
    bits, soa = _soa(spec, source_bits, rng, cfg.soa_p)
    label = oracle_plan(spec, bits)
    prior = rng.random() < cfg.reflection_p
    options, triggers = _statuses(spec, bits, rng, stale_all=prior)
    prior_str = None
    diagnosis = None
    if prior:
        # The "incorrect option" of the prior: one an agent had that is not the oracle's for it.
        agent = rng.randrange(spec.n_agents)
        wrong = [o for o in _agent_options(spec, agent) if o != label[agent]]
        bad = rng.choice(wrong) if wrong else options[agent]
        options = tuple(bad if a == agent else o for a, o in enumerate(options))
        steps = cfg.stale_steps + 10 * rng.randrange(0, 2 * cfg.stale_steps // 10 + 1)
        prior_str = prior_text(spec, bad, steps)
        diagnosis = diagnosis_text(spec, bad, bits)
    state = prompts.PromptState(bits, options, triggers)
    reflection_prompt = prior or (state.stale and rng.random() < 0.5)
    if reflection_prompt and diagnosis is None:
        stale = next(a for a, t in enumerate(triggers) if t == Trigger.STALE)
        diagnosis = diagnosis_text(spec, options[stale], bits)
    msgs = prompts.messages(
        spec, state, reflection=reflection_prompt, stale_steps=cfg.stale_steps, prior=prior_str
    )
    reply = prompts.reply_text(
        spec,
        label,
        dag_check=dag_check_text(spec, bits, cfg.dag_check),
        reflection=diagnosis,
    )
    msgs.append({"role": "assistant", "content": reply})
    return Example(
        messages=msgs, phase=phase, bits=bits, source_bits=source_bits, label=label, soa=soa,
        prior=prior, reflection_prompt=reflection_prompt, options=options, triggers=triggers,
    )  # fmt: skip


def build_examples(spec: WorldSpec, cfg: DatasetConfig) -> list[Example]:
    """``cfg.n`` examples, the phases equally represented (remainders to the early phases)."""
    cfg.validate()
    rng = random.Random(cfg.seed)
    by_phase = phases(spec)
    k = len(by_phase)
    out: list[Example] = []
    for p, states in by_phase.items():
        count = cfg.n // k + (1 if p < cfg.n % k else 0)
        order: list[int] = []
        while len(order) < count:  # every state once before any repeats
            block = list(states)
            rng.shuffle(block)
            order += block
        out += [draw_example(spec, b, p, rng, cfg) for b in order[:count]]
    rng.shuffle(out)
    return out


def split(examples: Sequence[Example], cfg: DatasetConfig) -> tuple[list[Example], list[Example]]:
    """(train, val): a random 90/10 split (the examples are already shuffled), then the train
    part repeated ``train_copies`` times, each copy shuffled."""
    n_val = max(1, round(len(examples) * cfg.val_fraction))
    val, train = list(examples[:n_val]), list(examples[n_val:])
    rng = random.Random(cfg.seed + 1)
    out: list[Example] = []
    for _ in range(cfg.train_copies):
        copy = list(train)
        rng.shuffle(copy)
        out += copy
    return out, val


# ---- stats and files -----------------------------------------------------------------------------


def stats(spec: WorldSpec, train: Sequence[Example], val: Sequence[Example],
          raw: Sequence[Example]) -> dict:  # fmt: skip
    """Counts per phase, per option (label, per agent), per augmentation and trigger."""

    def part(exs: Sequence[Example]) -> dict:
        n = len(exs) or 1
        per_option = {
            f"agent_{a}": dict(sorted(Counter(spec.options[e.label[a]].name for e in exs).items()))
            for a in range(spec.n_agents)
        }
        return {
            "examples": len(exs),
            "per_phase": {str(p): c for p, c in sorted(Counter(e.phase for e in exs).items())},
            "per_option": per_option,
            "augmentation": {
                "soa": sum(e.soa for e in exs),
                "soa_rate": round(sum(e.soa for e in exs) / n, 4),
                "prior": sum(e.prior for e in exs),
                "prior_rate": round(sum(e.prior for e in exs) / n, 4),
                "reflection_prompt": sum(e.reflection_prompt for e in exs),
                "plain": sum(not e.soa and not e.prior for e in exs),
            },
            "triggers": dict(
                sorted(Counter("+".join(TRIGGER_NAMES[t] for t in e.triggers) for e in exs).items())
            ),
            "distinct_inventories": len({e.bits for e in exs}),
        }

    by_phase = phases(spec)
    train_bits = {e.bits for e in train}
    return {
        "world": spec.name,
        "reachable_states": sum(len(v) for v in by_phase.values()),
        "phases": {str(p): {"states": len(v), "frontier_depth": p} for p, v in by_phase.items()},
        "raw": part(raw),
        "train": part(train),
        "val": part(val),
        "val_inventories_unseen_in_train": sum(e.bits not in train_bits for e in val),
    }


def write_jsonl(path: Path, examples: Sequence[Example]) -> None:
    with path.open("w", encoding="utf-8") as f:
        for e in examples:
            f.write(json.dumps(e.to_json()) + "\n")


def read_jsonl(path: str | Path) -> list[dict]:
    with Path(path).open(encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def make_dataset(world: str | Path | None, out: str | Path, cfg: DatasetConfig) -> dict:
    """Build, split and write ``train.jsonl``, ``val.jsonl`` and ``stats.json`` under ``out``;
    returns the stats."""
    spec = load_world(world)
    raw = build_examples(spec, cfg)
    train, val = split(raw, cfg)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_jsonl(out / "train.jsonl", train)
    write_jsonl(out / "val.jsonl", val)
    report = stats(spec, train, val, raw)
    report["config"] = asdict(cfg)
    report["world_source"] = spec.source
    (out / "stats.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report
