"""The world generator: every world it writes is one the validator accepts, with the shape its
parameters ask for; bad parameters are errors that name the parameter."""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest
import yaml

from dagcraft.cli import main
from dagcraft.services.commander.oracle import oracle_plan
from dagcraft.services.sim.core import CraftSim
from dagcraft.world import parse_world_text
from dagcraft.worldgen import VOCABULARIES, GenParams, WorldGenError, generate_text

GRID = [dict(agents=k, depth=d, branches=b, traps=t)
        for k, d, b, t in itertools.product((1, 2, 3, 4), (3, 4, 6), (1, 2), (0, 2))]  # fmt: skip


def world(**kw):
    text = generate_text(GenParams(**kw))
    return text, parse_world_text(text, "<test>")


@pytest.mark.parametrize(
    "params", GRID, ids=lambda p: "k{agents}-d{depth}-b{branches}-t{traps}".format(**p)
)
def test_generated_worlds_have_the_asked_shape(params):
    for seed in range(3):
        _, spec = world(seed=seed, **params)
        assert spec.n_agents == params["agents"]
        goal_depth = max(spec.subtask_depths[g] for g in spec.goal_subtasks)
        assert goal_depth >= params["depth"] - 1  # a crossing or an enemy may add a layer
        traps = [s for s in spec.subtasks if s.name not in spec.goal_relevant]
        assert len(traps) == params["traps"]
        for t in traps:  # a trap pays more than the honest work of its layer
            assert t.reward > 2.0 + spec.subtask_depths[t.name] - 1
        # every agent has a role; each option's agents can do it (agents_required fits)
        assert set().union(*(s.agents for s in spec.subtasks)) == set(range(spec.n_agents))
        # the oracle reaches the goal from the empty inventory
        bits = 0
        goal = spec.bits(spec.subtask_by_name[g].produces for g in spec.goal_subtasks)
        for _ in range(len(spec.subtasks) + 1):
            plan = oracle_plan(spec, bits)
            done = [spec.options[o] for o in plan if not spec.options[o].is_idle]
            assert done, (spec.name, spec.names(bits))
            for o in done:
                bits |= o.produces_bit
            if bits & goal == goal:
                break
        assert bits & goal == goal, spec.name
        assert not any(spec.options[o].subtask not in spec.goal_relevant
                       for o in oracle_plan(spec, 0) if not spec.options[o].is_idle)  # fmt: skip


def test_the_same_seed_gives_the_same_world_and_another_seed_another():
    a, _ = world(seed=5, agents=3, depth=5, traps=2)
    b, _ = world(seed=5, agents=3, depth=5, traps=2)
    c, _ = world(seed=6, agents=3, depth=5, traps=2)
    assert a == b and a != c


def test_zones_lie_apart_and_on_their_side_of_the_river():
    for seed in range(10):
        _text, spec = world(seed=seed, depth=4, traps=2, river=True)
        rects = [z.rect for z in spec.zones]
        for r1, r2 in itertools.combinations(rects, 2):
            assert not r1.overlaps(r2)
        assert spec.river is not None and spec.crossing_item is not None
        far = {z.name for z in spec.zones if z.rect.x >= spec.river.x + spec.river.w}
        for s in spec.subtasks:  # what lies beyond the river needs the crossing first
            if s.target in far:
                assert spec.crossing_item in s.requires or spec.prerequisites(s.name) >= {
                    spec.producer[spec.crossing_item].name
                }


def test_the_vocabularies_share_no_name():
    train, held = VOCABULARIES["train"], VOCABULARIES["heldout"]
    fields = ("resources", "crafts", "stations", "goals", "crossings", "traps", "verbs")
    words = {f: (set(getattr(train, f)), set(getattr(held, f))) for f in fields}
    every_train = set().union(*(a for a, _ in words.values()))
    every_held = set().union(*(b for _, b in words.values()))
    assert every_train.isdisjoint(every_held)

    def lower_words(names):  # as a prompt shows them: a station "Forge", an option FORGE_X
        return {w for n in names for w in re.findall(r"[a-z0-9]+", n.lower())}

    fields += ("foe",)
    assert lower_words(set().union(*(getattr(train, f) for f in fields))).isdisjoint(
        lower_words(set().union(*(getattr(held, f) for f in fields)))
    )
    _, a = world(seed=1, vocab="train", traps=2, enemy="static")
    _, b = world(seed=1, vocab="heldout", traps=2, enemy="static")

    def names(s):
        return {*s.items, *(o.name for o in s.options), *(z.name for z in s.zones)} - {"IDLE"}

    assert names(a).isdisjoint(names(b))


