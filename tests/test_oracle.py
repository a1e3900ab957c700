"""The DAG oracle on every reachable inventory of the default world and of a second world
written here, and the commander's deduplication of identical states."""

from __future__ import annotations

import numpy as np
import pytest

from dagcraft.contracts import Source, State
from dagcraft.services.commander.core import Commander, FakeBackend, OracleBackend, make_backend
from dagcraft.services.commander.oracle import OraclePlanner, oracle_plan
from dagcraft.world import ConfigError, WorldSpec, load_world, parse_world_text

SPEC = load_world()

FACTORY_YAML = """\
name: factory
grid: {width: 12, height: 12}
agents: 2
items: [ore, ingot, gear, machine]
spawn: {at: [0, 0], size: [12, 4]}
zones:
  mine:    {at: [1, 8], size: [2, 2], display: Mine}
  furnace: {at: [5, 8], size: [2, 2], display: Furnace}
  shop:    {at: [9, 8], size: [2, 2], display: Shop}
# declared out of topological order on purpose: the oracle must follow the DAG
subtasks:
  - {name: machine, option: ASSEMBLE_MACHINE, target: shop, produces: machine, reward: 5.0,
     agents: [0, 1], requires: [ingot, gear], agents_required: 2, terminal: true}
  - {name: gear,  option: CUT_GEAR,    target: shop,    produces: gear,  reward: 1.0, agents: [0], requires: [ore]}
  - {name: ingot, option: SMELT_INGOT, target: furnace, produces: ingot, reward: 1.0, agents: [1], requires: [ore]}
  - {name: ore,   option: MINE_ORE,    target: mine,    produces: ore,   reward: 1.0, agents: [0, 1]}
"""
FACTORY = parse_world_text(FACTORY_YAML, "factory.yaml")


def reachable(spec: WorldSpec) -> list[int]:
    """Every inventory closed under the DAG: from nothing, add any available subtask's item."""
    seen, todo = {0}, [0]
    while todo:
        bits = todo.pop()
        for sub in spec.available(bits):
            nxt = bits | spec.bits([sub.produces])
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return sorted(seen)


def goal_bits(spec: WorldSpec) -> int:
    return spec.bits(spec.subtask_by_name[g].produces for g in spec.goal_subtasks)


def names(spec: WorldSpec, plan) -> tuple[str, ...]:
    return tuple(spec.options[o].name for o in plan)


def plan_of(spec: WorldSpec, *items: str) -> tuple[str, ...]:
    return names(spec, oracle_plan(spec, spec.bits(items)))


def follow(spec: WorldSpec, limit: int = 50) -> list[int]:
    """Greedily give the team the items of the options the oracle assigns, from nothing."""
    bits, path = 0, [0]
    goal = goal_bits(spec)
    while bits & goal != goal:
        plan = oracle_plan(spec, bits)
        gained = 0
        for o in plan:
            gained |= spec.options[o].produces_bit
        assert gained & ~bits, f"no progress from {spec.names(bits)}: {names(spec, plan)}"
        bits |= gained
        path.append(bits)
        assert len(path) < limit
    return path


def check_plan(spec: WorldSpec, bits: int) -> None:
    plan = oracle_plan(spec, bits)
    assert len(plan) == spec.n_agents
    goal = goal_bits(spec)
    for agent, o in enumerate(plan):
        opt = spec.options[o]
        assert opt.is_idle or spec.option_feasible(o, bits), (spec.names(bits), opt.name)
        assert agent in opt.agents, (spec.names(bits), agent, opt.name)
        if not opt.is_idle:
            need = spec.subtask_by_name[opt.subtask].agents_required
            assert plan.count(o) >= need, (spec.names(bits), opt.name, "too few agents")
    if bits & goal != goal:
        assert any(o != spec.idle_index for o in plan), spec.names(bits)
    else:
        assert all(o == spec.idle_index for o in plan)  # nothing left to do


# ---- the default world -----------------------------------------------------------------------
def test_reachable_inventories_respect_the_dag():
    invs = reachable(SPEC)
    assert 0 in invs and SPEC.bits(SPEC.items) in invs
    assert SPEC.bits(["pickaxe"]) not in invs  # no pickaxe without wood and stone
    for bits in invs:
        for name in SPEC.names(bits):
            sub = SPEC.producer[name]
            assert set(sub.requires) <= set(SPEC.names(bits)), SPEC.names(bits)
    # 4 (wood, stone) + 2 (bridge) + 2 (pickaxe) + 2 (iron) + 6 (sword, armor) + enemy + gold
    assert len(invs) == 18


def test_every_reachable_plan_is_feasible_and_assigned_to_responsible_agents():
    for bits in reachable(SPEC):
        check_plan(SPEC, bits)


def test_following_the_oracle_reaches_the_goal():
    path = follow(SPEC)
    assert path[-1] & SPEC.bits(["gold"])
    assert len(path) - 1 <= len(SPEC.subtasks)
    for bits in path:
        assert bits in reachable(SPEC)


