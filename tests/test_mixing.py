"""The Mixing Board's commander side (thesis chapter 5): the safety layer (clip, softmax budget,
EMA, DAG guardrails), the critic trigger, rollback, lambda decay, prompt and reply parsing with
aliases, the async bridge, and the board end to end with the scripted backend."""

from __future__ import annotations

import itertools
import json
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dagcraft.services.commander.core import OracleBackend, ScriptedWeights
from dagcraft.services.commander.llm import LLMBackend, LLMSettings, ScriptedClient
from dagcraft.services.commander.mixing import (
    INSTRUCTION,
    CriticTrigger,
    LambdaSchedule,
    MixingBoard,
    MixingConfig,
    Rollback,
    WeightBridge,
    apply_guardrails,
    clip_logits,
    ema,
    guardrail_mask,
    parse_weights_reply,
    situation_report,
    softmax_budget,
    target_depths,
    weight_key,
)
from dagcraft.world import load_world

SPEC = load_world()
NAMES = [t.name for t in SPEC.targets]
N = len(SPEC.targets)
SUBTASKS = [s.name for s in SPEC.subtasks]

finite = st.floats(allow_nan=False, allow_infinity=False)
logit_vectors = st.lists(finite, min_size=N, max_size=N)


def test_defaults_are_table_3():
    cfg = MixingConfig()
    assert (cfg.tau, cfg.ema_alpha, cfg.logit_clip, cfg.logit_sum_clip) == (0.5, 0.2, 3.0, 15.0)
    assert (cfg.plateau_window, cfg.plateau_eps, cfg.z_sigma, cfg.z_window) == (10, 0.02, 1.5, 100)
    assert (cfg.cooldown, cfg.eta_decay, cfg.rollback) == (25, 0.995, False)
    assert (cfg.rollback_window, cfg.rollback_drop) == (25, 0.20)
    assert (cfg.lambda_init, cfg.lambda_final, cfg.lambda_decay_updates) == (1.0, 0.01, 500)
    # the decay trigger is the world's bottleneck: in the thesis world the crossing's bridge
    assert (cfg.lambda_trigger_subtask, cfg.lambda_trigger_rate) == (None, 0.4)
    assert LambdaSchedule.from_config(cfg, SPEC).subtask == SPEC.bottleneck == "bridge"
    assert (cfg.max_retries, cfg.backoff_base_s) == (3, 1.0)
    assert cfg.budget is None and cfg.budget_for(SPEC) == 7.0
    assert NAMES == ["wood", "stone", "workbench", "iron", "bridge", "enemy", "gold"]
    with pytest.raises(ValueError, match="tau"):
        MixingConfig(tau=0)


# ---- softmax budget, EMA, clipping ------------------------------------------------------------


@given(logit_vectors, st.sampled_from([0.05, 0.5, 1.0, 10.0]), st.sampled_from([1.0, 7.0, 12.5]))
def test_softmax_budget_sums_to_k_for_any_finite_logits(c, tau, k):
    w = softmax_budget(c, tau, k)
    assert w.shape == (N,)
    assert np.all(np.isfinite(w)) and np.all(w >= 0)
    assert w.sum() == pytest.approx(k, rel=1e-12)
    assert w[int(np.argmax(c))] == w.max()  # the largest logit gets the largest weight


def test_softmax_budget_extremes_and_sharpening():
    for c in ([1e308, -1e308, 0, 0, 0, 0, 0], [-1e300] * N, [5e307] * N):
        w = softmax_budget(c, 0.5, 7)
        assert w.sum() == pytest.approx(7.0)
    assert softmax_budget(np.zeros(N)) == pytest.approx(np.ones(N))
    c = np.array([2.0, 1, 0, 0, 0, 0, 0])
    assert softmax_budget(c, 0.5)[0] > softmax_budget(c, 1.0)[0]  # tau < 1 sharpens


@given(logit_vectors, logit_vectors, st.floats(0.01, 1.0))
def test_ema_keeps_the_budget(a, b, alpha):
    new, old = softmax_budget(a), softmax_budget(b)
    out = ema(new, old, alpha)
    assert out.sum() == pytest.approx(7.0, rel=1e-12)
    assert np.all(out >= np.minimum(new, old) - 1e-12)
    assert np.all(out <= np.maximum(new, old) + 1e-12)


def test_ema_formula():
    assert ema([7, 0], [0, 7], 0.2) == pytest.approx([1.4, 5.6])


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=N, max_size=N))
def test_clip_logits_bounds_and_ranking(c):
    out = clip_logits(c, 3.0, 15.0)
    assert np.all(np.isfinite(out))
    assert np.all(np.abs(out) <= 3.0)
    assert out.sum() <= 15.0 + 1e-9
    x = np.nan_to_num(np.asarray(c, float), nan=0.0, posinf=0.0, neginf=0.0)
    for i in range(N):  # order is kept (ties may appear only through the clip itself)
        for j in range(N):
            if x[i] > x[j]:
                assert out[i] >= out[j]


def test_clip_logits_examples():
    c = [10, -10, 1, np.nan, np.inf, -np.inf, 2]
    assert clip_logits(c).tolist() == [3, -3, 1, 0, 0, 0, 2]
    # all at the cap: 21 > 15, positives scaled by 15/21 -> the sum is exactly 15
    out = clip_logits([5] * 7)
    assert out == pytest.approx([15 / 7] * 7) and out.sum() == pytest.approx(15.0)
    # a negative part is kept; the positive part shrinks so the sum is 15
    out = clip_logits([3, 3, 3, 3, 3, 3, -1])
    assert out[-1] == -1 and out.sum() == pytest.approx(15.0)
    assert out[:6] == pytest.approx([16 / 6] * 6)
    assert clip_logits([1, 2, 3]).tolist() == [1, 2, 3]  # under the bound: unchanged


