"""The world spec: what the default world derives (thesis Table 4), a second world written here,
and the validation errors, each naming the file, the line and the offending key."""

from __future__ import annotations

import numpy as np
import pytest

from dagcraft.services.sim.core import DOWN, INTERACT, UP, CraftSim
from dagcraft.world import ConfigError, default_world_path, load_world, parse_world_text

SPEC = load_world()
THESIS = default_world_path().read_text(encoding="utf-8")
SRC = "w.yaml"

# Thesis Table 4: option -> (target index, responsible agents); IDLE has no target.
TABLE_4 = [
    ("COLLECT_WOOD", 0, (0,)),
    ("COLLECT_STONE", 1, (1,)),
    ("CRAFT_PICKAXE", 2, (0, 1)),
    ("MINE_IRON", 3, (1,)),
    ("CRAFT_SWORD", 2, (0, 1)),
    ("CRAFT_ARMOR", 2, (0, 1)),
    ("BUILD_BRIDGE", 4, (0, 1)),
    ("FIGHT_ENEMY", 5, (0, 1)),
    ("COLLECT_GOLD", 6, (1,)),
    ("IDLE", -1, (0, 1)),
]
TARGETS = ["Wood", "Stone", "Workbench", "Iron", "Bridge", "Enemy", "Gold"]


# ---- helpers ---------------------------------------------------------------------------------
def edit(text: str, old: str, new: str) -> str:
    """Replace ``old`` (which must occur exactly once) by ``new``."""
    assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times"
    return text.replace(old, new)


def line_of(text: str, needle: str) -> int:
    """The 1-based line of the only line containing ``needle``."""
    hits = [i + 1 for i, line in enumerate(text.splitlines()) if needle in line]
    assert len(hits) == 1, f"{needle!r} is on lines {hits}"
    return hits[0]


def error_of(text: str, source: str = SRC) -> str:
    with pytest.raises(ConfigError) as info:
        parse_world_text(text, source)
    return str(info.value)


def assert_error(text: str, line: int, key: str, *fragments: str) -> str:
    msg = error_of(text)
    assert msg.startswith(f"{SRC}:{line}: {key}: "), msg
    for frag in fragments:
        assert frag in msg, msg
    return msg


# ---- the default world -----------------------------------------------------------------------
def test_default_world_options_follow_table_4():
    assert [(o.name, o.target, o.agents) for o in SPEC.options] == TABLE_4
    assert [o.index for o in SPEC.options] == list(range(10))
    assert SPEC.idle_index == 9 and SPEC.options[9].is_idle
    assert [o.subtask for o in SPEC.options[:9]] == [s.name for s in SPEC.subtasks]
    assert SPEC.initial_option_indices == (0, 1)  # COLLECT_WOOD, COLLECT_STONE


def test_default_world_targets():
    assert len(SPEC.targets) == 7
    assert [t.display for t in SPEC.targets] == TARGETS
    assert [t.index for t in SPEC.targets] == list(range(7))
    kinds = {t.name: t.kind for t in SPEC.targets}
    assert kinds.pop("enemy") == "enemy" and set(kinds.values()) == {"zone"}
    wb = SPEC.targets[SPEC.target_index["workbench"]]
    assert wb.subtasks == ("pickaxe", "sword", "armor") and wb.base_reward == 3.0
    assert SPEC.targets[SPEC.target_index["gold"]].base_reward == 15.0
    assert SPEC.target_positions[SPEC.target_index["enemy"]] == (46.0, 30.0)
    assert SPEC.target_positions[SPEC.target_index["wood"]] == (5.0, 5.0)


def test_default_world_sizes_and_shaping():
    assert SPEC.obs_dim_mixing == 15
    assert SPEC.obs_dim_hrl == 25
    assert SPEC.d_max == 85.0
    assert len(SPEC.items) == 9 and SPEC.inventory_slots == 10
    assert (SPEC.width, SPEC.height, SPEC.n_agents) == (60, 60, 2)
    assert SPEC.crossing_item == "bridge"
    assert SPEC.goal_subtasks == ("gold",)


def test_topological_order_respects_every_requirement():
    order = SPEC.topo_order
    assert sorted(order) == sorted(s.name for s in SPEC.subtasks)
    pos = {name: i for i, name in enumerate(order)}
    pairs = 0
    for s in SPEC.subtasks:
        for req in s.requires:
            assert pos[SPEC.producer[req].name] < pos[s.name], (req, s.name)
            pairs += 1
    assert pairs == 10
    assert order[-1] == "gold" and set(order[:2]) == {"wood", "stone"}


