"""Unit tests of every rule of the crafting simulator, on the default world."""

from __future__ import annotations

import numpy as np
import pytest

from dagcraft.services.sim.core import DOWN, INTERACT, LEFT, RIGHT, UP, CraftSim
from dagcraft.world import load_world

SPEC = load_world()
STEP = SPEC.step_penalty
WAIT = UP  # a move into the top edge is a no-op when y == 0; otherwise pick actions with care


def zone_cell(name: str) -> tuple[int, int]:
    z = next(z for z in SPEC.zones if z.name == name)
    return z.rect.x + 1, z.rect.y + 1


def make(enemy_mode: str = "static", n: int = 1, **kw) -> CraftSim:
    sim = CraftSim(SPEC, n, enemy_mode=enemy_mode, **kw)
    sim.reset(seed=0)
    return sim


def place(sim: CraftSim, agent: int, xy: tuple[int, int], env: int = 0) -> None:
    sim.x[env, agent], sim.y[env, agent] = xy


def give(sim: CraftSim, *items: str, env: int = 0) -> None:
    sim.bits[env] |= SPEC.bits(items)


def has(sim: CraftSim, item: str, env: int = 0) -> bool:
    return bool(sim.bits[env] >> SPEC.item_index[item] & 1)


def act(sim: CraftSim, a0: int, a1: int) -> float:
    sim.step(np.array([[a0, a1]]))
    return float(sim.rewards[0])


def park(sim: CraftSim, agent: int) -> None:
    """Put an agent in an empty corner where a move up does nothing."""
    place(sim, agent, (0, 0))


def test_collect_wood_pays_once_per_episode():
    sim = make()
    place(sim, 0, zone_cell("wood"))
    park(sim, 1)
    assert act(sim, INTERACT, WAIT) == pytest.approx(2.0 + STEP)
    assert has(sim, "wood")
    assert sim.gained[0] == SPEC.bits(["wood"])
    assert act(sim, INTERACT, WAIT) == pytest.approx(STEP)  # the milestone pays once
    assert sim.gained[0] == 0


def test_interact_outside_any_zone_does_nothing():
    sim = make()
    place(sim, 0, (20, 10))
    park(sim, 1)
    assert act(sim, INTERACT, WAIT) == pytest.approx(STEP)
    assert sim.bits[0] == 0


@pytest.mark.parametrize(
    ("item", "zone", "needs"),
    [
        ("pickaxe", "workbench", ("wood", "stone")),
        ("iron", "iron", ("pickaxe",)),
        ("sword", "workbench", ("iron",)),
    ],
)
def test_each_recipe_needs_its_inputs(item, zone, needs):
    reward = SPEC.producer[item].reward
    for missing in needs:
        sim = make()
        give(sim, *(n for n in needs if n != missing))
        place(sim, 0, zone_cell(zone))
        park(sim, 1)
        act(sim, INTERACT, WAIT)
        assert not has(sim, item), f"{item} made without {missing}"
    sim = make()
    give(sim, *needs)
    place(sim, 0, zone_cell(zone))
    park(sim, 1)
    assert act(sim, INTERACT, WAIT) == pytest.approx(reward + STEP)
    assert has(sim, item)


def test_workbench_crafts_in_topological_order():
    sim = make()
    give(sim, "wood", "stone", "pickaxe", "iron")
    place(sim, 0, zone_cell("workbench"))
    park(sim, 1)
    act(sim, INTERACT, WAIT)
    assert has(sim, "sword") and not has(sim, "armor")
    act(sim, INTERACT, WAIT)
    assert has(sim, "armor")


def test_both_agents_craft_in_one_step():
    sim = make()
    give(sim, "iron")
    place(sim, 0, zone_cell("workbench"))
    place(sim, 1, zone_cell("workbench"))
    assert act(sim, INTERACT, INTERACT) == pytest.approx(3.0 + 3.0 + STEP)
    assert has(sim, "sword") and has(sim, "armor")


def test_bridge_needs_both_agents_in_the_zone():
    sim = make()
    give(sim, "wood")
    place(sim, 0, zone_cell("bridge"))
    park(sim, 1)
    act(sim, INTERACT, WAIT)
    assert not has(sim, "bridge")
    place(sim, 1, zone_cell("bridge"))
    assert act(sim, INTERACT, DOWN) == pytest.approx(3.0 + STEP) or has(sim, "bridge")
    assert has(sim, "bridge")


def test_river_blocks_until_the_bridge_is_built():
    sim = make()
    crossing = SPEC.crossing
    river = SPEC.river
    edge = river.x - 1
    row_on_crossing, row_off = crossing.y + 1, crossing.y + crossing.h + 5
    place(sim, 0, (edge, row_on_crossing))
    place(sim, 1, (edge, row_off))
    act(sim, RIGHT, RIGHT)
    assert sim.x[0, 0] == edge and sim.x[0, 1] == edge
    give(sim, "bridge")
    for _ in range(river.w + 1):
        act(sim, RIGHT, RIGHT)
    assert sim.x[0, 0] == river.x + river.w  # crossed
    assert sim.x[0, 1] == edge  # the rest of the river still blocks