# ---- guardrails --------------------------------------------------------------------------------


def reachable_inventories():
    seen, todo = {0}, [0]
    while todo:
        bits = todo.pop()
        for s in SPEC.available(bits):
            nxt = bits | SPEC.bits([s.produces])
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return sorted(seen)


def test_guardrails_on_every_reachable_completion_pattern():
    rng = np.random.default_rng(0)
    inventories = reachable_inventories()
    assert len(inventories) > 10
    for bits in inventories:
        done = set(SPEC.names(bits))  # items = subtask names in this world
        completion = {
            s.name: float(rng.uniform(0.01, 1.0)) if s.produces in done else 0.0
            for s in SPEC.subtasks
        }
        mask = guardrail_mask(SPEC, completion, 0.01)
        for t in SPEC.targets:  # allowed iff some subtask's direct requirements are had
            subs = [SPEC.subtask_by_name[s] for s in t.subtasks]
            expect = any(SPEC.bits(s.requires) & bits == SPEC.bits(s.requires) for s in subs)
            assert mask[t.index] == expect, (SPEC.names(bits), t.name)
        for t in SPEC.feasible_targets(bits):
            assert mask[t.index]
        w = apply_guardrails(softmax_budget(rng.normal(size=N)), mask, SPEC, 7.0)
        assert np.all(w[~mask] == 0) and np.all(w[mask] > 0)
        assert w.sum() == pytest.approx(7.0)


def test_guardrail_examples():
    def allowed(**completion):
        mask = guardrail_mask(SPEC, completion, 0.01)
        return {n for n, ok in zip(NAMES, mask, strict=True) if ok}

    assert allowed() == {"wood", "stone"}
    assert allowed(wood=0.5) == {"wood", "stone", "bridge"}
    assert allowed(wood=0.5, stone=0.005) == {"wood", "stone", "bridge"}  # below the threshold
    assert allowed(wood=0.5, stone=0.2) == {"wood", "stone", "bridge", "workbench"}
    full = dict.fromkeys(SUBTASKS, 1.0)
    assert allowed(**full) == set(NAMES)
    del full["sword"]
    assert "enemy" not in allowed(**full) and "gold" not in allowed(**full)


def test_guardrail_renormalizes_and_falls_back_to_roots():
    w = np.ones(N)
    mask = guardrail_mask(SPEC, {}, 0.01)
    out = apply_guardrails(w, mask, SPEC, 7.0)
    assert out.tolist() == [3.5, 3.5, 0, 0, 0, 0, 0]
    out = apply_guardrails(w, np.zeros(N, bool), SPEC, 7.0)  # nothing allowed: the roots
    assert out.tolist() == [3.5, 3.5, 0, 0, 0, 0, 0]
    out = apply_guardrails(np.zeros(N), mask, SPEC, 7.0)  # no mass on allowed: even split
    assert out.tolist() == [3.5, 3.5, 0, 0, 0, 0, 0]


# ---- the critic trigger -----------------------------------------------------------------------


def flat(rate=0.4):
    return dict.fromkeys(SUBTASKS, rate)


def calm(i):
    return 1.0 + 0.1 * (i % 2)  # z of a calm value against a calm history is at most 1


def test_trigger_fires_on_plateau_and_spike():
    trig = CriticTrigger(SUBTASKS)
    for i in range(30):
        assert trig.update(flat(), calm(i)) is None
    res = trig.update(flat(), 3.0)
    assert res is not None and res.stage == "plateau"
    assert res.z == pytest.approx((3.0 - 1.05) / 0.05, rel=1e-6)
    assert res.threshold == 1.5
    assert "plateau" in res.reason and f"{res.z:.2f}" in res.reason
    assert trig.eta == pytest.approx(0.995)
    assert trig.threshold == pytest.approx(1.5 / 0.995)


def test_trigger_needs_history():
    trig = CriticTrigger(SUBTASKS)
    for i in range(5):
        trig.update(flat(), calm(i))
    assert trig.update(flat(), 100.0) is None


def test_trigger_silent_while_improving():
    trig = CriticTrigger(SUBTASKS)
    for i in range(60):
        assert trig.update(flat(min(0.01 * i, 1.0)), calm(i)) is None
    assert trig.update(flat(0.6), 50.0) is None  # a spike, but progress is being made
    assert trig.last_gate is None and trig.last_z is not None and trig.last_z > 10


def test_trigger_silent_without_spike():
    trig = CriticTrigger(SUBTASKS)
    for i in range(200):
        assert trig.update(flat(), calm(i)) is None
    assert trig.last_gate == "plateau"


def test_trigger_failsafe_on_a_stuck_subtask():
    # the mean completion keeps rising (wood), so the plateau gate stays shut, but the
    # pickaxe hovers at 40%: the failsafe opens the gate
    trig = CriticTrigger(SUBTASKS)
    for i in range(36):
        trig.update({**flat(0.0), "wood": 0.025 * i, "pickaxe": 0.4}, calm(i))
        assert trig.last_gate in (None, "failsafe")
    res = trig.update({**flat(0.0), "wood": 0.9, "pickaxe": 0.4}, 5.0)
    assert res is not None and res.stage == "failsafe" and "pickaxe" in res.reason
    trig = CriticTrigger(SUBTASKS)  # the same, but the pickaxe at 97% is mastered, not stuck
    for i in range(36):
        trig.update({**flat(0.0), "wood": 0.025 * i, "pickaxe": 0.97}, calm(i))
    assert trig.update({**flat(0.0), "wood": 0.9, "pickaxe": 0.97}, 5.0) is None


