"""The declarative world spec: grid, zones, items, subtasks, enemy — and what follows from them.

A world is a YAML file (``worlds/thesis.yaml`` is the default). Nothing about the crafting DAG is
written as code: the dependency graph, its topological order, the Meta-Controller's options
(thesis Table 4), the Mixing Board's weight targets and the feasible-set test used by the
guardrails are all derived here from each subtask's ``requires``/``produces``.

Inventory convention: every item is a 0/1 flag (had or not), so an inventory is an ``int``
bit set with bit ``i`` = item ``i`` of ``WorldSpec.items``. A milestone therefore pays once per
episode, and "an option succeeds when its item's count rises" means "when its bit is set".
"""

from __future__ import annotations

import hashlib
import heapq
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from dagcraft.yamlpos import ConfigError, Located, load_file, load_text

__all__ = [
    "ConfigError",
    "Enemy",
    "Option",
    "Rect",
    "Subtask",
    "Target",
    "WorldSpec",
    "Zone",
    "default_world_path",
    "load_world",
]

MAX_ITEMS = 16  # inventories are bit sets; the simulator's lookup tables are 2**items wide
ENEMY_TARGET = "enemy"


@dataclass(frozen=True)
class Rect:
    """An axis-aligned block of cells: columns x..x+w-1, rows y..y+h-1."""

    x: int
    y: int
    w: int
    h: int

    @property
    def center(self) -> tuple[float, float]:
        return (self.x + (self.w - 1) / 2.0, self.y + (self.h - 1) / 2.0)

    def contains(self, x: int, y: int) -> bool:
        return self.x <= x < self.x + self.w and self.y <= y < self.y + self.h

    def cells(self) -> list[tuple[int, int]]:
        return [
            (x, y) for y in range(self.y, self.y + self.h) for x in range(self.x, self.x + self.w)
        ]

    def overlaps(self, other: Rect) -> bool:
        return not (
            self.x + self.w <= other.x
            or other.x + other.w <= self.x
            or self.y + self.h <= other.y
            or other.y + other.h <= self.y
        )


@dataclass(frozen=True)
class Zone:
    index: int
    name: str
    rect: Rect
    display: str


@dataclass(frozen=True)
class Subtask:
    index: int
    name: str
    option: str
    target: str  # a zone name or "enemy"
    produces: str
    reward: float
    agents: tuple[int, ...]  # agents responsible for its option (Table 4)
    requires: tuple[str, ...] = ()
    agents_required: int = 1  # agents that must stand in the zone when one interacts
    terminal: bool = False  # gaining its item ends the episode (the win)
    consumes: tuple[str, ...] = ()  # required items it uses up (they must be made again)


@dataclass(frozen=True)
class Enemy:
    display: str
    hp: int
    damage_solo: int
    damage_both: int
    mode: str  # "dynamic" (chases) or "static"
    home: tuple[int, int]
    territory: Rect
    move_every: int
    attack: int
    armor_item: str | None
    armor_factor: float
    reach: int


@dataclass(frozen=True)
class Target:
    """A place subtasks happen (a zone, or the enemy): the Mixing Board's weight groups and the
    Meta-Controller's option targets. ``index`` is the thesis's zone id (Table 4)."""

    index: int
    name: str
    display: str
    kind: str  # "zone" or "enemy"
    subtasks: tuple[str, ...]
    base_reward: float  # R_base of eq. 17: the best reward of its subtasks


@dataclass(frozen=True)
class Option:
    """A Meta-Controller option <initiation set, policy, termination> (thesis 6.2, Table 4)."""

    index: int
    name: str
    subtask: str | None  # None for IDLE
    target: int  # Target.index, -1 for IDLE
    agents: tuple[int, ...]
    requires_bits: int  # initiation: all these items had ...
    produces_bit: int  # ... and this one not yet; termination: this one gained (0 for IDLE)

    @property
    def is_idle(self) -> bool:
        return self.subtask is None