def test_prerequisites():
    others = {s.name for s in SPEC.subtasks} - {"gold"}
    assert SPEC.prerequisites("gold") == others
    assert SPEC.prerequisites("wood") == set()
    assert SPEC.prerequisites("iron") == {"pickaxe", "wood", "stone"}
    assert SPEC.prerequisites("bridge") == {"wood"}


def test_option_initiation_sets():
    b = SPEC.bits
    assert SPEC.option_feasible("CRAFT_PICKAXE", b(["wood", "stone"]))
    assert not SPEC.option_feasible("CRAFT_PICKAXE", b(["wood"]))
    assert not SPEC.option_feasible("CRAFT_PICKAXE", b(["stone"]))
    assert not SPEC.option_feasible("CRAFT_PICKAXE", b(["wood", "stone", "pickaxe"]))
    assert SPEC.option_feasible("COLLECT_WOOD", 0)
    assert not SPEC.option_feasible("COLLECT_WOOD", b(["wood"]))
    assert SPEC.option_feasible("MINE_IRON", b(["pickaxe"]))
    assert not SPEC.option_feasible("MINE_IRON", b(["wood", "stone"]))
    assert SPEC.option_feasible("BUILD_BRIDGE", b(["wood"]))
    assert not SPEC.option_feasible("FIGHT_ENEMY", b(["bridge", "sword"]))
    assert SPEC.option_feasible("FIGHT_ENEMY", b(["bridge", "sword", "armor"]))
    assert not SPEC.option_feasible("COLLECT_GOLD", b(["bridge", "sword", "armor"]))
    assert SPEC.option_feasible("COLLECT_GOLD", b(["enemy"]))
    assert SPEC.option_feasible(SPEC.idle_index, 0)
    assert SPEC.option_feasible("IDLE", (1 << len(SPEC.items)) - 1)
    # the index form agrees with the name form on every inventory
    for bits in range(1 << len(SPEC.items)):
        for o in SPEC.options[:3]:
            assert SPEC.option_feasible(o.index, bits) == SPEC.option_feasible(o.name, bits)


def test_available_and_feasible_targets():
    b = SPEC.bits
    assert [s.name for s in SPEC.available(0)] == ["wood", "stone"]
    assert [s.name for s in SPEC.available(b(["wood"]))] == ["stone", "bridge"]
    assert [t.display for t in SPEC.feasible_targets(b(["wood"]))] == ["Stone", "Bridge"]
    got = b(["wood", "stone", "pickaxe", "iron", "sword"])
    assert [s.name for s in SPEC.available(got)] == ["armor", "bridge"]
    assert [t.name for t in SPEC.feasible_targets(got)] == ["workbench", "bridge"]
    everything = (1 << len(SPEC.items)) - 1
    assert SPEC.available(everything) == [] and SPEC.feasible_targets(everything) == []


def test_bits_and_names_round_trip():
    bits = SPEC.bits(["wood", "iron", "gold"])
    assert bits == 0b100001001
    assert SPEC.names(bits) == ["wood", "iron", "gold"]
    assert SPEC.inventory_dict(bits)["iron"] == 1 and SPEC.inventory_dict(bits)["stone"] == 0
    for b in (0, 5, 0b111111111):
        assert SPEC.bits(SPEC.names(b)) == b


def test_load_world_from_a_file_names_the_file(tmp_path):
    path = tmp_path / "copy.yaml"
    path.write_text(THESIS, encoding="utf-8")
    spec = load_world(path)
    assert spec.source == str(path)
    assert spec.options == SPEC.options and spec.topo_order == SPEC.topo_order
    bad = tmp_path / "bad.yaml"
    bad.write_text(edit(THESIS, "episode_length: 800", "episode_length: -1"), encoding="utf-8")
    with pytest.raises(ConfigError, match=rf"^{bad}:{line_of(THESIS, 'episode_length:')}: "):
        load_world(bad)


def test_parse_world_text_matches_the_default_world():
    spec = parse_world_text(THESIS)
    assert spec == SPEC  # source/source_yaml are excluded from comparison
    assert spec.source == "<string>"


def test_parse_world_text_keeps_its_source_text():
    spec = parse_world_text(THESIS)
    assert spec.source_yaml == THESIS
    other = parse_world_text(edit(THESIS, "episode_length: 800", "episode_length: 400"))
    assert other.sha256 != spec.sha256