def test_trigger_stays_shut_once_every_subtask_is_mastered():
    # runs/experiments/mixing_shift_furnace: at 100% completion the plateau gate was open (a flat
    # 1.0 is a plateau) and a TD-variance blip fired the trigger twice (updates 398, 432); the
    # second scripted reply changed the planner's goals and the converged policy collapsed.
    # A plateau at mastery is convergence, not stalled production (5.3.1): nothing to rescue.
    trig = CriticTrigger(SUBTASKS)
    for i in range(40):
        assert trig.update(flat(1.0), calm(i)) is None
    assert trig.update(flat(1.0), 50.0) is None
    assert trig.last_gate is None and trig.last_z is not None and trig.last_z > 10
    assert trig.update({**flat(1.0), "gold": 0.96}, 50.0) is None  # >= 95%: still mastered
    # one subtask regressing below mastery and stalling there opens the gate again
    for i in range(20):
        trig.update({**flat(1.0), "gold": 0.5}, calm(i))
    res = trig.update({**flat(1.0), "gold": 0.5}, 50.0)
    assert res is not None and res.stage == "plateau"


def test_trigger_respects_the_cooldown():
    trig = CriticTrigger(SUBTASKS)
    for i in range(30):
        trig.update(flat(), calm(i))
    assert trig.update(flat(), 3.0) is not None
    for _ in range(25):
        assert trig.update(flat(), 100.0) is None  # inside the cooldown
    assert trig.update(flat(), 1e6) is not None  # the 26th update after the fire


def test_eta_decay_raises_the_threshold():
    cfg = MixingConfig(eta_decay=0.5)
    trig = CriticTrigger(SUBTASKS, cfg)
    for i in range(30):
        trig.update(flat(), calm(i))
    first = trig.update(flat(), 3.0)
    assert first is not None and first.threshold == 1.5
    for i in range(25):
        trig.update(flat(), calm(i))
    assert trig.threshold == 3.0
    # a spike whose z is 2.25 would have fired before (> 1.5), not now (< 3.0)
    h = np.asarray(trig.var)
    std = h.std()
    v = h.mean() + 2.25 * std
    assert trig.update(flat(), v) is None
    assert trig.last_z == pytest.approx(2.25)
    second = trig.update(flat(), h.mean() + 100 * std)
    assert second is not None and second.threshold == 3.0 and second.z > 3.0
    assert trig.eta == 0.25


# ---- rollback ----------------------------------------------------------------------------------


def test_rollback_fires_on_a_big_drop_and_restores():
    rb = Rollback(25, 0.2)
    for _ in range(25):
        assert rb.observe(1.0) is None
    prev = np.arange(N, dtype=float)
    assert rb.arm(prev)
    for _ in range(24):
        assert rb.observe(0.7) is None
    out = rb.observe(0.7)
    assert out is not None and out.tolist() == prev.tolist()
    assert rb.last_drop == pytest.approx(0.3) and not rb.armed


def test_rollback_ignores_a_small_drop():
    rb = Rollback(25, 0.2)
    for _ in range(25):
        rb.observe(1.0)
    rb.arm(np.ones(N))
    assert all(rb.observe(0.9) is None for _ in range(40))
    assert rb.last_drop == pytest.approx(0.1) and not rb.armed


def test_rollback_negative_and_zero_baselines():
    rb = Rollback(5, 0.2)
    for _ in range(5):
        rb.observe(-1.0)
    rb.arm(np.ones(N))
    assert [rb.observe(-1.3) is not None for _ in range(5)] == [False] * 4 + [True]
    rb = Rollback(5, 0.2)
    rb.observe(0.0)
    rb.arm(np.ones(N))
    assert [rb.observe(0.0) for _ in range(5)][-1] is None  # no change from zero
    rb.arm(np.ones(N))
    assert [rb.observe(-0.1) is not None for _ in range(5)][-1]
    assert not Rollback().arm(np.ones(N))  # nothing observed: cannot arm


# ---- lambda schedule ---------------------------------------------------------------------------


def test_lambda_schedule():
    lam = LambdaSchedule.from_config(MixingConfig(), SPEC)
    assert all(lam.step({"bridge": 0.39}) == 1.0 for _ in range(50))
    assert lam.step({"bridge": 0.4}) == 1.0  # the decay starts here
    values = [lam.step({"bridge": 0.0}) for _ in range(600)]  # latched: drops do not matter
    assert values[0] == pytest.approx(1.0 - 0.99 / 500)
    assert values[249] == pytest.approx(0.505)
    assert values[499] == pytest.approx(0.01)
    assert all(v == pytest.approx(0.01) for v in values[499:])
    assert all(a >= b for a, b in itertools.pairwise(values))
    assert LambdaSchedule(subtask=None).step({}) == 1.0


# ---- prompt and reply parsing ------------------------------------------------------------------

REPLY = {
    "reasoning": "Get the basics.",
    "w_wood": 2.0,
    "w_stone": 1.5,
    "w_workbench": 1.0,
    "w_iron": 0.5,
    "w_bridge": 0,
    "w_enemy": -1,
    "w_gold": -2,
}


def test_weight_key():
    assert weight_key("Furnace") == "w_furnace"
    assert weight_key("Iron Vein-2") == "w_iron_vein_2"


def test_parse_plain_fenced_and_prose():
    plain = json.dumps(REPLY)
    fenced = f"Sure! Here you go:\n```json\n{json.dumps(REPLY, indent=2)}\n```\nGood luck."
    prose = f"I think {{wood first}} matters. {plain} That is all {{}}."
    for text in (plain, fenced, prose):
        p = parse_weights_reply(text, SPEC)
        assert p.logits.tolist() == [2.0, 1.5, 1.0, 0.5, 0.0, -1.0, -2.0]
        assert p.reasoning == "Get the basics." and p.unknown_keys == [] and p.missing == []


