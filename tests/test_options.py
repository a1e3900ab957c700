"""The option controller on scripted step sequences (triggers, staleness, cooldown, pending,
answers), and the simulator's pause of the envs that await the commander."""

from __future__ import annotations

import numpy as np
import pytest

from dagcraft.contracts import Trigger
from dagcraft.services.sim.core import N_ACTIONS, CraftSim
from dagcraft.services.sim.options import OptionController
from dagcraft.world import load_world

SPEC = load_world()
OPT = SPEC.option_index
IDLE = SPEC.idle_index
WOOD, STONE, PICKAXE = OPT["COLLECT_WOOD"], OPT["COLLECT_STONE"], OPT["CRAFT_PICKAXE"]
NO_DONE = np.zeros(0, np.intp)


class Script:
    """A controller over ``n`` envs plus helpers to feed it one step at a time."""

    def __init__(self, n: int = 3, options=None, **kw):
        self.n = n
        init = SPEC.initial_option_indices if options is None else options
        self.options = np.array([init] * n, np.intp)
        self.ctl = OptionController(SPEC, self.options, **kw)
        self.bits = np.zeros(n, np.intp)

    def step(self, stepped=None, success=None, done=NO_DONE, phi=None):
        stepped = np.ones(self.n, bool) if stepped is None else np.asarray(stepped, bool)
        ok = np.zeros((self.n, SPEC.n_agents), bool)
        for env, agent in success or ():
            ok[env, agent] = True
        return self.ctl.after_step(stepped, ok, np.asarray(done, np.intp), self.bits, phi)

    def run(self, steps: int, **kw):
        """Step ``steps`` times; the requests returned (None entries dropped), with step numbers."""
        out = []
        for k in range(1, steps + 1):
            req = self.step(**kw)
            if req is not None:
                out.append((k, req))
        return out


def test_success_latches_a_trigger_and_requests():
    s = Script(stale_steps=1000, cooldown=0)
    s.bits[1] = SPEC.bits(["wood"])
    assert s.step() is None
    req = s.step(success=[(1, 0)])
    assert req is not None and len(req) == 1
    assert req.env_ids.tolist() == [1]
    assert req.triggers.tolist() == [[Trigger.SUCCESS, Trigger.NONE]]
    assert req.bits.tolist() == [SPEC.bits(["wood"])]
    assert req.options.tolist() == [[WOOD, STONE]]
    assert req.ages.tolist() == [[2, 2]]
    assert req.request_ids[0] >= 1
    assert s.ctl.pending.tolist() == [False, True, False]
    assert s.ctl.trigger[1].tolist() == [Trigger.SUCCESS, Trigger.NONE]  # latched until answered
    assert s.ctl.counters["successes"] == 1 and s.ctl.counters["queries"] == 1
    # the request holds copies: later writes do not change it
    s.options[1] = IDLE
    assert req.options.tolist() == [[WOOD, STONE]]


def test_success_of_the_acting_option_is_read_from_gained_bits():
    s = Script(n=2)
    gained = np.array([SPEC.bits(["wood"]), SPEC.bits(["stone", "wood"])], np.intp)
    acting = np.array([[WOOD, STONE], [PICKAXE, STONE]], np.intp)
    assert s.ctl.success(gained, acting).tolist() == [[True, False], [False, True]]


def test_request_ids_are_unique_and_increasing():
    s = Script(n=4, stale_steps=1000, cooldown=0)
    r1 = s.step(success=[(0, 0), (2, 1)])
    r2 = s.step(success=[(3, 0)])
    ids = [*r1.request_ids.tolist(), *r2.request_ids.tolist()]
    assert r1.env_ids.tolist() == [0, 2] and r2.env_ids.tolist() == [3]
    assert ids == sorted(set(ids)) and len(ids) == 3
    assert r1.request_ids.dtype == np.uint64


@pytest.mark.parametrize("stale_steps", [1, 5, 12])
def test_staleness_after_exactly_stale_steps(stale_steps):
    s = Script(stale_steps=stale_steps, cooldown=0)
    hits = s.run(stale_steps + 3)
    assert hits, "never stale"
    first_step, req = hits[0]
    assert first_step == stale_steps
    assert req.env_ids.tolist() == [0, 1, 2]
    assert (req.triggers == Trigger.STALE).all()
    assert (req.ages == stale_steps).all()
    assert s.ctl.counters["stale"] == 3 * SPEC.n_agents
    assert len(hits) == 1  # pending afterwards: no second query
    assert s.ctl.counters["stale"] == 3 * SPEC.n_agents  # a stale trigger is counted once