# ---- a second world, written here ------------------------------------------------------------
TINY = """\
# a small world: no river, no enemy; subtasks declared in reverse order
name: tiny
grid:
  width: 20
  height: 20
items: [ore, ingot, tool]
spawn:
  at: [0, 0]
  size: [20, 20]
zones:
  shed:
    at: [15, 2]
    size: [3, 3]
  forge:
    at: [10, 10]
    size: [2, 2]
    display: Furnace
  mine:
    at: [2, 2]
    size: [3, 3]
subtasks:
  - name: tool
    option: MAKE_TOOL
    target: shed
    produces: tool
    reward: 5.0
    requires:
      - ingot
    terminal: true
  - name: ingot
    option: SMELT
    target: forge
    produces: ingot
    reward: 2.0
    requires: [ore]
  - name: ore
    option: DIG_ORE
    target: mine
    produces: ore
    reward: 1.0
    agents: [0]
"""


def test_tiny_world_derives_its_own_dag():
    spec = parse_world_text(TINY, SRC)
    assert spec.name == "tiny" and spec.source == SRC
    assert spec.enemy is None and spec.river is None and spec.crossing_item is None
    assert spec.topo_order == ("ore", "ingot", "tool")
    assert [o.name for o in spec.options] == ["MAKE_TOOL", "SMELT", "DIG_ORE", "IDLE"]
    assert [(t.name, t.display, t.index) for t in spec.targets] == [
        ("shed", "Shed", 0),
        ("forge", "Furnace", 1),
        ("mine", "Mine", 2),
    ]
    assert [o.target for o in spec.options] == [0, 1, 2, -1]
    assert [o.agents for o in spec.options] == [(0, 1), (0, 1), (0,), (0, 1)]
    # defaults derived from the spec
    assert spec.initial_options == ("DIG_ORE", "IDLE")
    assert spec.inventory_slots == 3
    assert spec.obs_dim_mixing == 8 and spec.obs_dim_hrl == 12
    assert spec.d_max == 29.0  # ceil(hypot(20, 20))
    assert spec.episode_length == 800 and spec.n_agents == 2
    assert spec.prerequisites("tool") == {"ingot", "ore"}
    assert spec.goal_subtasks == ("tool",)
    b = spec.bits
    assert [s.name for s in spec.available(0)] == ["ore"]
    assert [s.name for s in spec.available(b(["ore"]))] == ["ingot"]
    assert spec.option_feasible("MAKE_TOOL", b(["ore", "ingot"]))
    assert not spec.option_feasible("MAKE_TOOL", b(["ore"]))


def test_tiny_world_plays_in_the_simulator():
    spec = parse_world_text(TINY, SRC)
    sim = CraftSim(spec, 1, seed=0)
    sim.reset(seed=0)
    assert sim.obs.shape == (1, 2, spec.obs_dim_hrl)
    sim.x[0, 1], sim.y[0, 1] = 0, 0  # parked; a move up does nothing
    total = 0.0
    for item in spec.topo_order:
        zone = next(z for z in spec.zones if z.name == spec.producer[item].target)
        sim.x[0, 0], sim.y[0, 0] = zone.rect.x, zone.rect.y + 1
        sim.step(np.array([[INTERACT, UP]]))
        total += float(sim.rewards[0])
    assert total == pytest.approx(1.0 + 2.0 + 5.0 + 3 * spec.step_penalty)
    assert sim.terminated[0] and sim.final_bits[0] == spec.bits(["ore", "ingot", "tool"])
    sim.step(np.array([[DOWN, UP]]))
    assert sim.bits[0] == 0  # auto-reset after the win


def test_a_world_with_an_enemy_but_no_fight_builds_a_simulator():
    spec = parse_world_text(TINY + "enemy:\n  home: [15, 15]\n", SRC)
    assert spec.enemy is not None and "enemy" not in spec.target_index
    sim = CraftSim(spec, 2, seed=0)
    sim.reset(seed=0)
    sim.step(np.full((2, 2), UP))
    assert (sim.ehp == spec.enemy.hp).all()


# ---- validation errors -----------------------------------------------------------------------
def test_unknown_item_in_requires():
    text = edit(THESIS, "requires: [wood, stone]", "requires: [wood, stoen]")
    assert_error(
        text, line_of(text, "name: pickaxe"), "subtasks[2].requires[1]", "unknown item 'stoen'"
    )
    text = edit(TINY, "      - ingot", "      - ingott")
    assert_error(text, line_of(text, "- ingott"), "subtasks[0].requires[0]", "'ingott'")