def test_parse_case_missing_unknown_and_nesting():
    p = parse_weights_reply('{"W_Wood": 1, "w_iron": "2.5", "w_castle": 9, "mood": "ok"}', SPEC)
    assert p.logits.tolist() == [1, 0, 0, 2.5, 0, 0, 0]
    assert p.unknown_keys == ["w_castle", "mood"]
    assert p.missing == ["stone", "workbench", "bridge", "enemy", "gold"]
    p = parse_weights_reply('{"reasoning": "x", "weights": {"w_gold": 1.0}}', SPEC)
    assert p.logits[SPEC.target_index["gold"]] == 1.0 and p.reasoning == "x"
    p = parse_weights_reply('{"w_wood": 1, "w_stone": 2,}', SPEC)  # trailing comma forgiven
    assert p.logits[:2].tolist() == [1, 2]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("no json here", "no JSON object"),
        ("", "no JSON object"),
        ("[1, 2, 3]", "no JSON object"),
        ('{"reasoning": "hm", "w_castle": 1}', "no known weight key"),
        ('{"w_wood": "lots"}', "non-numeric"),
        ('{"w_wood": true}', "non-numeric"),
        ('{"w_wood": [1]}', "non-numeric"),
        ('{"w_wood": NaN}', "non-finite"),
        ('{"w_wood": 1e999}', "non-finite"),
        ('{"w_wood": "inf"}', "non-finite"),
    ],
)
def test_parse_garbage_raises_value_error(text, message):
    with pytest.raises(ValueError, match=message):
        parse_weights_reply(text, SPEC)


def test_parse_deep_nesting_and_pathological_text():
    deep = '{"w_wood": ' + "[" * 100_000 + "]" * 100_000 + "}"
    with pytest.raises(ValueError, match="no JSON object"):
        parse_weights_reply(deep, SPEC)
    with pytest.raises(ValueError, match="no JSON object"):
        parse_weights_reply("{" * 50_000, SPEC)
    p = parse_weights_reply('{"w_wood": 1, "w_stone": 2,} and {"note": 1}', SPEC)
    assert p.logits[:2].tolist() == [1, 2]


def _check_parse(text):
    try:
        p = parse_weights_reply(text, SPEC)
    except ValueError:
        return
    assert p.logits.shape == (N,) and np.all(np.isfinite(p.logits))


@settings(max_examples=300)
@given(st.text())
def test_parse_any_text_is_finite_or_value_error(text):
    _check_parse(text)


json_values = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner),
    max_leaves=8,
)
keys = st.sampled_from(["w_wood", "W_STONE", "w_gold", "reasoning", "w_x", "weights"]) | st.text(
    max_size=6
)


@settings(max_examples=300)
@given(st.dictionaries(keys, json_values, max_size=6), st.text(max_size=10), st.text(max_size=10))
def test_parse_json_like_text_is_finite_or_value_error(obj, before, after):
    _check_parse(before + json.dumps(obj) + after)
    _check_parse(before + json.dumps(obj)[:-1])  # truncated


def test_report_has_the_five_parts_and_aliases():
    completion = {**flat(0.0), "wood": 1.0, "stone": 0.97, "pickaxe": 0.3}
    names = {**SPEC.display_names, "workbench": "Furnace"}
    text = situation_report(
        SPEC,
        trigger="plateau: stalled; z-score 4.20",
        completion=completion,
        td_mean=[0.1, 0.2],
        td_var=[1.0, 3.0],
        weights=np.ones(N),
        memory=[],
        display_names=names,
    )
    for part in ("## 1.", "## 2.", "## 3.", "## 4.", "## 5.", INSTRUCTION, "z-score 4.20"):
        assert part in text
    assert "Wood: 100.0% (mastered)" in text and "Stone: 97.0% (mastered)" in text
    assert "Furnace: pickaxe 30.0%" in text and "Workbench" not in text
    assert '"w_furnace": <float, logit>' in text and "w_workbench" not in text
    assert "agent 1: mean 0.2, variance 3" in text and "variance 2 (over agents)" in text


def test_aliases_map_replies_back():
    board = MixingBoard(SPEC)  # nobody to ask
    board.set_alias("workbench", "Furnace")
    assert board.aliases["workbench"] == "Furnace"
    p = parse_weights_reply('{"w_furnace": 2.0, "w_workbench": 5.0}', SPEC, board.aliases)
    assert p.logits[SPEC.target_index["workbench"]] == 2.0
    assert p.unknown_keys == ["w_workbench"]
    with pytest.raises(ValueError, match="share the weight key"):
        board.set_alias("iron", "furnace")
    with pytest.raises(ValueError, match="unknown target"):
        board.set_alias("castle", "Keep")


# ---- scripted backend --------------------------------------------------------------------------


def test_scripted_hierarchy_follows_the_dag():
    logits, reasoning = ScriptedWeights(SPEC).scripted_logits()
    by = dict(zip(NAMES, logits, strict=True))
    assert by["wood"] == by["stone"] > by["workbench"] > by["iron"] > by["enemy"] > by["gold"]
    assert reasoning
    depth = target_depths(SPEC)
    assert depth.tolist() == [0, 0, 1, 2, 1, 4, 5]
    for t in SPEC.targets:  # what a target's first subtask needs gets a higher logit
        first = min(t.subtasks, key=SPEC.topo_order.index)
        for p in SPEC.prerequisites(first):
            a = SPEC.target_index[SPEC.subtask_by_name[p].target]
            assert logits[a] > logits[t.index], (p, t.name)
    w = softmax_budget(logits)
    assert w[0] > 2 > w[2] > w[3]  # Qwen-like: wood = stone high, workbench next, iron lower


# ---- the async bridge --------------------------------------------------------------------------