def test_idle_is_never_stale():
    s = Script(options=(IDLE, STONE), stale_steps=4, cooldown=0)
    (k, req), *_ = s.run(4)
    assert k == 4
    assert req.triggers[:, 0].tolist() == [Trigger.NONE] * 3  # the idle agent
    assert req.triggers[:, 1].tolist() == [Trigger.STALE] * 3

    s = Script(options=(IDLE, IDLE), stale_steps=4, cooldown=0)
    assert s.run(200) == []
    assert s.ctl.counters["stale"] == 0 and s.ctl.counters["queries"] == 0
    assert (s.ctl.age == 200).all()


def answer_all(s: Script, req, options=None) -> int:
    opts = np.full((len(req), SPEC.n_agents), -1) if options is None else np.asarray(options)
    return s.ctl.apply(req.env_ids, req.request_ids, opts)


def test_cooldown_delays_a_query_but_does_not_lose_it():
    cooldown = 5
    s = Script(n=2, stale_steps=1000, cooldown=cooldown)
    req = s.step(success=[(0, 0)])
    assert req.env_ids.tolist() == [0]
    assert answer_all(s, req, [[PICKAXE, PICKAXE]]) == 1
    assert s.ctl.cooldown.tolist() == [cooldown, 0]
    # a new success on the first step of the cooldown ...
    assert s.step(success=[(0, 1)]) is None
    assert s.ctl.trigger[0].tolist() == [Trigger.NONE, Trigger.SUCCESS]  # ... is latched ...
    for _ in range(cooldown - 2):
        assert s.step() is None  # ... not asked during the cooldown ...
    req = s.step()
    assert req is not None and req.env_ids.tolist() == [0]  # ... and asked when it elapses
    assert req.triggers.tolist() == [[Trigger.NONE, Trigger.SUCCESS]]
    assert req.options.tolist() == [[PICKAXE, PICKAXE]]
    assert req.ages.tolist() == [[cooldown, cooldown]]


def test_cooldown_does_not_hold_back_other_envs():
    s = Script(n=2, stale_steps=1000, cooldown=10)
    answer_all(s, s.step(success=[(0, 0)]))
    req = s.step(success=[(1, 1)])
    assert req is not None and req.env_ids.tolist() == [1]


def test_stale_during_cooldown_waits_for_it():
    s = Script(n=1, stale_steps=3, cooldown=8)
    req = s.step(success=[(0, 0)])
    answer_all(s, req)
    hits = s.run(10)
    assert [k for k, _ in hits] == [8]  # stale at 3, asked when the cooldown ends at 8
    assert (hits[0][1].triggers == Trigger.STALE).all()


def test_pending_envs_do_not_query_again():
    s = Script(n=2, stale_steps=4, cooldown=0)
    req = s.step(success=[(0, 0)])
    assert req.env_ids.tolist() == [0]
    # paused (not stepped) while pending: new triggers latch but no second query
    for _ in range(10):
        req2 = s.step(stepped=[False, True], success=[(0, 1)])
        assert req2 is None or 0 not in req2.env_ids.tolist()
    assert s.ctl.pending[0]
    # even if the caller stepped it anyway, a pending env is not asked twice
    for _ in range(10):
        req2 = s.step(success=[(0, 0), (0, 1)])
        assert req2 is None or 0 not in req2.env_ids.tolist()
    assert s.ctl.counters["queries"] == 2  # env 0 once, env 1 once (stale)


def test_apply_ignores_superseded_and_repeated_answers():
    s = Script(n=2, stale_steps=1000, cooldown=3)
    req = s.step(success=[(0, 0), (1, 1)])
    rid = req.request_ids
    # a wrong (superseded) id for env 0, the current one for env 1
    n = s.ctl.apply(req.env_ids, np.array([rid[0] + 100, rid[1]], np.uint64),
                    np.array([[PICKAXE, PICKAXE], [IDLE, IDLE]]))  # fmt: skip
    assert n == 1
    assert s.ctl.counters["ignored_answers"] == 1
    assert s.options.tolist() == [[WOOD, STONE], [IDLE, IDLE]]
    assert s.ctl.pending.tolist() == [True, False]
    assert s.ctl.trigger[0].tolist() == [Trigger.SUCCESS, Trigger.NONE]  # still awaiting its answer
    assert s.ctl.cooldown.tolist() == [0, 3]
    # answering env 1 again with the same id: it is no longer pending
    assert s.ctl.apply(req.env_ids[1:], rid[1:], np.array([[WOOD, WOOD]])) == 0
    assert s.ctl.counters["ignored_answers"] == 2
    assert s.options[1].tolist() == [IDLE, IDLE]
    # the current answer for env 0 still applies
    assert s.ctl.apply(req.env_ids[:1], rid[:1], np.array([[PICKAXE, PICKAXE]])) == 1
    assert s.options[0].tolist() == [PICKAXE, PICKAXE]