def test_unknown_item_in_produces():
    text = edit(THESIS, "produces: sword,", "produces: swrod,")
    assert_error(text, line_of(text, "swrod"), "subtasks[4].produces", "unknown item 'swrod'")
    text = edit(TINY, "    produces: ingot", "    produces: ingots")
    assert_error(text, line_of(text, "ingots"), "subtasks[1].produces", "unknown item 'ingots'")


def test_requirement_cycle():
    text = edit(THESIS, "reward: 2.0, agents: [0]}", "reward: 2.0, agents: [0], requires: [stone]}")
    text = edit(text, "reward: 2.0, agents: [1]}", "reward: 2.0, agents: [1], requires: [wood]}")
    msg = assert_error(text, line_of(text, "name: wood,"), "subtasks[0]", "cycle")
    assert "wood -> stone -> wood" in msg
    text = edit(TINY, "    agents: [0]\n", "    agents: [0]\n    requires: [ingot]\n")
    msg = assert_error(text, line_of(text, "name: ingot"), "subtasks[1]", "cycle")
    assert "ingot -> ore -> ingot" in msg


def test_zone_off_the_grid():
    text = edit(THESIS, "at: [55, 29]", "at: [59, 29]")
    assert_error(text, line_of(text, "gold:      {"), "zones.gold", "off the 60x60 grid")
    text = edit(TINY, "    at: [15, 2]", "    at: [19, 2]")
    assert_error(text, line_of(text, "  shed:"), "zones.shed", "off the 20x20 grid")


def test_overlapping_zones():
    text = edit(THESIS, "at: [12, 28]", "at: [6, 6]")
    assert_error(
        text,
        line_of(text, "workbench: {"),
        "zones.workbench",
        "zone 'workbench' overlaps zone 'wood'",
    )


def test_subtask_targets_an_unknown_zone():
    text = edit(THESIS, "target: iron,", "target: irn,")
    assert_error(text, line_of(text, "irn"), "subtasks[3].target", "unknown zone 'irn'")
    text = edit(TINY, "    target: forge", "    target: furnace")
    assert_error(text, line_of(text, "furnace"), "subtasks[1].target", "unknown zone 'furnace'")


def test_subtask_targets_the_enemy_in_a_world_without_one():
    text = edit(TINY, "    target: forge", "    target: enemy")
    assert_error(text, line_of(text, "target: enemy"), "subtasks[1].target", "no 'enemy'")


def test_zone_unreachable_from_spawn():
    # the default world without its crossing: the far side is walled off by the river
    text = edit(THESIS, "  crossing: {at: [28, 28], size: [4, 4], opens_with: bridge}\n", "")
    assert_error(
        text,
        line_of(text, "name: enemy,"),
        "subtasks[7].target",
        "no agent can reach 'enemy'",
    )
    # the tiny world with a river and no crossing: the shed lies beyond it
    river = "terrain:\n  river:\n    at: [12, 0]\n    size: [2, 20]\n"
    text = edit(TINY, "  size: [20, 20]\nzones:", f"  size: [10, 20]\n{river}zones:")
    assert_error(
        text,
        line_of(text, "target: shed"),
        "subtasks[0].target",
        "no agent can reach 'shed' (subtask 'tool')",
    )


def test_unknown_top_level_key():
    text = edit(THESIS, "\nsubtasks:\n", "\nsubtask:\n")
    assert_error(text, line_of(text, "subtask:"), "subtask", "unknown key", "subtasks")


def test_missing_required_key():
    text = edit(THESIS, "\nitems: [", "\n# items: [")
    first_key = line_of(text, "name: thesis")
    msg = error_of(text)
    assert msg.startswith(f"{SRC}:{first_key}: "), msg
    assert "missing required key 'items'" in msg
    # a missing key inside a subtask names the subtask
    text = edit(THESIS, "option: MINE_IRON,     ", "")
    assert_error(text, line_of(text, "name: iron,"), "subtasks[3]", "missing 'option'")
    text = edit(TINY, "    at: [10, 10]\n", "")
    assert_error(text, line_of(text, "  forge:"), "zones.forge", "missing 'at'")