class Flaky:
    def __init__(self, failures, reply='{"w_wood": 1}'):
        self.failures, self.reply, self.calls = failures, reply, 0

    def __call__(self, prompt):
        self.calls += 1
        if self.calls <= self.failures:
            raise TimeoutError("backend timed out")
        return self.reply


def llm_backend(ask, **settings):
    """The LLM backend (its cache, breaker and records) over a scripted chat client that
    answers each situation report with ``ask(prompt)`` (which may raise)."""
    client = ScriptedClient(lambda messages: ask(messages[-1]["content"]))
    return LLMBackend(SPEC, client, LLMSettings(breaker_failures=100, **settings))


def test_bridge_retries_with_exponential_backoff():
    sleeps = []
    with WeightBridge(llm_backend(Flaky(2)), sleep=sleeps.append) as bridge:
        bridge.submit("prompt")
        assert bridge.wait_idle(5)
        replies = bridge.take_pending()
    assert [r.text for r in replies] == ['{"w_wood": 1}']
    assert replies[0].attempts == 3 and sleeps == [1.0, 2.0]
    assert bridge.counters["failures"] == 0 and bridge.counters["retries"] == 2


def test_bridge_counts_a_failure_after_the_retries():
    sleeps = []
    with WeightBridge(llm_backend(Flaky(99)), sleep=sleeps.append) as bridge:
        bridge.submit("prompt")
        assert bridge.wait_idle(5)
        (reply,) = bridge.take_pending()
    assert not reply.ok and "TimeoutError" in reply.error
    assert sleeps == [1.0, 2.0, 4.0] and bridge.counters["failures"] == 1
    assert bridge.counters["calls"] == 4


def test_bridge_submit_returns_immediately_and_the_backend_caches():
    gate = threading.Event()

    def slow(prompt):
        gate.wait(5)
        return f'{{"w_wood": {len(prompt)}}}'

    backend = llm_backend(slow)
    with WeightBridge(backend) as bridge:
        bridge.submit("abc")
        assert bridge.take_pending() == [] and bridge.in_flight == 1  # still thinking
        gate.set()
        assert bridge.wait_idle(5)
        assert [r.cached for r in bridge.take_pending()] == [False]
        bridge.submit("abc")
        bridge.submit("abcd")
        assert bridge.wait_idle(5)
        replies = bridge.take_pending()
    assert [r.cached for r in replies] == [True, False]  # "abc" again: from the cache
    assert [r.text for r in replies] == ['{"w_wood": 3}', '{"w_wood": 4}']
    assert len(backend.client.calls) == 2 and bridge.counters["cache_hits"] == 1
    assert [r.cache_hit for r in backend.drain_records()] == [False, True, False]


def test_bridge_cache_hit_skips_the_backend_and_a_bad_reply_is_forgotten():
    backend = llm_backend(Flaky(0))
    bridge = WeightBridge(backend, threaded=False)
    bridge.submit("same")
    bridge.submit("same")
    a, b = bridge.take_pending()
    assert a.text == b.text and (a.cached, b.cached) == (False, True)
    assert len(backend.client.calls) == 1 and bridge.counters["cache_hits"] == 1
    bridge.invalidate("same")
    bridge.submit("same")
    assert len(backend.client.calls) == 2


def test_the_weights_cache_is_bounded_and_an_open_breaker_fails_fast():
    backend = llm_backend(Flaky(0), cache_size=2)
    for prompt in ("a", "b", "c"):
        backend.ask_weights(prompt)
    assert len(backend.cache.data) == 2  # the LRU bound of the one prompt cache
    dead = LLMBackend(SPEC, ScriptedClient([TimeoutError("down")]), LLMSettings(breaker_failures=2))
    for _ in range(2):
        with pytest.raises(Exception, match="TimeoutError"):
            dead.ask_weights("report")
    with pytest.raises(Exception, match="circuit breaker is open"):
        dead.ask_weights("report")
    assert len(dead.client.calls) == 2  # the third never reached the server


# ---- the board end to end ----------------------------------------------------------------------


def run_until_fire(board, completion=None, start=0, limit=200):
    """Feed calm statistics on a plateau, then a variance spike; return the firing update."""
    completion = completion or flat(0.5)
    for u in range(start, start + limit):
        out = board.on_update(u, completion, [0.1, 0.1], [calm(u)] * 2, -0.5)
        assert out["trigger"] is None
    u = start + limit
    out = board.on_update(u, completion, [0.1, 0.1], [5.0, 5.0], -0.5)
    assert out["trigger"] is not None
    return u, out


def test_board_end_to_end_with_the_scripted_backend():
    board = MixingBoard(SPEC, MixingConfig(ema_mode="per_reply"), backend=ScriptedWeights(SPEC))
    assert board.backend_name == "scripted"
    before = board.weights.copy()
    assert before.sum() == pytest.approx(7.0)
    u, out = run_until_fire(board, limit=30)
    assert out["intervention"] is None and out["weights"] == before.tolist()  # not before
    assert board.counters["triggers"] == 1 and board.counters["queries"] == 1
    assert "## 1." in board.last_prompt
    json.dumps(out)  # plain Python, fit for logs
    out = board.on_update(u + 1, flat(0.5), [0.1, 0.1], [1.0, 1.0], -0.5)
    json.dumps(out)
    it = out["intervention"]
    assert it is not None and it["intervention_id"] == 1 and board.counters["interventions"] == 1
    assert "plateau" in it["trigger"] and it["reasoning"]
    w = np.array(out["weights"])
    assert not np.allclose(w, before) and w.sum() == pytest.approx(7.0)
    soft = softmax_budget(ScriptedWeights(SPEC).logits)
    assert w == pytest.approx(0.2 * soft + 0.8 * before)  # the EMA step
    vec = out["weight_vector"]
    assert vec["subtasks"] == NAMES and vec["budget_k"] == 7.0 and not vec["rolled_back"]
    assert vec["trigger"] == "plateau" and vec["intervention_id"] == 1
    assert vec["ema_weights"] == out["weights"]
    assert 0.0 < out["lambda"] <= 1.0
    # per_reply: no new reply, the weights stay (for good: 20% of the way, as before 2026-12-18)
    for k in range(2, 30):
        out = board.on_update(u + k, flat(0.5), [0.1, 0.1], [1.0, 1.0], -0.5)
        assert out["intervention"] is None and out["weights"] == w.tolist()