def test_plans_of_key_inventories():
    assert plan_of(SPEC) == ("COLLECT_WOOD", "COLLECT_STONE")
    assert plan_of(SPEC, "wood", "stone") == ("CRAFT_PICKAXE", "CRAFT_PICKAXE")
    assert set(plan_of(SPEC, "wood", "stone", "pickaxe", "iron")) == {"CRAFT_SWORD", "CRAFT_ARMOR"}
    everything_but = [i for i in SPEC.items if i not in ("enemy", "gold")]
    assert plan_of(SPEC, *everything_but) == ("FIGHT_ENEMY", "FIGHT_ENEMY")
    assert plan_of(SPEC, *[i for i in SPEC.items if i != "gold"]) == ("IDLE", "COLLECT_GOLD")


def test_cooperative_subtask_is_only_started_with_enough_free_agents():
    # wood only: stone takes agent 1, so the two-agent bridge cannot start
    assert plan_of(SPEC, "wood") == ("IDLE", "COLLECT_STONE")
    # once only the bridge is left, both agents build it
    done = ["wood", "stone", "pickaxe", "iron", "sword", "armor"]
    assert plan_of(SPEC, *done) == ("BUILD_BRIDGE", "BUILD_BRIDGE")


def test_planner_table_matches_oracle_plan():
    planner = OraclePlanner(SPEC)
    n = 1 << len(SPEC.items)
    assert planner.table.shape == (n, SPEC.n_agents)
    for bits in range(n):
        assert tuple(planner.table[bits]) == oracle_plan(SPEC, bits)
    got = planner.plan(np.array([0, SPEC.bits(["wood", "stone"])]))
    assert got.tolist() == [list(oracle_plan(SPEC, 0)), list(oracle_plan(SPEC, 3))]


# ---- a second world -------------------------------------------------------------------------
def test_second_world_shares_no_names_with_the_default():
    assert not set(FACTORY.items) & set(SPEC.items)
    assert not {o.name for o in FACTORY.options[:-1]} & {o.name for o in SPEC.options}
    assert FACTORY.topo_order == ("ore", "gear", "ingot", "machine")


def test_second_world_plans_follow_its_dag():
    for bits in reachable(FACTORY):
        check_plan(FACTORY, bits)
    assert plan_of(FACTORY) == ("MINE_ORE", "MINE_ORE")
    assert plan_of(FACTORY, "ore") == ("CUT_GEAR", "SMELT_INGOT")
    assert plan_of(FACTORY, "ore", "gear") == ("IDLE", "SMELT_INGOT")
    assert plan_of(FACTORY, "ore", "ingot") == ("CUT_GEAR", "IDLE")
    assert plan_of(FACTORY, "ore", "ingot", "gear") == ("ASSEMBLE_MACHINE", "ASSEMBLE_MACHINE")
    assert plan_of(FACTORY) != plan_of(SPEC)


def test_second_world_oracle_reaches_its_goal():
    path = follow(FACTORY)
    assert [FACTORY.names(b) for b in path] == [
        [],
        ["ore"],
        ["ore", "ingot", "gear"],
        ["ore", "ingot", "gear", "machine"],
    ]


def test_subtask_needing_more_agents_than_are_responsible_is_planned_or_rejected():
    old = "agents: [0, 1], requires: [ingot, gear], agents_required: 2"
    text = FACTORY_YAML.replace(old, "agents: [0], requires: [ingot, gear], agents_required: 2")
    assert text != FACTORY_YAML
    error, world = "", None
    try:
        world = parse_world_text(text, "helper.yaml")
    except ConfigError as exc:  # rejecting the world at load would be a fix too
        error = str(exc)
    if world is None:
        assert "agents_required" in error
    else:
        plan = plan_of(world, "ore", "ingot", "gear")
        assert plan != ("IDLE", "IDLE"), "only the machine is left, yet nobody is assigned it"


# ---- the commander ----------------------------------------------------------------------------
def batch(states: list[tuple[int, tuple, tuple]], which: list[int], ages=None):
    k = len(which)
    bits = np.array([states[i][0] for i in which], np.intp)
    options = np.array([states[i][1] for i in which], np.intp)
    triggers = np.array([states[i][2] for i in which], np.int8)
    env_ids = np.arange(100, 100 + k)
    request_ids = np.arange(1, k + 1, dtype=np.uint64)
    return env_ids, request_ids, bits, options, triggers, ages