def test_moves_stop_at_the_grid_edge():
    sim = make()
    place(sim, 0, (0, 0))
    place(sim, 1, (0, SPEC.height - 1))
    act(sim, LEFT, DOWN)
    assert (sim.x[0, 0], sim.y[0, 0]) == (0, 0)
    assert (sim.x[0, 1], sim.y[0, 1]) == (0, SPEC.height - 1)


def _at_enemy(sim: CraftSim, *, both: bool) -> None:
    ex, ey = SPEC.enemy.home
    place(sim, 0, (ex - 1, ey))
    if both:
        place(sim, 1, (ex + 1, ey))
    else:
        park(sim, 1)


def test_enemy_damage_solo_and_together():
    e = SPEC.enemy
    sim = make()
    give(sim, "bridge", "sword", "armor")
    _at_enemy(sim, both=False)
    act(sim, INTERACT, WAIT)
    assert sim.ehp[0] == e.hp - e.damage_solo
    sim = make()
    give(sim, "bridge", "sword", "armor")
    _at_enemy(sim, both=True)
    act(sim, INTERACT, INTERACT)
    assert sim.ehp[0] == e.hp - e.damage_both


def test_enemy_cannot_be_hurt_without_the_weapons():
    sim = make()
    give(sim, "bridge", "sword")  # no armor
    _at_enemy(sim, both=True)
    act(sim, INTERACT, INTERACT)
    assert sim.ehp[0] == SPEC.enemy.hp


def test_defeating_the_enemy_pays_and_unlocks_gold_with_spawn_camping():
    sim = make()
    give(sim, "bridge", "sword", "armor")
    _at_enemy(sim, both=True)
    gold = zone_cell("gold")
    act(sim, INTERACT, INTERACT)
    assert sim.ehp[0] == SPEC.enemy.hp - SPEC.enemy.damage_both
    sim.ehp[0] = SPEC.enemy.damage_solo  # one more solo hit finishes it
    place(sim, 1, gold)  # agent 1 camps on the gold tile, interacting every step
    r = act(sim, INTERACT, INTERACT)  # the enemy falls; the camper's interact comes too early
    assert has(sim, "enemy") and not has(sim, "gold")
    assert r == pytest.approx(10.0 + STEP)
    assert not sim.terminated[0]
    r = act(sim, WAIT, INTERACT)  # the next step: gold
    assert r == pytest.approx(15.0 + STEP)
    assert sim.terminated[0] and not sim.truncated[0]
    assert SPEC.bits(["gold"]) & sim.final_bits[0]


def test_gold_needs_the_enemy_defeated():
    sim = make()
    give(sim, "bridge", "sword", "armor")
    place(sim, 1, zone_cell("gold"))
    park(sim, 0)
    act(sim, WAIT, INTERACT)
    assert not has(sim, "gold") and not sim.terminated[0]


def test_truncation_at_episode_length():
    sim = make()
    for _ in range(SPEC.episode_length - 1):
        act(sim, WAIT, WAIT)
        assert not sim.truncated[0]
    act(sim, WAIT, WAIT)
    assert sim.truncated[0] and not sim.terminated[0]
    assert sim.final_length[0] == SPEC.episode_length
    assert sim.t[0] == 0  # auto-reset
    assert sim.final_return[0] == pytest.approx(SPEC.episode_length * STEP, rel=1e-4)


def test_dynamic_enemy_chases_an_agent_that_crossed_and_stays_in_its_territory():
    sim = make(enemy_mode="dynamic")
    give(sim, "bridge")
    terr = SPEC.enemy.territory
    place(sim, 0, (terr.x, 5))  # just across the river, far from the enemy
    park(sim, 1)
    d0 = abs(sim.ex[0] - terr.x) + abs(sim.ey[0] - 5)
    for _ in range(20):
        act(sim, WAIT, WAIT) if sim.y[0, 0] == 0 else act(sim, UP, WAIT)
        assert terr.contains(int(sim.ex[0]), int(sim.ey[0]))
    d1 = abs(sim.ex[0] - sim.x[0, 0]) + abs(sim.ey[0] - sim.y[0, 0])
    assert d1 < d0


def test_dynamic_enemy_returns_home_when_nobody_is_across():
    sim = make(enemy_mode="dynamic")
    sim.ex[0] += 4
    park(sim, 0)
    park(sim, 1)
    for _ in range(2 * 4 * SPEC.enemy.move_every + 2):
        act(sim, WAIT, WAIT)
    assert (sim.ex[0], sim.ey[0]) == SPEC.enemy.home