def test_ema_per_update_carries_one_reply_to_its_target_in_about_five_updates():
    # 5.5.1: "each new directive from the Commander takes roughly 5 updates to fully
    # propagate into the environment": eq. 21 every update toward the latest reply's vector
    assert MixingConfig().ema_mode == "per_update"  # the default (docs/decisions.md)
    board = MixingBoard(SPEC, backend=ScriptedWeights(SPEC))
    before = board.weights.copy()
    soft = softmax_budget(clip_logits(ScriptedWeights(SPEC).logits))
    u, _ = run_until_fire(board, limit=30)
    gaps = []
    for k in range(1, 21):
        out = board.on_update(u + k, flat(0.5), [0.1, 0.1], [1.0, 1.0], -0.5)
        assert (out["intervention"] is not None) == (k == 1)  # one reply only
        assert out["trigger"] is None  # the cooldown keeps it the only one
        w = np.array(out["weights"])
        assert w.sum() == pytest.approx(7.0)
        assert w == pytest.approx(soft + 0.8**k * (before - soft))  # eq. 21, k updates on
        gaps.append(float(np.abs(w - soft).max() / np.abs(before - soft).max()))
    assert gaps[0] == pytest.approx(0.8)  # the reply's own update: the per-reply step
    assert all(b < a for a, b in itertools.pairwise(gaps))
    assert gaps[4] == pytest.approx(0.8**5) and gaps[4] < 0.35  # ~5 updates: 2/3 of the way
    assert gaps[19] < 0.012  # and then it is there
    assert board.counters["interventions"] == 1


def test_ema_mode_is_validated_and_named_in_the_error():
    with pytest.raises(ValueError, match="ema_mode"):
        MixingConfig(ema_mode="per_step")
    from dagcraft.config import ConfigError, config_from_text

    with pytest.raises(ConfigError, match=r"<string>:3: mixing\.ema_mode: .*per_update.*per_reply"):
        config_from_text("mode: mixing\nmixing:\n  ema_mode: always\n")
    with pytest.raises(ConfigError, match=r"<string>:2: ppo\.kl_guard: .*minibatch.*epoch_mean"):
        config_from_text("ppo:\n  kl_guard: epoch\n")
    with pytest.raises(ConfigError, match=r"<string>:2: ppo\.kl_estimator: .*k3.*k1"):
        config_from_text("ppo:\n  kl_estimator: k2\n")
    cfg = config_from_text("mixing:\n  ema_mode: per_reply\nppo:\n  kl_guard: epoch_mean\n"
                           "  kl_estimator: k1\n")  # fmt: skip
    assert (cfg.mixing.ema_mode, cfg.ppo.kl_guard, cfg.ppo.kl_estimator) == (
        "per_reply", "epoch_mean", "k1")  # fmt: skip


def test_board_leaves_a_mastered_run_alone():
    # the collapse of mixing_shift_furnace: two scripted interventions at 100% completion moved
    # the EMA weights to wood = stone 1.51, bridge 0.96, so 2 * w_stone > 3 * w_bridge and agent
    # 1's goal after the wood flipped from the (cooperative) bridge to stone: a new goal order
    # for a policy converged on the old one, with lambda_t ~0.2 left to guide it
    from dagcraft.services.sim.planner import GoalPlanner

    soft = softmax_budget(ScriptedWeights(SPEC).logits)
    w = np.full(N, 1.0)
    planner, wood = GoalPlanner(SPEC), SPEC.bits(["wood"])
    assert [NAMES[g] for g in planner.set_weights(w)[wood]] == ["bridge", "bridge"]
    for _ in range(2):
        w = ema(soft, w, 0.2)
    assert [NAMES[g] for g in planner.set_weights(w)[wood]] == ["bridge", "stone"]
    # the board, fed a mastered run and TD-variance spikes, asks nothing and keeps its weights
    board = MixingBoard(SPEC, backend=ScriptedWeights(SPEC))
    before = board.weights.copy()
    for u in range(200):
        var = 5.0 if u % 30 == 29 else calm(u)
        out = board.on_update(u, flat(1.0), [0.1, 0.1], [var, var], 41.0)
        assert out["trigger"] is None and out["intervention"] is None
    assert np.array_equal(board.weights, before) and board.counters["queries"] == 0


def test_board_without_ema_applies_the_softmax_exactly():
    board = MixingBoard(SPEC, MixingConfig(ema=False), backend=ScriptedWeights(SPEC))
    u, _ = run_until_fire(board, limit=30)
    out = board.on_update(u + 1, flat(0.5), 0.1, 1.0, -0.5)
    soft = softmax_budget(clip_logits(ScriptedWeights(SPEC).logits))
    assert np.array_equal(np.array(out["weights"]), soft)
    assert out["intervention"]["softmax_weights"] == soft.tolist()


def test_board_guardrails_apply_to_the_reply():
    board = MixingBoard(SPEC, MixingConfig(ema=False), backend=ScriptedWeights(SPEC))
    completion = {**flat(0.0), "wood": 0.5, "stone": 0.5}  # pickaxe not reached: iron locked
    u, _ = run_until_fire(board, completion, limit=30)
    out = board.on_update(u + 1, completion, 0.1, 1.0, -0.5)
    w = dict(zip(NAMES, out["weights"], strict=True))
    assert w["iron"] == w["enemy"] == w["gold"] == 0.0
    assert w["wood"] > 0 and w["workbench"] > 0 and w["bridge"] > 0
    assert sum(w.values()) == pytest.approx(7.0)


