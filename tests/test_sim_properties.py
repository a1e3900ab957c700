"""Property tests of the crafting simulator: invariants that hold for any seed and any actions.

Each example draws a seed, an episode start (plain, next to the river crossing with the crossing
item had, or in the zones with a random inventory) and an action sequence drawn as a NumPy array
from a seed (a random mix of moves and interacts), then checks every step of a CraftSim with 8
environments of the default world.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dagcraft.services.sim.core import N_ACTIONS, CraftSim
from dagcraft.world import load_world

SPEC = load_world()
N = 8
A = SPEC.n_agents
W, H = SPEC.width, SPEC.height
ENEMY = SPEC.enemy
CROSS_BIT = SPEC.bits([SPEC.crossing_item])
ENEMY_BIT = SPEC.bits(["enemy"])
ALL_BITS = (1 << len(SPEC.items)) - 1
ITEM_REWARD = np.array(
    [SPEC.producer[it].reward if it in SPEC.producer else 0.0 for it in SPEC.items], np.float64
)
ITEM_SHIFTS = np.arange(len(SPEC.items))


def _mask(rect) -> np.ndarray:
    m = np.zeros((H, W), bool)
    if rect is not None:
        m[rect.y : rect.y + rect.h, rect.x : rect.x + rect.w] = True
    return m


RIVER = _mask(SPEC.river)
CROSSING = _mask(SPEC.crossing)
TERRITORY = _mask(ENEMY.territory)

# cells within a few steps of the crossing that a team holding the crossing item may stand on
_c = SPEC.crossing
NEAR_CROSSING = [
    (x, y)
    for x in range(_c.x - 3, _c.x + _c.w + 3)
    for y in range(_c.y - 2, _c.y + _c.h + 2)
    if not RIVER[y, x] or CROSSING[y, x]
]
ZONE_CELLS = {z.name: z.rect.cells() for z in SPEC.zones}

STARTS = ("plain", "crossing", "zones")
MODES = ("dynamic", "static")

seeds = st.integers(0, 2**32 - 1)
steps = st.integers(1, 200)


def actions_from(seed: int, n_steps: int) -> np.ndarray:
    """(n_steps, N, A) actions with a random per-sequence mix of the five actions."""
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.full(N_ACTIONS, 0.7))
    return rng.choice(N_ACTIONS, size=(n_steps, N, A), p=p).astype(np.intp)


def setup(sim: CraftSim, start: str, seed: int) -> None:
    """Move the freshly reset sim to a start state (what a test can write: positions, bits)."""
    rng = np.random.default_rng(seed ^ 0x5EED)
    if start == "crossing":
        sim.bits[:] |= CROSS_BIT
        sim.bits[:] |= rng.integers(0, ALL_BITS + 1, size=N) & ~ENEMY_BIT
        pick = rng.integers(0, len(NEAR_CROSSING), size=(N, A))
        for e in range(N):
            for a in range(A):
                sim.x[e, a], sim.y[e, a] = NEAR_CROSSING[pick[e, a]]
    elif start == "zones":
        sim.bits[:] = rng.integers(0, ALL_BITS + 1, size=N)
        for e in range(N):
            reachable = [
                z.name
                for z in SPEC.zones
                if sim.bits[e] & CROSS_BIT or not TERRITORY[z.rect.y, z.rect.x]
            ]
            for a in range(A):
                cells = ZONE_CELLS[reachable[rng.integers(len(reachable))]]
                sim.x[e, a], sim.y[e, a] = cells[rng.integers(len(cells))]
    # half the envs start late in their episode, so runs also see truncation and auto-reset
    late = rng.random(N) < 0.5
    sim.t[late] = rng.integers(SPEC.episode_length - 150, SPEC.episode_length, size=late.sum())
    # a team holding the enemy's item has beaten it: keep the state consistent
    sim.ehp[(sim.bits & ENEMY_BIT) != 0] = 0
    sim.build_obs()


def make(seed: int, mode: str, start: str, obs_mode: str = "hrl") -> CraftSim:
    sim = CraftSim(SPEC, N, enemy_mode=mode, obs_mode=obs_mode)
    sim.reset(seed=seed)
    setup(sim, start, seed)
    return sim


def check_state(sim: CraftSim) -> None:
    x, y = sim.x, sim.y
    assert ((x >= 0) & (x < W) & (y >= 0) & (y < H)).all()
    on_river = RIVER[y, x]
    on_crossing = CROSSING[y, x]
    assert not (on_river & ~on_crossing).any(), "an agent stands in the river"
    has_crossing_item = (sim.bits & CROSS_BIT) != 0
    assert not (on_crossing & ~has_crossing_item[:, None]).any(), "crossed without the item"
    assert TERRITORY[sim.ey, sim.ex].all(), "the enemy left its territory"
    if sim.enemy_mode == "static":
        assert (sim.ex == ENEMY.home[0]).all() and (sim.ey == ENEMY.home[1]).all()
    assert ((sim.ehp >= 0) & (sim.ehp <= ENEMY.hp)).all()
    assert ((sim.hp > 0) & (sim.hp <= SPEC.agent_hp)).all()
    assert ((sim.bits >= 0) & (sim.bits <= ALL_BITS)).all()
    assert ((sim.t >= 0) & (sim.t < SPEC.episode_length)).all()
    for arr in (sim.obs, sim.state):
        assert np.isfinite(arr).all()
        assert ((arr >= 0.0) & (arr <= 1.0)).all()
    # the observation describes the current state (also right after an auto-reset)
    obs = sim.obs
    np.testing.assert_allclose(obs[:, :, 0] * (W - 1), x, atol=1e-4)
    np.testing.assert_allclose(obs[:, :, 1] * (H - 1), y, atol=1e-4)
    inv = (sim.bits[:, None] >> ITEM_SHIFTS) & 1
    assert (obs[:, :, 5 : 5 + len(SPEC.items)] == inv[:, None, :]).all()
    assert (obs[:, :, 5 + len(SPEC.items) : 5 + SPEC.inventory_slots] == 0).all()
    if sim.obs_mode == "hrl":
        onehot = obs[:, :, 5 + SPEC.inventory_slots :]
        assert (onehot.sum(axis=2) == 1).all()
        assert (onehot.argmax(axis=2) == sim.options).all()
        np.testing.assert_allclose(obs[:, 0, 4] * ENEMY.hp, sim.ehp, atol=1e-3)


def check_step(sim: CraftSim, before: np.ndarray, t_before: np.ndarray) -> None:
    done = np.zeros(N, bool)
    done[sim.done_ids] = True
    live = ~done
    after = sim.bits
    # within an episode no item is ever lost
    assert ((before[live] & ~after[live]) == 0).all(), "an item was lost"
    assert (sim.gained[live] == (after[live] & ~before[live])).all()
    assert (sim.t[live] == t_before[live] + 1).all()
    # an episode that ended reports its last inventory; gained is measured before the reset
    assert (sim.gained[done] == (sim.final_bits & ~before[done])).all()
    assert ((before[done] & ~sim.final_bits) == 0).all()
    assert (sim.final_length == t_before[done] + 1).all()
    assert (after[done] == 0).all() and (sim.t[done] == 0).all()
    ended = sim.terminated | sim.truncated
    assert (ended == done).all()
    assert not (sim.terminated & sim.truncated).any()
    # the shared reward: the step penalty plus the reward of every item gained in the step
    gained_bits = (sim.gained[:, None] >> ITEM_SHIFTS) & 1
    expected = SPEC.step_penalty + gained_bits @ ITEM_REWARD
    np.testing.assert_allclose(sim.rewards, expected, rtol=0, atol=1e-5)


def run_checked(sim: CraftSim, actions: np.ndarray) -> tuple[int, int]:
    """Step through ``actions`` checking every step; returns (items gained, episodes ended)."""
    check_state(sim)
    gained_total = ended = 0
    for act in actions:
        before, t_before = sim.bits.copy(), sim.t.copy()
        sim.step(act)
        check_step(sim, before, t_before)
        check_state(sim)
        gained_total += int((sim.gained != 0).sum())
        ended += len(sim.done_ids)
    return gained_total, ended


@settings(max_examples=100, deadline=None)
@given(
    seed=seeds,
    action_seed=seeds,
    n_steps=steps,
    mode=st.sampled_from(MODES),
    start=st.sampled_from(STARTS),
)
def test_invariants_hold_for_any_actions(seed, action_seed, n_steps, mode, start):
    sim = make(seed, mode, start)
    run_checked(sim, actions_from(action_seed, n_steps))


@settings(max_examples=40, deadline=None)
@given(seed=seeds, action_seed=seeds, mode=st.sampled_from(MODES))
def test_invariants_in_mixing_mode(seed, action_seed, mode):
    sim = make(seed, mode, "zones", obs_mode="mixing")
    rng = np.random.default_rng(seed)
    sim.goals[:] = rng.integers(-1, len(SPEC.targets), size=(N, A))
    sim.build_obs()
    run_checked(sim, actions_from(action_seed, 60))


def test_the_checks_see_items_gained_and_the_far_side():
    """The property runs reach what they check: crafting happens and agents cross the river."""
    gained = ended = crossed = 0
    for i in range(4):
        sim = make(i, "dynamic", "zones")
        g, e = run_checked(sim, actions_from(100 + i, 150))
        gained, ended = gained + g, ended + e
        sim = make(i, "dynamic", "crossing")
        for act in actions_from(200 + i, 40):
            sim.step(act)
            crossed += int((sim.x >= SPEC.river.x + SPEC.river.w).sum())
    assert gained > 0 and ended > 0 and crossed > 0


@settings(max_examples=40, deadline=None)
@given(
    seed=seeds,
    action_seed=seeds,
    n_steps=steps,
    mode=st.sampled_from(MODES),
    start=st.sampled_from(STARTS),
)
def test_same_seed_and_actions_give_the_same_trajectory(seed, action_seed, n_steps, mode, start):
    a = make(seed, mode, start)
    b = make(seed, mode, start)
    for act in actions_from(action_seed, n_steps):
        a.step(act)
        b.step(act)
        for name in ("x", "y", "hp", "ex", "ey", "ehp", "bits", "t", "rewards", "obs", "state"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        np.testing.assert_array_equal(a.done_ids, b.done_ids)
        np.testing.assert_array_equal(a.terminated, b.terminated)


@settings(max_examples=10, deadline=None)
@given(seed=seeds)
def test_reset_is_reproducible_and_starts_on_the_near_side(seed):
    a = CraftSim(SPEC, N, seed=1)
    b = CraftSim(SPEC, N, seed=2)
    a.reset(seed=seed)
    b.reset(seed=seed)
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.state, b.state)
    assert all(SPEC.spawn.contains(int(x), int(y)) for x, y in zip(a.x.flat, a.y.flat, strict=True))
    assert (a.bits == 0).all() and (a.t == 0).all() and (a.ehp == ENEMY.hp).all()
    assert (a.options == np.array(SPEC.initial_option_indices)).all()