def test_wrong_type():
    text = edit(THESIS, "episode_length: 800", 'episode_length: "eight hundred"')
    assert_error(
        text,
        line_of(text, "episode_length:"),
        "episode_length",
        "expected an integer, got str 'eight hundred'",
    )
    text = edit(TINY, "  width: 20", "  width: twenty")
    assert_error(text, line_of(text, "width:"), "grid.width", "expected an integer")
    text = edit(TINY, "    reward: 2.0", "    reward: lots")
    assert_error(text, line_of(text, "lots"), "subtasks[1].reward", "expected a finite number")


def test_duplicate_subtask_names():
    gold = "requires: [enemy], terminal: true}\n"
    extra = "  - {name: wood, option: CHOP, target: wood, produces: gold, reward: 1.0}\n"
    text = edit(THESIS, gold, gold + extra)
    assert_error(text, line_of(text, "CHOP"), "subtasks[9].name", "duplicate subtask 'wood'")


def test_second_producer_of_an_item():
    gold = "requires: [enemy], terminal: true}\n"
    extra = "  - {name: lumber, option: CHOP, target: wood, produces: wood, reward: 1.0}\n"
    text = edit(THESIS, gold, gold + extra)
    assert_error(
        text,
        line_of(text, "CHOP"),
        "subtasks[9].produces",
        "item 'wood' is already produced by 'wood'",
    )


def test_invalid_yaml_names_the_line():
    text = edit(THESIS, "size: [4, 60]}\n", "size: [4, 60]}}\n")
    msg = error_of(text)
    assert msg.startswith(f"{SRC}:{line_of(text, '}}')}: invalid YAML"), msg
    text = edit(THESIS, "agents: 2", "agents: 2: 3")
    msg = error_of(text)
    assert msg.startswith(f"{SRC}:{line_of(text, 'agents: 2: 3')}: invalid YAML"), msg


def test_missing_file(tmp_path):
    path = tmp_path / "nowhere" / "world.yaml"
    with pytest.raises(ConfigError) as info:
        load_world(path)
    assert str(info.value).startswith(f"{path}: cannot read")


def test_duplicate_mapping_key_is_an_error():
    text = edit(
        THESIS, "  gold:      {at", "  wood:      {at: [40, 40], size: [2, 2]}\n  gold:      {at"
    )
    msg = error_of(text)
    assert msg.startswith(f"{SRC}:{line_of(text, '[40, 40]')}: zones.wood: "), msg


def test_the_bottleneck_is_derived_from_the_world():
    """The Mixing Board's shaping decay starts on the world's bottleneck: the subtask that opens
    the crossing (the thesis's bridge), else the first half way up to the goal, unless the
    world names one."""
    assert load_world().bottleneck == "bridge"
    tiny = parse_world_text(TINY, SRC)  # no crossing: ore 0, ingot 1, tool 2 -> depth 1
    assert tiny.subtask_depths == {"ore": 0, "ingot": 1, "tool": 2}
    assert tiny.bottleneck == "ingot"
    named = parse_world_text(
        TINY.replace("subtasks:\n", "shaping: {decay_trigger: ore}\nsubtasks:\n"), SRC
    )
    assert named.bottleneck == "ore"
    bad = TINY.replace("subtasks:\n", "shaping: {decay_trigger: bridge}\nsubtasks:\n")
    assert_error(bad, line_of(bad, "shaping:"), "shaping.decay_trigger", "not a subtask")


def test_path_distance_points_the_way_around_the_river():
    """``shaping.distance: path``: the potential counts the moves around the river, so from the
    near bank the way to a far target leads through the crossing, not along the water."""
    spec = load_world()
    assert spec.shaping_distance == "euclidean"  # the thesis's eq. 23 by default
    text = THESIS.replace("shaping:\n  d_max: 85.0", "shaping:\n  d_max: 85.0\n  distance: path")
    path = parse_world_text(text, SRC)
    assert path.shaping_distance == "path"
    d = path.path_distances[path.target_index["gold"]]
    gold = next(z for z in path.zones if z.name == "gold").rect
    assert d[gold.y, gold.x] == 0
    # beside the crossing (x 27, y 29) vs the same distance up the bank (x 27, y 10)
    assert d[29, 27] < d[10, 27] and d[29, 27] == pytest.approx(55 - 27, abs=2)
    assert d[0, 28] > d.max() - 1  # a river cell: one more than the farthest reachable
    bad = THESIS.replace(
        "shaping:\n  d_max: 85.0", "shaping:\n  d_max: 85.0\n  distance: manhattan"
    )
    with pytest.raises(ConfigError, match="distance"):
        parse_world_text(bad, SRC)