def test_board_alias_semantic_shift_with_the_scripted_backend():
    board = MixingBoard(SPEC, MixingConfig(ema=False), backend=ScriptedWeights(SPEC))
    board.set_alias("workbench", "Furnace")
    u, _ = run_until_fire(board, limit=30)
    assert "w_furnace" in board.last_prompt and "Workbench" not in board.last_prompt
    out = board.on_update(u + 1, flat(0.5), 0.1, 1.0, -0.5)
    assert out["intervention"]["missing"] == [] and out["intervention"]["unknown_keys"] == []
    assert np.array(out["weights"]) == pytest.approx(softmax_budget(ScriptedWeights(SPEC).logits))


def test_a_shift_with_query_asks_once_at_the_rename_even_with_the_trigger_shut():
    prompts_seen = []

    def llm(prompt):
        prompts_seen.append(prompt)
        return json.dumps(REPLY)

    for query in (False, True):
        prompts_seen.clear()
        board = MixingBoard(SPEC, MixingConfig(ema=False), backend=llm_backend(llm), threaded=False)
        board.schedule_shift(3, {"workbench": "Furnace"}, query=query)
        outs = [board.on_update(u, flat(1.0), 0.1, 1.0, 1.0) for u in range(6)]  # mastered
        assert all(o["trigger"] is None for o in outs)  # the trigger never opens
        if not query:
            assert prompts_seen == [] and board.counters["queries"] == 0
            continue
        assert len(prompts_seen) == 1 and board.counters["shift_queries"] == 1
        assert "Periodic check (no trigger)." in prompts_seen[0]
        assert "w_furnace" in prompts_seen[0] and "w_workbench" not in prompts_seen[0]
        applied = [o["intervention"] for o in outs if o["intervention"]]
        assert [i["update"] for i in applied] == [4]  # answered at the next boundary
        assert applied[0]["trigger"] == "semantic shift"


def test_board_counts_unknown_keys_parse_failures_and_backend_failures():
    replies = iter(['{"w_wood": 3, "w_workbench": 1}', "sorry, no idea"])
    board = MixingBoard(SPEC, backend=llm_backend(lambda p: next(replies)), threaded=False)
    board.set_alias("workbench", "Furnace")
    u, _ = run_until_fire(board, limit=30)
    out = board.on_update(u + 1, flat(0.5), 0.1, 1.0, -0.5)
    assert out["intervention"]["unknown_keys"] == ["w_workbench"]
    assert board.counters["unknown_keys"] == 1
    u, _ = run_until_fire(board, start=u + 2, limit=30)
    w, target = board.weights.copy(), board.target.copy()
    out = board.on_update(u + 1, flat(0.5), 0.1, 1.0, -0.5)
    assert out["parse_error"] and board.counters["parse_failures"] == 1
    # nothing of the bad reply: one more per-update step toward the last good reply's vector
    assert board.weights.tolist() == ema(target, w, 0.2).tolist()
    assert board.target.tolist() == target.tolist()

    sleeps = []
    board = MixingBoard(SPEC, backend=llm_backend(Flaky(99)), sleep=sleeps.append, threaded=False)
    w = board.weights.copy()
    u, _ = run_until_fire(board, limit=30)
    out = board.on_update(u + 1, flat(0.5), 0.1, 1.0, -0.5)
    assert board.counters["backend_failures"] == 1 and out["intervention"] is None
    assert board.weights.tolist() == w.tolist() and sleeps == [1.0, 2.0, 4.0]
    records = board.backend.drain_records()  # every attempt is in the query records
    assert len(records) == 4 and all("TimeoutError" in r.error for r in records)


def test_board_with_a_threaded_backend():
    gate = threading.Event()

    def llm(prompt):
        gate.wait(5)
        return "```json\n" + json.dumps(REPLY) + "\n```"

    with MixingBoard(SPEC, MixingConfig(ema=False), backend=llm_backend(llm)) as board:
        u, _ = run_until_fire(board, limit=30)
        out = board.on_update(u + 1, flat(0.5), 0.1, 1.0, -0.5)
        assert out["intervention"] is None  # the LLM is still thinking: training goes on
        gate.set()
        assert board.bridge.wait_idle(5)
        out = board.on_update(u + 2, flat(0.5), 0.1, 1.0, -0.5)
        assert out["intervention"]["raw_logits"] == [2.0, 1.5, 1.0, 0.5, 0.0, -1.0, -2.0]
        assert sum(out["weights"]) == pytest.approx(7.0)


def test_board_rollback_restores_the_previous_weights():
    board = MixingBoard(SPEC, MixingConfig(rollback=True), backend=ScriptedWeights(SPEC))
    before = board.weights.copy()
    u, _ = run_until_fire(board, limit=30)
    out = board.on_update(u + 1, flat(0.5), 0.1, 1.0, -0.5)
    assert out["intervention"] is not None and not np.allclose(board.weights, before)
    for k in range(24):
        out = board.on_update(u + 2 + k, flat(0.5), 0.1, 1.0, -0.8)  # 60% worse
        assert not out["rolled_back"]
    out = board.on_update(u + 26, flat(0.5), 0.1, 1.0, -0.8)
    assert out["rolled_back"] and board.counters["rollbacks"] == 1
    assert out["weights"] == before.tolist()
    assert out["weight_vector"]["rolled_back"] and out["weight_vector"]["intervention_id"] == 1
    assert board.memory[-1].rolled_back