def test_answer_to_a_request_superseded_by_an_episode_reset_is_ignored():
    s = Script(n=1, stale_steps=1000, cooldown=0)
    req = s.step(success=[(0, 0)])
    s.ctl.reset_envs(np.array([0]))
    assert answer_all(s, req, [[IDLE, IDLE]]) == 0
    assert s.options.tolist() == [list(SPEC.initial_option_indices)]
    assert s.ctl.counters["ignored_answers"] == 1


def test_minus_one_keeps_the_agents_option():
    s = Script(n=2, stale_steps=1000, cooldown=4)
    s.run(3)
    req = s.step(success=[(0, 0)])
    assert answer_all(s, req, [[-1, PICKAXE]]) == 1
    assert s.options.tolist() == [[WOOD, PICKAXE], [WOOD, STONE]]
    assert s.ctl.age.tolist() == [[0, 0], [4, 4]]  # the answered env starts its options afresh
    assert (s.ctl.trigger[0] == Trigger.NONE).all()
    assert not s.ctl.pending[0]


def test_paused_envs_do_not_age():
    s = Script(n=2, stale_steps=5, cooldown=3)
    s.ctl.cooldown[:] = 3
    hits = s.run(20, stepped=[True, False])
    assert s.ctl.age.tolist() == [[20, 20], [0, 0]]
    assert s.ctl.cooldown.tolist() == [0, 3]
    assert all(1 not in r.env_ids.tolist() for _, r in hits)
    assert [k for k, _ in hits] == [5]  # env 0 stale at 5 (its cooldown ended at 3)
    assert hits[0][1].env_ids.tolist() == [0]


def test_reset_envs_restores_the_initial_options():
    s = Script(n=3, stale_steps=2, cooldown=0)
    req = s.step(success=[(1, 0)])
    answer_all(s, req, [[IDLE, PICKAXE]])
    s.run(3)
    s.options[2] = [PICKAXE, IDLE]
    s.ctl.reset_envs(np.array([1, 2]))
    init = list(SPEC.initial_option_indices)
    assert s.options[1:].tolist() == [init, init]
    assert (s.ctl.age[1:] == 0).all() and (s.ctl.trigger[1:] == Trigger.NONE).all()
    assert not s.ctl.pending[1:].any() and (s.ctl.cooldown[1:] == 0).all()
    assert (s.ctl.request_id[1:] == 0).all()
    assert s.ctl.pending[0] and (s.ctl.age[0] == 4).all()  # env 0 untouched (stale at 2)


def test_done_envs_are_reset_in_after_step_and_do_not_query():
    s = Script(n=2, stale_steps=1000, cooldown=0)
    s.options[:] = [[PICKAXE, PICKAXE], [PICKAXE, PICKAXE]]
    req = s.step(success=[(0, 0), (1, 0)], done=[1])
    assert req.env_ids.tolist() == [0]  # the success of the ended episode is dropped
    assert s.options[1].tolist() == list(SPEC.initial_option_indices)
    assert (s.ctl.age[1] == 0).all()


def test_progress_staleness_waits_while_the_potential_improves():
    stale, window = 5, 3
    s = Script(n=1, stale_steps=stale, cooldown=0, staleness="progress", progress_window=window)
    phi = np.zeros((1, SPEC.n_agents), np.float32)
    for k in range(1, 31):  # improving every step, far past stale_steps
        phi += 1.0
        assert s.step(phi=phi) is None, k
    assert (s.ctl.age == 30).all()
    # the potential stalls: stale once it has not improved for `window` steps
    for k in range(1, window):
        assert s.step(phi=phi) is None, k
    req = s.step(phi=phi)
    assert req is not None and (req.triggers == Trigger.STALE).all()


def test_progress_staleness_needs_stale_steps_too():
    stale, window = 8, 2
    s = Script(n=1, stale_steps=stale, cooldown=0, staleness="progress", progress_window=window)
    phi = np.full((1, SPEC.n_agents), 10.0, np.float32)  # never improves after the first step
    hits = s.run(stale + 2, phi=phi)
    assert [k for k, _ in hits] == [stale]


