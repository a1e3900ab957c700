"""The world generator: seeded random cooperative crafting worlds, written as YAML world files
that the validator accepts (``dagcraft world generate``).

A generated world is a layered DAG, ``depth`` layers from the resources to the goal:

- layer 0: ``branches`` raw resources, each gathered by one agent (roles spread round-robin);
- layers 1 .. depth-2: ``branches`` crafted items each, made at a few shared stations (like the
  thesis's workbench) from one item of the layer below (so the layers are real) and sometimes
  one more from further down; some need every responsible agent, and some two of them standing
  in the zone together (``agents_required: 2``);
- the last layer: the goal (terminal), made from every item of the layer below;
- with a river: a crossing subtask at the near bank (two agents together when there are two)
  opens the crossing; the goal lies beyond the river and needs it, as the thesis's gold needs
  its bridge; with ``enemy``: an enemy on the far side guards the goal (it must be beaten
  first);
- ``traps``: subtasks that pay more than their layer's honest work and lead nowhere the goal
  needs; half of them also use up (``consumes``) the item they required, which must be made
  again: the thesis's reward-hacking "Furnace", in spirit. The oracle never chooses a trap
  (``WorldSpec.goal_relevant``); a commander that does slows the team down.
- the shaping potential counts moves along paths (``shaping: {distance: path}``): targets are
  placed at random, so the straight line of eq. 23 would often point into the river.

Every item below the goal is a prerequisite of the goal. Names come from one of two disjoint
vocabularies (``train``, ``heldout``: a commander fine-tuned on one can be judged on worlds
whose every name it never saw); zones are placed apart, resources near the spawn side.
Parameters out of range, or a world that cannot be laid out on the grid asked for, are a
:class:`WorldGenError` naming the parameter.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

import yaml

from dagcraft.world import WorldSpec, parse_world_text

__all__ = [
    "LIMITS",
    "MAX_ITEMS",
    "VOCABULARIES",
    "GenParams",
    "WorldGenError",
    "generate",
    "generate_text",
]

#: The range of each parameter (inclusive).
LIMITS = {"agents": (1, 6), "depth": (3, 7), "branches": (1, 4), "traps": (0, 4),
          "width": (24, 128), "height": (24, 128)}  # fmt: skip


#: At most this many items: the simulator, the planner and the oracle tabulate every inventory
#: (2**items rows).
MAX_ITEMS = 14


class WorldGenError(ValueError):
    """A generator parameter is out of range or asks for a world that cannot be laid out;
    ``param`` names it."""

    def __init__(self, param: str, message: str):
        super().__init__(f"{param}: {message}")
        self.param = param


@dataclass(frozen=True)
class Vocabulary:
    """Names a world is built from (two vocabularies share none)."""

    resources: tuple[str, ...]
    crafts: tuple[str, ...]
    stations: tuple[str, ...]
    goals: tuple[str, ...]
    crossings: tuple[str, ...]
    traps: tuple[str, ...]
    verbs: tuple[str, str, str, str, str]  # gather, craft, build (crossing), claim (goal), trap
    foe: tuple[str, str]  # (the enemy's display name, the fight option's verb)


VOCABULARIES: dict[str, Vocabulary] = {
    "train": Vocabulary(
        resources=("flint", "reed", "clay", "resin", "hide", "salt", "bark", "copper"),
        crafts=(
            "rope",
            "brick",
            "glass",
            "glue",
            "leather",
            "bronze",
            "lens",
            "wheel",
            "pulley",
            "lantern",
            "saddle",
            "anchor",
            "mast",
            "compass",
            "kiln",
            "loom",
            "barrel",
            "ladder",
            "chisel",
            "quiver",
        ),
        stations=("workshop", "forge", "mill", "yard"),
        goals=("beacon", "relic", "crown", "signal"),
        crossings=("ferry", "raft", "causeway"),
        traps=("trinket", "idol", "bauble", "figurine"),
        verbs=("GATHER", "MAKE", "BUILD", "CLAIM", "CARVE"),
        foe=("Warden", "DEFEAT"),
    ),
    "heldout": Vocabulary(
        resources=("quartz", "lichen", "cobalt", "amber", "moss", "basalt", "kelp", "obsidian"),
        crafts=(
            "prism",
            "tincture",
            "alloy",
            "ward",
            "sigil",
            "chalice",
            "gear",
            "spindle",
            "lattice",
            "censer",
            "phial",
            "astrolabe",
            "tapestry",
            "filament",
            "reliquary",
            "keystone",
            "lodestar",
            "crucible",
            "pendulum",
            "harp",
        ),
        stations=("atelier", "foundry", "grotto", "observatory"),
        goals=("orrery", "monolith", "aurora", "zenith"),
        crossings=("skybridge", "zipline", "gondola"),
        traps=("curio", "bangle", "totem", "gewgaw"),
        verbs=("HARVEST", "TEMPER", "RAISE", "SEIZE", "POLISH"),
        foe=("Sentinel", "VANQUISH"),
    ),
}


@dataclass(frozen=True)
class GenParams:
    seed: int = 0
    agents: int = 2
    depth: int = 4
    branches: int = 2
    traps: int = 0
    width: int | None = None  # None: drawn from 40..64
    height: int | None = None
    river: bool | None = None  # None: drawn (two worlds in three have one)
    enemy: str = "none"  # none | static | dynamic
    vocab: str = "train"
    name: str | None = None  # default gen-<vocab>-s<seed>-k<agents>-d<depth>-b<branches>-t<traps>

    def check(self) -> None:
        for key in ("agents", "depth", "branches", "traps"):
            lo, hi = LIMITS[key]
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
                raise WorldGenError(key, f"must be an integer in [{lo}, {hi}], got {value!r}")
        for key in ("width", "height"):
            value = getattr(self, key)
            lo, hi = LIMITS[key]
            if value is not None and not lo <= value <= hi:
                raise WorldGenError("size", f"{key} must be in [{lo}, {hi}], got {value}")
        if self.enemy not in ("none", "static", "dynamic"):
            raise WorldGenError("enemy", f"must be none, static or dynamic, got {self.enemy!r}")
        if self.vocab not in VOCABULARIES:
            raise WorldGenError(
                "vocab", f"must be one of {', '.join(VOCABULARIES)}, got {self.vocab!r}"
            )
        v = VOCABULARIES[self.vocab]
        need_crafts = self.branches * (self.depth - 2)
        if need_crafts > len(v.crafts):
            raise WorldGenError(
                "depth", f"{self.depth} layers of {self.branches} crafted items need {need_crafts} "
                f"names; the {self.vocab} vocabulary has {len(v.crafts)} (lower --depth or --branches)",
            )  # fmt: skip
        if self.branches > len(v.resources):
            raise WorldGenError("branches", f"at most {len(v.resources)} resources")


@dataclass
class _Sub:
    name: str
    option: str
    target: str
    reward: float
    agents: list[int]
    requires: list[str] = field(default_factory=list)
    agents_required: int = 1
    terminal: bool = False
    consumes: list[str] = field(default_factory=list)
    far: bool = False  # beyond the river


def _rects_apart(a, b, gap: int) -> bool:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    return ax + aw + gap <= bx or bx + bw + gap <= ax or ay + ah + gap <= by or by + bh + gap <= ay


def generate(params: GenParams) -> dict:
    """The world file of ``params`` as YAML-ready data (checked by the validator)."""
    text = generate_text(params)
    return yaml.safe_load(text)


def generate_text(params: GenParams) -> str:
    """The world file of ``params`` as YAML text; the validator accepts it (checked)."""
    params.check()
    rng = random.Random(params.seed)
    v = VOCABULARIES[params.vocab]
    k, depth, branches = params.agents, params.depth, params.branches
    width = params.width or rng.choice((40, 48, 56, 64))
    height = params.height or rng.choice((40, 48, 56, 64))
    river = params.river if params.river is not None else rng.random() < 2 / 3
    enemy = params.enemy != "none"
    if enemy and not river:
        river = True  # the enemy guards the far side: a world with an enemy has a river
    items = branches * (depth - 1) + 1 + river + enemy + params.traps
    if items > MAX_ITEMS:
        raise WorldGenError(
            "depth", f"{depth} layers of {branches} items, {params.traps} traps"
            f"{', a crossing' if river else ''}{', an enemy' if enemy else ''} make {items} items; "
            f"at most {MAX_ITEMS} (the simulator and the oracle keep a table over every "
            "inventory, 2**items rows): lower --depth, --branches or --traps",
        )  # fmt: skip

    resources = rng.sample(v.resources, branches)
    crafts = rng.sample(v.crafts, branches * (depth - 2))
    stations = rng.sample(v.stations, min(len(v.stations), max(1, math.ceil(branches / 2) + 1)))
    goal = rng.choice(v.goals)
    gather, make, build, claim, carve = v.verbs
    subs: list[_Sub] = []
    layers: list[list[str]] = [[]]
    for i, item in enumerate(resources):  # layer 0: one gatherer each, round-robin
        agents = sorted(
            {i % k} | ({(i + branches) % k} if k > branches and i + branches < k else set())
        )
        subs.append(_Sub(item, f"{gather}_{item.upper()}", item, 2.0, agents))
        layers[0].append(item)
    for layer in range(1, depth - 1):  # the crafted layers
        layers.append([])
        for j in range(branches):
            item = crafts[(layer - 1) * branches + j]
            reqs = [rng.choice(layers[layer - 1])]
            if rng.random() < 0.5:
                extra = [x for lay in layers[:layer] for x in lay if x not in reqs]
                if extra:
                    reqs.append(rng.choice(extra))
            agents = list(range(k)) if rng.random() < 0.6 or k == 1 else sorted(
                rng.sample(range(k), rng.randint(1, k)))  # fmt: skip
            together = 2 if len(agents) >= 2 and rng.random() < 0.3 else 1
            subs.append(_Sub(item, f"{make}_{item.upper()}", rng.choice(stations), 2.0 + layer,
                             agents, reqs, together))  # fmt: skip
            layers[layer].append(item)
    # every item below the goal is needed: an unused one joins an item of the next layer
    used = {r for s in subs for r in s.requires}
    by_name = {s.name: s for s in subs}
    for layer in range(0, depth - 2):
        for item in layers[layer]:
            if item not in used:
                by_name[rng.choice(layers[layer + 1])].requires.append(item)
                used.add(item)
    last = layers[depth - 2]
    finisher = sorted(rng.sample(range(k), 1)) if k > 1 and rng.random() < 0.5 else list(range(k))
    goal_sub = _Sub(goal, f"{claim}_{goal.upper()}", goal, 15.0, finisher, list(last), terminal=True,
                    far=river)  # fmt: skip
    extra_subs: list[_Sub] = []
    crossing_item = None
    if river:
        crossing_item = rng.choice(v.crossings)
        extra_subs.append(_Sub(crossing_item, f"{build}_{crossing_item.upper()}", crossing_item,
                               3.0, list(range(k)), [rng.choice(layers[0])], min(2, k)))  # fmt: skip
        goal_sub.requires.append(crossing_item)
    if enemy:
        foe_display, fight = v.foe
        foe = foe_display.lower()
        extra_subs.append(_Sub(foe, f"{fight}_{foe_display.upper()}", "enemy", 10.0,
                               list(range(k)), [*goal_sub.requires]))  # fmt: skip
        goal_sub.requires = [foe]
    trap_subs = []
    for t in range(params.traps):
        item = v.traps[t % len(v.traps)] + ("" if t < len(v.traps) else str(t))
        layer = min(rng.randint(0, depth - 2), rng.randint(0, depth - 2))  # early ones: cheap bait
        need = rng.choice(layers[layer])
        trap = _Sub(item, f"{carve}_{item.upper()}", item, round(1.5 * (2.0 + layer), 1),
                    list(range(k)), [need])  # fmt: skip
        if t % 2 == 1:  # every other trap uses up what it took
            trap.consumes = [need]
        trap_subs.append(trap)
    subs = [*subs, *extra_subs, goal_sub, *trap_subs]

    doc = _layout(params, rng, subs, width, height, river, crossing_item, enemy, goal_sub)
    text = _dump(doc, params)
    spec = parse_world_text(text, "<generated world>")  # the validator's word
    _check_goal_reachable(spec)
    return text


def _layout(params, rng, subs, width, height, river, crossing_item, enemy, goal_sub) -> dict:
    """Zones on the grid: resources and stations on the spawn side, the goal (and the enemy's
    territory) beyond the river, the crossing's site at the near bank; zones kept apart."""
    zones: dict[str, list[int]] = {}
    placed: list[tuple[int, int, int, int]] = []
    doc: dict = {}
    near = (0, 0, width, height)
    far = None
    if river:
        rx = int(width * rng.uniform(0.5, 0.62))
        rw = rng.choice((2, 3, 4))
        cy = rng.randint(height // 4, 3 * height // 4 - 4)
        doc["terrain"] = {"river": {"at": [rx, 0], "size": [rw, height]},
                          "crossing": {"at": [rx, cy], "size": [rw, 4], "opens_with": crossing_item}}  # fmt: skip
        placed.append((rx, 0, rw, height))
        near = (0, 0, rx, height)
        far = (rx + rw, 0, width - rx - rw, height)
        site = (rx - 4, cy, 4, 4)  # the crossing's site, at the near bank beside the crossing
        zones[crossing_item] = list(site)
        placed.append(site)
    targets: list[tuple[str, bool]] = []
    seen = set(zones)
    for s in subs:
        if s.target in seen or s.target == "enemy":
            continue
        seen.add(s.target)
        targets.append((s.target, s.far))
    for name, is_far in targets:
        box = far if is_far else near
        size = 2 if name == goal_sub.target else rng.choice((3, 4, 5))
        for _attempt in range(400):
            x = rng.randint(box[0] + 1, max(box[0] + 1, box[0] + box[2] - size - 1))
            y = rng.randint(box[1] + 1, max(box[1] + 1, box[1] + box[3] - size - 1))
            rect = (x, y, size, size)
            if all(_rects_apart(rect, other, 3) for other in placed):
                zones[name] = list(rect)
                placed.append(rect)
                break
        else:
            raise WorldGenError(
                "size", f"{width}x{height} is too small to lay out {len(targets) + 1} zones apart; "
                "try a larger --size or fewer --branches/--traps",
            )  # fmt: skip
    doc["zones"] = {name: {"at": r[:2], "size": r[2:],
                           "display": name.replace("_", " ").title()} for name, r in zones.items()}  # fmt: skip
    doc["spawn"] = {"at": list(near[:2]), "size": list(near[2:])}
    if enemy:
        fx, fy, fw, fh = far
        gx, gy = zones[goal_sub.target][:2]
        foe_display = VOCABULARIES[params.vocab].foe[0]
        doc["enemy"] = {"display": foe_display, "hp": 100, "damage_solo": 10, "damage_both": 50,
                        "mode": params.enemy, "home": [min(max(gx - 4, fx), fx + fw - 1), gy],
                        "territory": {"at": [fx, fy], "size": [fw, fh]}, "move_every": 2,
                        "attack": 4, "reach": 1}  # fmt: skip
    doc["_subs"] = subs
    doc["_size"] = (width, height)
    return doc


def _dump(doc: dict, params: GenParams) -> str:
    width, height = doc.pop("_size")
    subs = doc.pop("_subs")
    items = [s.name for s in subs]
    name = params.name or (f"gen-{params.vocab}-s{params.seed}-k{params.agents}-d{params.depth}-"
                           f"b{params.branches}-t{params.traps}")  # fmt: skip
    out = {
        "name": name,
        "grid": {"width": width, "height": height},
        "agents": params.agents,
        "episode_length": 800,
        "step_penalty": -0.01,
        "agent_hp": 100,
        "items": items,
        "spawn": doc["spawn"],
    }
    if "terrain" in doc:
        out["terrain"] = doc["terrain"]
    out["zones"] = doc["zones"]
    if "enemy" in doc:
        out["enemy"] = doc["enemy"]
    out["subtasks"] = []
    for s in subs:
        entry = {"name": s.name, "option": s.option, "target": s.target, "produces": s.name,
                 "reward": s.reward, "agents": s.agents}  # fmt: skip
        if s.requires:
            entry["requires"] = list(dict.fromkeys(s.requires))
        if s.agents_required > 1:
            entry["agents_required"] = s.agents_required
        if s.terminal:
            entry["terminal"] = True
        if s.consumes:
            entry["consumes"] = s.consumes
        out["subtasks"].append(entry)
    out["idle_option"] = "IDLE"
    out["observation"] = {"inventory_slots": max(10, len(items)), "normalize_positions": True}
    # the shaping pull follows the paths around the river (the straight line of eq. 23 leads
    # into the water when a target is not in line with the crossing)
    out["shaping"] = {"distance": "path"}
    header = (f"# Generated by `dagcraft world generate --seed {params.seed} --agents {params.agents} "
              f"--depth {params.depth} --branches {params.branches} --traps {params.traps} "
              f"--size {width}x{height} --vocab {params.vocab}` (dagcraft/worldgen.py).\n")  # fmt: skip
    return header + yaml.safe_dump(out, sort_keys=False, default_flow_style=None, width=100)


def _check_goal_reachable(spec: WorldSpec) -> None:
    """The goal can be made from the empty inventory by goal-relevant subtasks (the oracle's
    path exists): a generator bug otherwise, never the user's."""
    goal = spec.bits(spec.subtask_by_name[g].produces for g in spec.goal_subtasks)
    assert any(bits & goal == goal for bits in spec.reachable_inventories()), spec.name