def test_board_without_rollback_keeps_bad_weights():
    board = MixingBoard(SPEC, MixingConfig(ema_mode="per_reply"), backend=ScriptedWeights(SPEC))
    u, _ = run_until_fire(board, limit=30)
    board.on_update(u + 1, flat(0.5), 0.1, 1.0, -0.5)
    w = board.weights.copy()
    for k in range(40):
        out = board.on_update(u + 2 + k, flat(0.5), 0.1, 1.0, -5.0)
        assert not out["rolled_back"]
    assert board.weights.tolist() == w.tolist() and board.counters["rollbacks"] == 0


def test_board_memory_shows_in_the_next_report_and_lambda_decays():
    board = MixingBoard(SPEC, backend=ScriptedWeights(SPEC))
    u, _ = run_until_fire(board, limit=30)
    board.on_update(u + 1, flat(0.5), 0.1, 1.0, -0.5)
    u, _ = run_until_fire(board, start=u + 2, limit=30)
    assert "#1 at update" in board.last_prompt and "TD-error variance" in board.last_prompt
    lam = [board.on_update(u + 1 + k, flat(0.5), 0.1, 1.0, -0.5)["lambda"] for k in range(3)]
    assert lam[0] < 1.0 and lam[0] > lam[1] > lam[2]  # bridge at 50% started the decay


def test_board_rejects_a_missing_lambda_subtask():
    with pytest.raises(ValueError, match="lambda_trigger_subtask"):
        MixingBoard(SPEC, MixingConfig(lambda_trigger_subtask="castle"))
    with pytest.raises(ValueError, match="does not answer weight queries"):
        MixingBoard(SPEC, backend=OracleBackend(SPEC))


# ---- checkpoints -------------------------------------------------------------------------------


def stats_stream(start, n):
    """Statistics that keep the (eager) trigger firing and the rollback busy: a plateau, TD
    variance spikes every third update, a reward that drops after each spike."""
    for u in range(start, start + n):
        spike = u % 3 == 0
        yield u, flat(0.5), [0.1, 0.1], [5.0 + u if spike else calm(u)] * 2, -0.5 - 0.3 * spike


@pytest.mark.parametrize("mode", ["per_update", "per_reply"])
def test_board_state_dict_resumes_mid_run(mode):
    import pickle

    cfg = MixingConfig(ema_mode=mode, rollback=True, rollback_window=3, rollback_drop=0.0,
                       cooldown=2, min_history=2, plateau_window=2, lambda_trigger_rate=0.4,
                       lambda_decay_updates=10)  # fmt: skip
    a = MixingBoard(SPEC, cfg, backend=ScriptedWeights(SPEC))
    u, _ = run_until_fire(a, limit=30)  # a reply is pending: it applies at the next update
    assert a.bridge.state_dict()["pending"]
    states = {}
    outs_a = []
    for k, args in enumerate(stats_stream(u + 1, 40)):
        if k in (0, 7, 20):  # pending reply; mid-EMA and armed; later
            states[k] = pickle.loads(pickle.dumps(a.state_dict()))  # as a checkpoint would
        outs_a.append(a.on_update(*args))
    assert a.counters["interventions"] >= 3 and a.counters["rollbacks"] >= 1
    for k, state in states.items():
        b = MixingBoard(SPEC, cfg, backend=ScriptedWeights(SPEC))
        b.load_state_dict(state)
        outs_b = [b.on_update(*args) for args in list(stats_stream(u + 1, 40))[k:]]
        assert outs_b == outs_a[k:], k
        assert b.weights.tolist() == a.weights.tolist() and b.counters == a.counters
    # the control: a fresh board fed the same statistics goes elsewhere
    fresh = MixingBoard(SPEC, cfg, backend=ScriptedWeights(SPEC))
    assert [fresh.on_update(*args) for args in stats_stream(u + 1, 40)] != outs_a
    with pytest.raises(ValueError, match="weights for"):
        MixingBoard(SPEC, cfg).load_state_dict({**states[0], "weights": [1.0, 2.0]})


def test_a_threaded_bridge_asks_again_what_was_in_flight_at_the_checkpoint():
    gate = threading.Event()

    def slow(prompt):
        gate.wait(5)
        return '{"w_wood": 2}'

    with WeightBridge(llm_backend(slow)) as bridge:
        bridge.submit("report 1", tag="t1")
        state = bridge.state_dict()
        assert state["inflight"] == [("report 1", "t1")] and state["pending"] == []
        gate.set()
        assert bridge.wait_idle(5)
    with WeightBridge(llm_backend(lambda p: '{"w_wood": 3}')) as resumed:
        resumed.load_state_dict(state)
        assert resumed.wait_idle(5)
        (reply,) = resumed.take_pending()
        assert (reply.prompt, reply.tag, reply.text) == ("report 1", "t1", '{"w_wood": 3}')
        assert resumed.counters["submitted"] == 1  # asked again, not counted twice


def test_backend_state_keeps_the_prompt_cache_and_counters():
    backend = llm_backend(lambda p: '{"w_wood": 1}')
    for prompt in ("a", "b", "a"):
        backend.ask_weights(prompt)
    state = backend.state_dict()
    assert len(state["cache"]) == 2 and state["counters"]["cache_hits"] == 1
    calls = []
    resumed = llm_backend(lambda p: calls.append(p) or '{"w_wood": 9}')
    resumed.load_state_dict(state)
    assert resumed.ask_weights("b") == ('{"w_wood": 1}', True) and calls == []  # a cache hit
    assert resumed.counters["cache_hits"] == 2
    assert list(resumed.cache.data) == [k for k, _ in state["cache"]][::-1]  # LRU order kept
    scripted = ScriptedWeights(SPEC)
    scripted.ask_weights("x")
    other = ScriptedWeights(SPEC)
    other.load_state_dict(scripted.state_dict())
    assert other.calls == 1