def test_progress_staleness_ignores_negligible_improvements():
    s = Script(n=1, stale_steps=4, cooldown=0, staleness="progress", progress_window=3)
    phi = np.zeros((1, SPEC.n_agents), np.float32)
    for _ in range(3):
        phi += 1.0
        assert s.step(phi=phi) is None
    hits = []
    for k in range(1, 6):
        phi += 1e-4  # below the 1e-3 progress threshold
        if s.step(phi=phi) is not None:
            hits.append(k)
    assert hits == [3]


def test_progress_staleness_is_per_agent():
    s = Script(n=1, stale_steps=2, cooldown=0, staleness="progress", progress_window=2)
    phi = np.zeros((1, SPEC.n_agents), np.float32)
    req = None
    for _ in range(6):
        phi[0, 0] += 1.0  # agent 0 walks toward its target, agent 1 stands still
        req = req or s.step(phi=phi)
    assert req is not None
    assert req.triggers.tolist() == [[Trigger.NONE, Trigger.STALE]]


def test_fixed_staleness_ignores_progress():
    s = Script(n=1, stale_steps=4, cooldown=0, staleness="fixed")
    phi = np.zeros((1, SPEC.n_agents), np.float32)
    hits = []
    for k in range(1, 7):
        phi += 1.0
        if s.step(phi=phi) is not None:
            hits.append(k)
    assert hits == [4]


def test_unknown_staleness_is_rejected():
    with pytest.raises(ValueError, match="staleness"):
        OptionController(SPEC, np.zeros((1, 2), np.intp), staleness="sometimes")


def test_state_dict_round_trip():
    a = Script(n=2, stale_steps=3, cooldown=2)
    answer_all(a, a.step(success=[(0, 0)]))
    a.run(2)
    b = Script(n=2, stale_steps=3, cooldown=2)
    b.ctl.load_state_dict(a.ctl.state_dict())
    for _ in range(5):
        ra, rb = a.step(), b.step()
        assert (ra is None) == (rb is None)
        if ra is not None:
            assert ra.env_ids.tolist() == rb.env_ids.tolist()
            assert ra.request_ids.tolist() == rb.request_ids.tolist()
    assert a.ctl.counters == b.ctl.counters


# ---- the simulator's pause ---------------------------------------------------------------------
def test_paused_envs_are_frozen_in_the_simulator():
    n = 6
    sim = CraftSim(SPEC, n, enemy_mode="dynamic", seed=0)
    sim.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        sim.step(rng.integers(0, N_ACTIONS, (n, SPEC.n_agents)))
    sim.options[:] = rng.integers(0, len(SPEC.options), (n, SPEC.n_agents))
    sim.bits[:] = rng.integers(0, 1 << len(SPEC.items), n)
    # env 2 is one step from truncation: paused, it must not end (nor reset)
    sim.t[2] = SPEC.episode_length - 1
    sim.t[4] = SPEC.episode_length - 1  # active: it ends this step
    sim.build_obs()
    active = np.array([True, False, False, True, True, False])
    frozen = {k: getattr(sim, k)[~active].copy() for k in CraftSim._STATE}
    obs_before = sim.obs[~active].copy()
    state_before = sim.state[~active].copy()
    moved = 0
    for step in range(25):
        x_before = sim.x[active].copy()
        sim.step(rng.integers(0, N_ACTIONS, (n, SPEC.n_agents)), active)
        moved += int((sim.x[active] != x_before).sum())
        for k, v in frozen.items():
            np.testing.assert_array_equal(getattr(sim, k)[~active], v, err_msg=k)
        assert (sim.rewards[~active] == 0).all()
        assert not (sim.terminated | sim.truncated)[~active].any()
        assert (sim.gained[~active] == 0).all()
        assert not np.isin(sim.done_ids, np.flatnonzero(~active)).any()
        assert len(sim.done_ids) == len(sim.final_bits) == len(sim.final_length)
        if step == 0:
            assert sim.done_ids.tolist() == [4]  # the active env at the limit ended
            assert (sim.rewards[active] != 0).all()  # at least the step penalty
        np.testing.assert_array_equal(sim.obs[~active], obs_before)
        np.testing.assert_array_equal(sim.state[~active], state_before)
    assert moved > 0  # the active envs did move
    assert (sim.t[active] > 0).all()