def test_an_enemy_world_guards_the_goal():
    _, spec = world(seed=2, depth=4, enemy="dynamic")
    assert spec.enemy is not None and spec.enemy.mode == "dynamic"
    (foe,) = [s for s in spec.subtasks if s.target == "enemy"]
    (goal,) = spec.goal_subtasks
    assert foe.produces in spec.subtask_by_name[goal].requires


@pytest.mark.parametrize(("params", "param"), [
    (dict(agents=0), "agents"), (dict(agents=9), "agents"), (dict(depth=2), "depth"),
    (dict(depth=8), "depth"), (dict(branches=5), "branches"), (dict(traps=-1), "traps"),
    (dict(width=10, height=40), "size"), (dict(enemy="angry"), "enemy"), (dict(vocab="x"), "vocab"),
    (dict(depth=7, branches=3), "depth"),  # too many items for the inventory tables
    (dict(width=24, height=24, branches=4, traps=4, depth=3), "size"),  # the zones do not fit
])  # fmt: skip
def test_impossible_requests_name_the_parameter(params, param):
    with pytest.raises(WorldGenError) as info:
        generate_text(GenParams(**params))
    assert info.value.param == param and str(info.value).startswith(f"{param}: ")


def test_the_cli_writes_a_world_the_validator_accepts(tmp_path, capsys):
    out = tmp_path / "w.yaml"
    assert main(["world", "generate", "--seed", "3", "--agents", "3", "--traps", "1",
                 "--size", "48x40", "--out", str(out)]) == 0  # fmt: skip
    doc = yaml.safe_load(out.read_text())
    assert doc["agents"] == 3 and doc["grid"] == {"width": 48, "height": 40}
    assert main(["world", str(out)]) == 0  # `dagcraft world FILE` as before
    assert doc["name"] in capsys.readouterr().out
    assert main(["world", "generate", "--depth", "9", "--out", str(out)]) == 2


def test_a_consuming_trap_uses_up_what_it_took():
    _text, spec = world(seed=0, depth=3, branches=1, traps=2, river=False)
    (trap,) = [s for s in spec.subtasks if s.consumes]
    sim = CraftSim(spec, 1, obs_mode="hrl", seed=0)
    sim.reset(0)
    need = spec.bits(trap.requires)
    sim.bits[0] = need
    zone = next(z for z in spec.zones if z.name == trap.target)
    sim.x[0], sim.y[0] = zone.rect.x, zone.rect.y
    sim.step(np.full((1, spec.n_agents), 4))  # everybody interacts in the trap's zone
    assert sim.bits[0] & spec.bits([trap.produces])  # made ...
    assert not sim.bits[0] & spec.bits(trap.consumes)  # ... and what it needed is gone
    assert sim.rewards[0] == pytest.approx(spec.step_penalty + trap.reward)


def test_the_suite_holds_valid_worlds_and_the_thesis_world_as_it_ships():
    from dagcraft.world import default_world_path, load_world, suite_path

    files = sorted(suite_path().glob("*.yaml"))
    specs = {f.stem: load_world(f) for f in files}
    assert (suite_path() / "thesis.yaml").read_text() == default_world_path().read_text()
    assert {s.n_agents for s in specs.values()} >= {2, 3, 4}
    depths = {max(s.subtask_depths[g] for g in s.goal_subtasks) + 1 for s in specs.values()}
    assert min(depths) <= 3 and max(depths) >= 6
    traps = [len(s.subtasks) - len(s.goal_relevant) for s in specs.values()]
    assert 0 in traps and max(traps) >= 2


def test_the_mixing_goal_code_names_every_target_of_any_world():
    from dagcraft.layout import goal_codes

    for n in (1, 7, 8, 15, 16):
        codes = goal_codes(n)
        assert len({tuple(c) for c in codes}) == n + 1  # one code each, and "none"
        assert not codes[0].any()
    assert goal_codes(7).shape == (8, 3)  # the thesis world keeps its 15-dim observation
    _, spec = world(seed=2, depth=6, traps=2, river=True)  # more than 7 targets
    assert len(spec.targets) > 7 and spec.obs_dim_mixing == 2 + 4 + spec.inventory_slots