def test_commander_asks_once_per_distinct_state():
    wood, stone = SPEC.option_index["COLLECT_WOOD"], SPEC.option_index["COLLECT_STONE"]
    states = [
        (0, (wood, stone), (2, 2)),
        (SPEC.bits(["wood"]), (wood, stone), (1, 0)),
        (SPEC.bits(["wood"]), (wood, stone), (1, 2)),  # same inventory, other triggers
    ]
    answers = {0: (1, 1), 1: (2, 2), 2: (3, 0)}

    def script(st: State):
        idx = next(
            i
            for i, s in enumerate(states)
            if (s[0], s[1], s[2]) == (st.bits, st.options, st.triggers)
        )
        return answers[idx]  # fmt: skip

    backend = FakeBackend(SPEC, script)
    cmd = Commander(SPEC, backend)
    which = [0, 1, 2, 0, 0, 1, 2, 2, 0, 1]
    rng = np.random.default_rng(0)
    ages = rng.integers(0, 200, (len(which), SPEC.n_agents))  # ages are not part of a state
    env_ids, rids, bits, options, triggers, _ = batch(states, which)
    ans = cmd.answer(env_ids, rids, bits, options, triggers, ages)
    assert len(backend.calls) == 3 == ans.n_states
    assert {(s.bits, s.options, s.triggers) for s in backend.calls} == set(states)
    assert ans.options.tolist() == [list(answers[i]) for i in which]
    assert ans.env_ids.tolist() == env_ids.tolist()
    assert ans.request_ids.tolist() == rids.tolist()
    assert (ans.sources == Source.LLM).all()
    assert cmd.counters == {"requests": 10, "states": 3}


def test_fake_backend_without_script_keeps_the_options():
    cmd = Commander(SPEC, make_backend("fake", SPEC))
    states = [(0, (1, 2), (2, 2)), (5, (3, 4), (1, 1))]
    ans = cmd.answer(*batch(states, [0, 1, 1]))
    assert ans.options.tolist() == [[1, 2], [3, 4], [3, 4]]


def test_dedup_triggers_keys_an_llm_backend_on_inventory_only():
    backend = FakeBackend(SPEC, (0, 0))
    cmd = Commander(SPEC, backend, dedup_triggers=True)
    states = [(0, (1, 2), (2, 2)), (0, (3, 4), (1, 0)), (7, (1, 2), (2, 2))]
    ans = cmd.answer(*batch(states, [0, 1, 2, 1]))
    assert ans.n_states == 2 and len(backend.calls) == 2


def test_oracle_backend_keys_on_inventory_only():
    wood, stone = SPEC.option_index["COLLECT_WOOD"], SPEC.option_index["COLLECT_STONE"]
    ws = SPEC.bits(["wood", "stone"])
    states = [
        (0, (wood, stone), (2, 2)),
        (0, (stone, wood), (1, 0)),  # same inventory, different options and triggers
        (ws, (wood, stone), (1, 1)),
        (ws, (SPEC.idle_index, SPEC.idle_index), (0, 2)),
    ]
    cmd = Commander(SPEC, OracleBackend(SPEC))
    assert cmd.key_on_inventory_only
    which = [0, 1, 2, 3, 3, 1]
    ans = cmd.answer(*batch(states, which))
    assert ans.n_states == 2
    assert ans.options.tolist() == [list(oracle_plan(SPEC, states[i][0])) for i in which]
    assert (ans.sources == Source.ORACLE).all()


def test_make_backend_rejects_unknown_names():
    assert make_backend("oracle", SPEC).name == "oracle"
    with pytest.raises(ValueError, match="unknown commander backend"):
        make_backend("gpt", SPEC)


def test_the_oracle_pursues_what_the_goal_still_needs():
    """Traps are never chosen, and a prerequisite that a trap used up is made again only when
    something still missing needs it (the generator's traps consume; the thesis world's
    reachable inventories never lose an item, so its plans there are unchanged)."""
    from dagcraft.world import parse_world_text
    from dagcraft.worldgen import GenParams, generate_text

    spec = parse_world_text(generate_text(GenParams(seed=2, depth=4, traps=2, river=True)), "<t>")
    traps = {s.name for s in spec.subtasks} - spec.goal_relevant
    for bits in spec.reachable_inventories():
        plan = [spec.options[o] for o in oracle_plan(spec, bits)]
        assert not any(o.subtask in traps for o in plan)
        needed = spec.still_needed(bits)
        assert all(o.is_idle or o.subtask in needed for o in plan)
    # everything the goal needs is had but what a trap consumed, which nothing missing needs
    (trap,) = [s for s in spec.subtasks if s.consumes]
    goal = spec.subtask_by_name[spec.goal_subtasks[0]]
    had = spec.bits(spec.subtask_by_name[n].produces for n in spec.prerequisites(goal.name))
    had &= ~spec.bits(trap.consumes)
    if not any(c in goal.requires for c in trap.consumes):  # the consumed item is not a direct need
        plan = [spec.options[o].subtask for o in oracle_plan(spec, had)]
        assert goal.name in plan and trap.consumes[0] not in {
            spec.subtask_by_name[p].produces for p in plan if p
        }
    assert SPEC.still_needed(SPEC.bits(["pickaxe"])) >= {"iron", "wood"}
    assert "stone" not in SPEC.still_needed(SPEC.bits(["pickaxe"]))  # only the pickaxe needed it