def test_static_enemy_does_not_move():
    sim = make(enemy_mode="static")
    give(sim, "bridge")
    place(sim, 0, (SPEC.enemy.territory.x, 5))
    park(sim, 1)
    for _ in range(10):
        act(sim, DOWN, WAIT)
    assert (sim.ex[0], sim.ey[0]) == SPEC.enemy.home


def test_enemy_hits_adjacent_agents_armor_halves_and_zero_hp_is_game_over():
    e = SPEC.enemy
    sim = make()
    _at_enemy(sim, both=False)
    act(sim, INTERACT, INTERACT)  # unarmed interact outside zones: stay
    assert sim.hp[0, 0] == pytest.approx(SPEC.agent_hp - e.attack)
    assert sim.hp[0, 1] == SPEC.agent_hp
    give(sim, "armor")
    act(sim, INTERACT, INTERACT)  # unarmed interact outside zones: stay
    assert sim.hp[0, 0] == pytest.approx(SPEC.agent_hp - e.attack - e.attack * e.armor_factor)
    sim.hp[0, 0] = e.attack * e.armor_factor  # one more hit kills
    act(sim, INTERACT, INTERACT)  # unarmed interact outside zones: stay
    assert sim.terminated[0] and sim.final_game_over[0]
    assert sim.hp[0, 0] == SPEC.agent_hp  # auto-reset refilled it


def test_auto_reset_restores_the_start_of_an_episode():
    sim = make(n=4)
    give(sim, "wood", "stone", env=2)
    sim.t[2] = SPEC.episode_length - 1
    sim.step(np.full((4, 2), WAIT))
    assert list(sim.done_ids) == [2]
    assert sim.final_bits[0] == SPEC.bits(["wood", "stone"])
    assert sim.bits[2] == 0 and sim.t[2] == 0
    assert tuple(sim.options[2]) == SPEC.initial_option_indices
    assert SPEC.spawn.contains(int(sim.x[2, 0]), int(sim.y[2, 0]))
    assert list(sim.t[[0, 1, 3]]) == [1, 1, 1]


def test_starts_are_random_on_the_near_side():
    sim = make(n=256)
    assert len({(int(x), int(y)) for x, y in zip(sim.x[:, 0], sim.y[:, 0], strict=True)}) > 100
    assert (sim.x < SPEC.river.x).all()


def test_observation_layout_hrl():
    sim = make()
    place(sim, 0, (3, 4))
    park(sim, 1)
    give(sim, "wood")
    sim.options[0] = [SPEC.option_index["COLLECT_WOOD"], SPEC.option_index["IDLE"]]
    sim.build_obs()
    o = sim.obs[0, 0]
    assert o.shape == (25,)
    assert o[0] == pytest.approx(3 / 59) and o[1] == pytest.approx(4 / 59)
    assert o[2] == pytest.approx(SPEC.enemy.home[0] / 59) and o[4] == pytest.approx(1.0)
    assert list(o[5:15]) == [1, 0, 0, 0, 0, 0, 0, 0, 0, 0]  # 9 items padded to 10 slots
    assert o[15] == 1 and o[15:].sum() == 1  # COLLECT_WOOD one-hot
    assert sim.obs[0, 1, 15 + SPEC.idle_index] == 1
    assert sim.state.shape == (1, SPEC.state_dim)


def test_observation_layout_mixing_goal_embedding_names_the_goal_not_its_place():
    sim = make(obs_mode="mixing")
    sim.goals[0] = [SPEC.target_index["workbench"], -1]
    sim.build_obs()
    assert sim.obs.shape == (1, 2, 15)
    codes = sim.obs[0, :, 2:5]
    assert list(codes[1]) == [0, 0, 0]  # no goal
    assert codes[0].sum() > 0
    other = make(obs_mode="mixing")
    other.goals[0] = [SPEC.target_index["workbench"], -1]
    place(other, 0, (50, 50))
    other.build_obs()
    assert list(other.obs[0, 0, 2:5]) == list(codes[0])  # same goal, elsewhere: same code
    distinct = set()
    for t in SPEC.targets:
        other.goals[0, 0] = t.index
        other.build_obs()
        distinct.add(tuple(other.obs[0, 0, 2:5]))
    assert len(distinct) == len(SPEC.targets)


def test_target_xy_follows_the_enemy():
    sim = make()
    sim.ex[0], sim.ey[0] = 40, 7
    tx, ty = sim.target_xy(np.array([[SPEC.target_index["enemy"], SPEC.target_index["wood"]]]))
    assert (tx[0, 0], ty[0, 0]) == (40, 7)
    assert (tx[0, 1], ty[0, 1]) == SPEC.zones[0].rect.center