@dataclass(frozen=True)
class WorldSpec:
    name: str
    width: int
    height: int
    n_agents: int
    episode_length: int
    step_penalty: float
    agent_hp: int
    items: tuple[str, ...]
    spawn: Rect
    river: Rect | None
    crossing: Rect | None
    crossing_item: str | None
    zones: tuple[Zone, ...]
    enemy: Enemy | None
    subtasks: tuple[Subtask, ...]
    idle_option: str
    initial_options: tuple[str, ...]
    inventory_slots: int
    normalize_positions: bool
    d_max: float
    decay_trigger: str | None = None  # shaping.decay_trigger as written (None: derived)
    shaping_distance: str = "euclidean"  # shaping.distance: "euclidean" (eq. 23) or "path"
    source_yaml: str = field(default="", repr=False, compare=False)
    source: str = field(default="<string>", compare=False)

    # ---- items -------------------------------------------------------------------------------
    @cached_property
    def item_index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.items)}

    def bits(self, names: Iterable[str]) -> int:
        """The inventory bit set holding exactly ``names``."""
        out = 0
        for name in names:
            out |= 1 << self.item_index[name]
        return out

    def names(self, bits: int) -> list[str]:
        return [name for i, name in enumerate(self.items) if bits >> i & 1]

    @cached_property
    def inventory_table(self) -> np.ndarray:
        """(2**items, inventory_slots) float32: inventory bit set -> the observation's 0/1 slots
        (items in order, padded with zeros)."""
        n = len(self.items)
        table = np.zeros((1 << n, self.inventory_slots), np.float32)
        table[:, :n] = (np.arange(1 << n)[:, None] >> np.arange(n)) & 1
        return table

    def inventory_dict(self, bits: int) -> dict[str, int]:
        return {name: int(bits >> i & 1) for i, name in enumerate(self.items)}

    # ---- the DAG -----------------------------------------------------------------------------
    @cached_property
    def subtask_by_name(self) -> dict[str, Subtask]:
        return {s.name: s for s in self.subtasks}

    @cached_property
    def producer(self) -> dict[str, Subtask]:
        """item -> the subtask that produces it."""
        return {s.produces: s for s in self.subtasks}

    @cached_property
    def topo_order(self) -> tuple[str, ...]:
        """Subtask names in a topological order of the DAG (ties: declaration order)."""
        order = _topological(self.subtasks, self.producer)
        assert order is not None  # validated at load
        return tuple(order)

    @cached_property
    def goal_relevant(self) -> frozenset[str]:
        """The subtasks on a path to the goal: the terminal ones and their prerequisites (every
        subtask when the world has no terminal one). The others are traps: they pay, and lead
        nowhere the goal needs."""
        if not self.goal_subtasks:
            return frozenset(s.name for s in self.subtasks)
        out = set(self.goal_subtasks)
        for g in self.goal_subtasks:
            out |= self.prerequisites(g)
        return frozenset(out)

    @cached_property
    def path_distances(self) -> np.ndarray:
        """(targets, height, width) float32: the number of moves from each cell to each target's
        zone with the crossing open (4-connected; 0 inside the zone; river cells and cells that
        cannot reach it get one more than the farthest reachable cell); the enemy's row counts
        the moves to its home (inside its territory the shaping follows the enemy itself).
        ``shaping.distance: path`` makes the potential ``d_max - path distance``, so it points
        the way around the river."""
        passable = passable_cells(self, crossing_open=True)
        zones = {z.name: z for z in self.zones}
        out = np.zeros((len(self.targets), self.height, self.width), np.float32)
        for t in self.targets:
            if t.name in zones:
                sources = zones[t.name].rect.cells()
            elif t.name == ENEMY_TARGET and self.enemy is not None:
                sources = [tuple(self.enemy.home)]
            else:
                continue
            dist = np.full((self.height, self.width), -1, np.int64)
            todo = deque()
            for x, y in sources:
                dist[y, x] = 0
                todo.append((x, y))
            while todo:
                x, y = todo.popleft()
                for nx, ny in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
                    if (nx, ny) in passable and dist[ny, nx] < 0:
                        dist[ny, nx] = dist[y, x] + 1
                        todo.append((nx, ny))
            far = dist.max() + 1
            out[t.index] = np.where(dist < 0, far, dist)
        return out

    def still_needed(self, bits: int) -> set[str]:
        """The subtasks whose item the goal still needs, given the inventory ``bits``: the goal's
        (when not had) and, recursively, the producers of every missing item they require. An
        item already had needs nothing more (so a prerequisite that was used up is not made
        again unless something still missing requires it)."""
        need: set[str] = set()
        todo = [self.subtask_by_name[g].produces for g in self.goal_subtasks]
        if not todo:
            todo = [s.produces for s in self.subtasks]
        while todo:
            item = todo.pop()
            if bits >> self.item_index[item] & 1:
                continue
            sub = self.producer[item]
            if sub.name not in need:
                need.add(sub.name)
                todo.extend(sub.requires)
        return need

    @cached_property
    def bottleneck(self) -> str:
        """The subtask whose mastery starts the Mixing Board's shaping decay (thesis 5.6: "the
        critical Bridge bottleneck"): ``shaping.decay_trigger`` when the world names one, else
        the subtask that opens the river crossing, else the first subtask (in topological
        order) half way up to the goal, ``ceil(depth(goal) / 2)`` layers deep."""
        if self.decay_trigger is not None:
            return self.decay_trigger
        if self.crossing_item is not None:
            return self.producer[self.crossing_item].name
        depth = self.subtask_depths
        goal = max((depth[g] for g in self.goal_subtasks), default=max(depth.values()))
        half = math.ceil(goal / 2)
        return next(n for n in self.topo_order if depth[n] >= half)

    @cached_property
    def subtask_depths(self) -> dict[str, int]:
        """Each subtask's depth in the DAG: 0 with no requirements, else 1 + its deepest
        requirement's."""
        depth: dict[str, int] = {}
        for name in self.topo_order:
            reqs = self.subtask_by_name[name].requires
            depth[name] = 1 + max(depth[self.producer[r].name] for r in reqs) if reqs else 0
        return depth

    def prerequisites(self, subtask: str) -> set[str]:
        """All subtasks that must be done before ``subtask`` (transitively)."""
        out: set[str] = set()
        todo = list(self.subtask_by_name[subtask].requires)
        while todo:
            parent = self.producer[todo.pop()]
            if parent.name not in out:
                out.add(parent.name)
                todo.extend(parent.requires)
        return out

    @cached_property
    def goal_subtasks(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.subtasks if s.terminal)

    def available(self, bits: int) -> list[Subtask]:
        """Subtasks whose requirements are had and whose item is not: the feasible set."""
        out = []
        for s in self.subtasks:
            req = self.bits(s.requires)
            if bits & req == req and not bits >> self.item_index[s.produces] & 1:
                out.append(s)
        return out

    def reachable_inventories(self) -> tuple[int, ...]:
        """Every inventory reachable from the empty one by doing feasible subtasks, sorted."""
        return self._reachable

    @cached_property
    def _reachable(self) -> tuple[int, ...]:
        seen, todo = {0}, [0]
        while todo:
            bits = todo.pop()
            for sub in self.available(bits):
                nxt = (bits | self.bits([sub.produces])) & ~self.bits(sub.consumes)
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return tuple(sorted(seen))

    # ---- targets (zones with subtasks, and the enemy) -----------------------------------------
    @cached_property
    def targets(self) -> tuple[Target, ...]:
        seen: dict[str, list[Subtask]] = {}
        for s in self.subtasks:
            seen.setdefault(s.target, []).append(s)
        zones = {z.name: z for z in self.zones}
        out = []
        for i, (name, subs) in enumerate(seen.items()):
            if name == ENEMY_TARGET:
                assert self.enemy is not None
                display, kind = self.enemy.display, "enemy"
            else:
                display, kind = zones[name].display, "zone"
            out.append(
                Target(
                    index=i,
                    name=name,
                    display=display,
                    kind=kind,
                    subtasks=tuple(s.name for s in subs),
                    base_reward=max(s.reward for s in subs),
                )
            )
        return tuple(out)

    @cached_property
    def target_index(self) -> dict[str, int]:
        return {t.name: t.index for t in self.targets}

    def feasible_targets(self, bits: int) -> list[Target]:
        """Targets with at least one feasible subtask (the Mixing Board's guardrail mask)."""
        names = {s.target for s in self.available(bits)}
        return [t for t in self.targets if t.name in names]

    @cached_property
    def target_positions(self) -> tuple[tuple[float, float], ...]:
        """Static position of each target (zone centre; the enemy's home for the enemy)."""
        zones = {z.name: z for z in self.zones}
        out = []
        for t in self.targets:
            if t.kind == "enemy":
                assert self.enemy is not None
                out.append((float(self.enemy.home[0]), float(self.enemy.home[1])))
            else:
                out.append(zones[t.name].rect.center)
        return tuple(out)

    # ---- options (thesis Table 4) -------------------------------------------------------------
    @cached_property
    def options(self) -> tuple[Option, ...]:
        out = []
        for s in self.subtasks:
            out.append(
                Option(
                    index=len(out),
                    name=s.option,
                    subtask=s.name,
                    target=self.target_index[s.target],
                    agents=s.agents,
                    requires_bits=self.bits(s.requires),
                    produces_bit=self.bits([s.produces]),
                )
            )
        all_agents = tuple(range(self.n_agents))
        out.append(Option(len(out), self.idle_option, None, -1, all_agents, 0, 0))
        return tuple(out)

    @cached_property
    def option_index(self) -> dict[str, int]:
        return {o.name: o.index for o in self.options}

    @property
    def idle_index(self) -> int:
        return len(self.options) - 1

    def option_feasible(self, option: int | str, bits: int) -> bool:
        """The option's initiation set: IDLE always; else requirements had, item not had."""
        opt = self.options[self.option_index[option] if isinstance(option, str) else option]
        if opt.is_idle:
            return True
        return bits & opt.requires_bits == opt.requires_bits and not bits & opt.produces_bit

    @cached_property
    def initial_option_indices(self) -> tuple[int, ...]:
        return tuple(self.option_index[name] for name in self.initial_options)

    # ---- display names (the commander's prompt space) -----------------------------------------
    @cached_property
    def display_names(self) -> dict[str, str]:
        """target name -> display name shown to the commander."""
        return {t.name: t.display for t in self.targets}

    # ---- observation sizes --------------------------------------------------------------------
    @property
    def obs_dim_mixing(self) -> int:
        """Mixing-Board local obs: position (2) + goal code (3 bits, more when the world has
        over 7 targets: ``layout.goal_bits``) + inventory slots."""
        return 2 + max(3, len(self.targets).bit_length()) + self.inventory_slots

    @property
    def obs_dim_hrl(self) -> int:
        """Meta-Controller local obs: position (2) + enemy x, y, hp (3) + inventory + option."""
        return 2 + 3 + self.inventory_slots + len(self.options)

    @property
    def state_dim(self) -> int:
        """Global state for the centralized critic (options are appended by the learner)."""
        return 3 * self.n_agents + 3 + self.inventory_slots + 1

    @cached_property
    def sha256(self) -> str:
        return hashlib.sha256(self.source_yaml.encode()).hexdigest()


# =============================================================================================
# Loading and validation
# =============================================================================================

_TOP_KEYS = {
    "name": False,
    "grid": True,
    "agents": False,
    "episode_length": False,
    "step_penalty": False,
    "agent_hp": False,
    "items": True,
    "spawn": True,
    "terrain": False,
    "zones": True,
    "enemy": False,
    "subtasks": True,
    "idle_option": False,
    "initial_options": False,
    "observation": False,
    "shaping": False,
}


def default_world_path() -> Path:
    """The embedded default world (``worlds/thesis.yaml``)."""
    return Path(str(resources.files("dagcraft.worlds").joinpath("thesis.yaml")))


def suite_path() -> Path:
    """The embedded benchmark suite of worlds (``worlds/suite/``)."""
    return Path(str(resources.files("dagcraft.worlds").joinpath("suite")))


def load_world(path: str | Path | None = None) -> WorldSpec:
    """Load and validate a world spec file (the default world when ``path`` is None)."""
    located = load_file(path if path is not None else default_world_path())
    return parse_world(located)


def parse_world_text(text: str, source: str = "<string>") -> WorldSpec:
    return parse_world(load_text(text, source))


class _Reader:
    """Typed access into the located YAML tree; every failure names file, line and key."""

    def __init__(self, doc: Located):
        self.doc = doc

    def fail(self, path: tuple, message: str) -> ConfigError:
        return self.doc.error(path, message)

    def mapping(self, value: Any, path: tuple, allowed: Iterable[str] | None = None) -> dict:
        if not isinstance(value, dict):
            raise self.fail(path, f"expected a mapping, got {_kind(value)}")
        if allowed is not None:
            allowed = set(allowed)
            for key in value:
                if key not in allowed:
                    raise self.fail(
                        (*path, key), f"unknown key (allowed: {', '.join(sorted(allowed))})"
                    )
        return value

    def seq(self, value: Any, path: tuple) -> list:
        if not isinstance(value, list):
            raise self.fail(path, f"expected a list, got {_kind(value)}")
        return value

    def integer(self, value: Any, path: tuple, lo: int | None = None, hi: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(path, f"expected an integer, got {_kind(value)}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.fail(path, f"{value} is out of range [{lo}, {hi}]")
        return value

    def number(self, value: Any, path: tuple, lo: float | None = None) -> float:
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise self.fail(path, f"expected a finite number, got {_kind(value)}")
        if lo is not None and value < lo:
            raise self.fail(path, f"{value} must be >= {lo}")
        return float(value)

    def name(self, value: Any, path: tuple) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.fail(path, f"expected a non-empty name, got {_kind(value)}")
        return value

    def boolean(self, value: Any, path: tuple) -> bool:
        if not isinstance(value, bool):
            raise self.fail(path, f"expected true or false, got {_kind(value)}")
        return value

    def rect(self, value: Any, path: tuple, width: int, height: int, extra=()) -> Rect:
        m = self.mapping(value, path, {"at", "size", *extra})
        for key in ("at", "size"):
            if key not in m:
                raise self.fail(path, f"missing '{key}'")
        at, size = self.seq(m["at"], (*path, "at")), self.seq(m["size"], (*path, "size"))
        if len(at) != 2 or len(size) != 2:
            raise self.fail(path, "'at' and 'size' take two numbers: [x, y] and [w, h]")
        x, y = (self.integer(v, (*path, "at", i)) for i, v in enumerate(at))
        w, h = (self.integer(v, (*path, "size", i), lo=1) for i, v in enumerate(size))
        if x < 0 or y < 0 or x + w > width or y + h > height:
            raise self.fail(
                path, f"rectangle at [{x}, {y}] size [{w}, {h}] is off the {width}x{height} grid"
            )
        return Rect(x, y, w, h)


def _kind(value: Any) -> str:
    return "nothing" if value is None else f"{type(value).__name__} {value!r}"[:80]


def parse_world(doc: Located) -> WorldSpec:
    r = _Reader(doc)
    top = r.mapping(doc.data, (), _TOP_KEYS)
    for key, required in _TOP_KEYS.items():
        if required and key not in top:
            raise r.fail((), f"missing required key '{key}'")

    grid = r.mapping(top["grid"], ("grid",), {"width", "height"})
    width = r.integer(grid.get("width"), ("grid", "width"), lo=4, hi=4096)
    height = r.integer(grid.get("height"), ("grid", "height"), lo=4, hi=4096)
    n_agents = r.integer(top.get("agents", 2), ("agents",), lo=1, hi=8)

    items_raw = r.seq(top["items"], ("items",))
    if not 1 <= len(items_raw) <= MAX_ITEMS:
        raise r.fail(
            ("items",), f"between 1 and {MAX_ITEMS} items are supported, got {len(items_raw)}"
        )
    items: list[str] = []
    for i, it in enumerate(items_raw):
        name = r.name(it, ("items", i))
        if name in items:
            raise r.fail(("items", i), f"duplicate item '{name}'")
        items.append(name)

    spawn = r.rect(top["spawn"], ("spawn",), width, height)

    river = crossing = None
    crossing_item = None
    if "terrain" in top:
        terrain = r.mapping(top["terrain"], ("terrain",), {"river", "crossing"})
        if "river" in terrain:
            river = r.rect(terrain["river"], ("terrain", "river"), width, height)
        if "crossing" in terrain:
            cpath = ("terrain", "crossing")
            crossing = r.rect(terrain["crossing"], cpath, width, height, extra=("opens_with",))
            crossing_item = r.name(terrain["crossing"].get("opens_with"), (*cpath, "opens_with"))
            if crossing_item not in items:
                raise r.fail((*cpath, "opens_with"), f"unknown item '{crossing_item}'")
            if river is None or not river.overlaps(crossing):
                raise r.fail(cpath, "the crossing must lie across the river")

    zones_raw = r.mapping(top["zones"], ("zones",))
    zones: list[Zone] = []
    for zname, zval in zones_raw.items():
        zpath = ("zones", zname)
        rect = r.rect(zval, zpath, width, height, extra=("display",))
        display = r.name(zval.get("display", str(zname).capitalize()), (*zpath, "display"))
        for other in zones:
            if rect.overlaps(other.rect):
                raise r.fail(zpath, f"zone '{zname}' overlaps zone '{other.name}'")
        if river is not None and all(river.contains(*c) for c in rect.cells()):
            raise r.fail(zpath, f"zone '{zname}' lies entirely in the river")
        zones.append(Zone(len(zones), str(zname), rect, display))
    zone_names = {z.name for z in zones}
    if ENEMY_TARGET in zone_names:
        raise r.fail(("zones", ENEMY_TARGET), f"'{ENEMY_TARGET}' is reserved for the enemy target")

    enemy = _parse_enemy(r, top, width, height, items) if "enemy" in top else None

    subtasks = _parse_subtasks(r, top, items, zone_names, n_agents, enemy)

    option_names = [s.option for s in subtasks]
    idle = r.name(top.get("idle_option", "IDLE"), ("idle_option",))
    if idle in option_names:
        raise r.fail(("idle_option",), f"'{idle}' is already a subtask's option")
    option_names.append(idle)
    init_raw = top.get("initial_options")
    if init_raw is None:
        initial = tuple(_default_initial(subtasks, n_agents, idle))
    else:
        init_list = r.seq(init_raw, ("initial_options",))
        if len(init_list) != n_agents:
            raise r.fail(
                ("initial_options",),
                f"need one option per agent ({n_agents}), got {len(init_list)}",
            )
        for i, name in enumerate(init_list):
            if name not in option_names:
                raise r.fail(("initial_options", i), f"unknown option '{name}'")
        initial = tuple(init_list)

    obs = r.mapping(
        top.get("observation", {}), ("observation",), {"inventory_slots", "normalize_positions"}
    )
    slots = r.integer(
        obs.get("inventory_slots", len(items)),
        ("observation", "inventory_slots"),
        lo=len(items),
        hi=64,
    )
    normalize = r.boolean(
        obs.get("normalize_positions", True), ("observation", "normalize_positions")
    )
    shaping = r.mapping(
        top.get("shaping", {}), ("shaping",), {"d_max", "decay_trigger", "distance"}
    )
    distance = shaping.get("distance", "euclidean")
    if distance not in ("euclidean", "path"):
        raise r.fail(("shaping", "distance"), f"must be 'euclidean' or 'path', got {distance!r}")
    d_max = r.number(
        shaping.get("d_max", math.ceil(math.hypot(width, height))), ("shaping", "d_max"), lo=1.0
    )
    decay_trigger = shaping.get("decay_trigger")
    if decay_trigger is not None and decay_trigger not in {s.name for s in subtasks}:
        raise r.fail(
            ("shaping", "decay_trigger"), f"{decay_trigger!r} is not a subtask of this world"
        )

    spec = WorldSpec(
        name=r.name(top.get("name", Path(doc.source).stem), ("name",)),
        width=width,
        height=height,
        n_agents=n_agents,
        episode_length=r.integer(top.get("episode_length", 800), ("episode_length",), lo=1),
        step_penalty=r.number(top.get("step_penalty", -0.01), ("step_penalty",)),
        agent_hp=r.integer(top.get("agent_hp", 100), ("agent_hp",), lo=1),
        items=tuple(items),
        spawn=spawn,
        river=river,
        crossing=crossing,
        crossing_item=crossing_item,
        zones=tuple(zones),
        enemy=enemy,
        subtasks=tuple(subtasks),
        idle_option=idle,
        initial_options=initial,
        inventory_slots=slots,
        normalize_positions=normalize,
        d_max=d_max,
        decay_trigger=decay_trigger,
        shaping_distance=distance,
        source_yaml=doc.text,
        source=doc.source,
    )
    _check_reachability(r, spec)
    return spec


def _parse_enemy(r: _Reader, top: dict, width: int, height: int, items: list[str]) -> Enemy:
    keys = {
        "display", "hp", "damage_solo", "damage_both", "mode", "home", "territory",
        "move_every", "attack", "armor_item", "armor_factor", "reach",
    }  # fmt: skip
    e = r.mapping(top["enemy"], ("enemy",), keys)
    home_raw = r.seq(e.get("home"), ("enemy", "home"))
    if len(home_raw) != 2:
        raise r.fail(("enemy", "home"), "expected [x, y]")
    home = tuple(r.integer(v, ("enemy", "home", i)) for i, v in enumerate(home_raw))
    territory = (
        r.rect(e["territory"], ("enemy", "territory"), width, height)
        if "territory" in e
        else Rect(0, 0, width, height)
    )
    if not territory.contains(*home):
        raise r.fail(("enemy", "home"), f"home {list(home)} is outside the enemy's territory")
    mode = e.get("mode", "dynamic")
    if mode not in ("dynamic", "static"):
        raise r.fail(("enemy", "mode"), f"expected 'dynamic' or 'static', got {mode!r}")
    armor_item = e.get("armor_item")
    if armor_item is not None and armor_item not in items:
        raise r.fail(("enemy", "armor_item"), f"unknown item '{armor_item}'")
    return Enemy(
        display=r.name(e.get("display", "Enemy"), ("enemy", "display")),
        hp=r.integer(e.get("hp", 100), ("enemy", "hp"), lo=1),
        damage_solo=r.integer(e.get("damage_solo", 10), ("enemy", "damage_solo"), lo=0),
        damage_both=r.integer(e.get("damage_both", 50), ("enemy", "damage_both"), lo=0),
        mode=mode,
        home=(home[0], home[1]),
        territory=territory,
        move_every=r.integer(e.get("move_every", 1), ("enemy", "move_every"), lo=1),
        attack=r.integer(e.get("attack", 0), ("enemy", "attack"), lo=0),
        armor_item=armor_item,
        armor_factor=r.number(e.get("armor_factor", 1.0), ("enemy", "armor_factor"), lo=0.0),
        reach=r.integer(e.get("reach", 1), ("enemy", "reach"), lo=0, hi=8),
    )


_SUBTASK_KEYS = {
    "name", "option", "target", "produces", "reward", "agents", "requires",
    "agents_required", "terminal", "consumes",
}  # fmt: skip


def _parse_subtasks(r, top, items, zone_names, n_agents, enemy) -> list[Subtask]:
    raw = r.seq(top["subtasks"], ("subtasks",))
    if not raw:
        raise r.fail(("subtasks",), "at least one subtask is needed")
    out: list[Subtask] = []
    producers: dict[str, str] = {}
    for i, s in enumerate(raw):
        p = ("subtasks", i)
        s = r.mapping(s, p, _SUBTASK_KEYS)
        for key in ("name", "option", "target", "produces"):
            if key not in s:
                raise r.fail(p, f"missing '{key}'")
        name = r.name(s["name"], (*p, "name"))
        if any(o.name == name for o in out):
            raise r.fail((*p, "name"), f"duplicate subtask '{name}'")
        option = r.name(s["option"], (*p, "option"))
        if any(o.option == option for o in out):
            raise r.fail((*p, "option"), f"duplicate option '{option}'")
        target = r.name(s["target"], (*p, "target"))
        if target == ENEMY_TARGET:
            if enemy is None:
                raise r.fail(
                    (*p, "target"), "targets the enemy but the world has no 'enemy' section"
                )
        elif target not in zone_names:
            raise r.fail(
                (*p, "target"), f"unknown zone '{target}' (zones: {', '.join(sorted(zone_names))})"
            )
        produces = r.name(s["produces"], (*p, "produces"))
        if produces not in items:
            raise r.fail((*p, "produces"), f"unknown item '{produces}'")
        if produces in producers:
            raise r.fail(
                (*p, "produces"),
                f"item '{produces}' is already produced by '{producers[produces]}'",
            )
        producers[produces] = name
        requires = []
        for j, req in enumerate(r.seq(s.get("requires", []), (*p, "requires"))):
            req = r.name(req, (*p, "requires", j))
            if req not in items:
                raise r.fail((*p, "requires", j), f"unknown item '{req}'")
            if req == produces:
                raise r.fail((*p, "requires", j), f"subtask '{name}' requires its own product")
            requires.append(req)
        agents = []
        for j, a in enumerate(r.seq(s.get("agents", list(range(n_agents))), (*p, "agents"))):
            agents.append(r.integer(a, (*p, "agents", j), lo=0, hi=n_agents - 1))
        if not agents:
            raise r.fail((*p, "agents"), "at least one responsible agent is needed")
        required = r.integer(
            s.get("agents_required", 1), (*p, "agents_required"), lo=1, hi=n_agents
        )
        if required > len(set(agents)):
            raise r.fail(
                (*p, "agents_required"),
                f"needs {required} agents in the zone but only {len(set(agents))} are responsible (agents: {agents})",
            )
        out.append(
            Subtask(
                index=i,
                name=name,
                option=option,
                target=target,
                produces=produces,
                reward=r.number(s.get("reward", 0.0), (*p, "reward")),
                agents=tuple(agents),
                requires=tuple(requires),
                agents_required=r.integer(
                    s.get("agents_required", 1), (*p, "agents_required"), lo=1, hi=n_agents
                ),
                terminal=r.boolean(s.get("terminal", False), (*p, "terminal")),
                consumes=_consumes(r, s, p, requires, target),
            )
        )
    for i, s in enumerate(out):
        for j, req in enumerate(s.requires):
            if req not in producers:
                raise r.fail(("subtasks", i, "requires", j), f"no subtask produces '{req}'")
    if _topological(out, {s.produces: s for s in out}) is None:
        cycle = _find_cycle(out, {s.produces: s for s in out})
        first = next(s.index for s in out if s.name == cycle[0])
        raise r.fail(("subtasks", first), f"the subtasks form a cycle: {' -> '.join(cycle)}")
    return out


def _consumes(r: _Reader, s: dict, p: tuple, requires: list[str], target: str) -> tuple[str, ...]:
    out = []
    for j, item in enumerate(r.seq(s.get("consumes", []), (*p, "consumes"))):
        item = r.name(item, (*p, "consumes", j))
        if item not in requires:
            raise r.fail((*p, "consumes", j), f"'{item}' is not among the subtask's requires")
        out.append(item)
    if out and target == ENEMY_TARGET:
        raise r.fail((*p, "consumes"), "fighting the enemy uses nothing up")
    return tuple(out)


def _topological(subtasks, producer) -> list[str] | None:
    indeg = {s.name: len(s.requires) for s in subtasks}
    children: dict[str, list[str]] = {s.name: [] for s in subtasks}
    for s in subtasks:
        for req in s.requires:
            children[producer[req].name].append(s.name)
    index = {s.name: i for i, s in enumerate(subtasks)}
    ready = [index[s.name] for s in subtasks if indeg[s.name] == 0]  # a heap: declaration order
    order = []
    while ready:
        n = subtasks[heapq.heappop(ready)].name
        order.append(n)
        for c in children[n]:
            indeg[c] -= 1
            if indeg[c] == 0:
                heapq.heappush(ready, index[c])
    return order if len(order) == len(subtasks) else None


def _find_cycle(subtasks, producer) -> list[str]:
    by_name = {s.name: s for s in subtasks}
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for req in by_name[n].requires:
            m = producer[req].name
            if state.get(m) == 1:
                return [*stack[stack.index(m) :], m]
            if m not in state and (found := dfs(m)):
                return found
        stack.pop()
        state[n] = 2
        return None

    for s in subtasks:
        if s.name not in state and (found := dfs(s.name)):
            return found
    return []


def _default_initial(subtasks, n_agents, idle) -> list[str]:
    roots = [s for s in subtasks if not s.requires]
    out = []
    for a in range(n_agents):
        mine = [s.option for s in roots if a in s.agents]
        out.append(mine[0] if mine else idle)
    return out


def passable_cells(spec: WorldSpec, crossing_open: bool) -> set[tuple[int, int]]:
    blocked: set[tuple[int, int]] = set(spec.river.cells()) if spec.river else set()
    if crossing_open and spec.crossing is not None:
        blocked -= set(spec.crossing.cells())
    return {(x, y) for x in range(spec.width) for y in range(spec.height)} - blocked


def _flood(spec: WorldSpec, starts: set, passable: set) -> set[tuple[int, int]]:
    seen = set(starts) & passable
    todo = deque(seen)
    while todo:
        x, y = todo.popleft()
        for nx, ny in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if (nx, ny) in passable and (nx, ny) not in seen:
                seen.add((nx, ny))
                todo.append((nx, ny))
    return seen


def _check_reachability(r: _Reader, spec: WorldSpec) -> None:
    """Every subtask's target must be reachable from the spawn area — through the crossing only
    if the crossing's item can itself be made without crossing."""
    closed = passable_cells(spec, crossing_open=False)
    spawn = set(spec.spawn.cells()) & closed
    if not spawn:
        raise r.fail(("spawn",), "the spawn area has no passable cell")
    near = _flood(spec, spawn, closed)
    far = _flood(spec, spawn, passable_cells(spec, crossing_open=True))
    zones = {z.name: z for z in spec.zones}

    def cells_of(sub: Subtask) -> set:
        if sub.target == ENEMY_TARGET:
            assert spec.enemy is not None
            return set(spec.enemy.territory.cells())
        return set(zones[sub.target].rect.cells())

    crossing_ok = False
    if spec.crossing_item is not None:
        maker = spec.producer.get(spec.crossing_item)
        crossing_ok = maker is not None and bool(cells_of(maker) & near)
    for sub in spec.subtasks:
        cells = cells_of(sub)
        if cells & near or (crossing_ok and cells & far):
            continue
        path = ("subtasks", sub.index, "target")
        raise r.fail(
            path, f"no agent can reach '{sub.target}' (subtask '{sub.name}') from the spawn area"
        )
    if spec.enemy is not None and not (spec.enemy.territory.contains(*spec.enemy.home)):
        raise r.fail(("enemy", "home"), "the enemy's home is outside its territory")
