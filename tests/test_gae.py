"""Generalized Advantage Estimation: a case worked by hand, the lambda = 1 and lambda = 0 limits,
paused (masked) steps, and shape errors."""

from __future__ import annotations

import numpy as np
import pytest

from dagcraft.services.learner.gae import gae


def reference_returns(rewards, values, dones, gamma):
    """Discounted returns bootstrapped from values[T], cut at every done."""
    t_len = rewards.shape[0]
    g = values[t_len].astype(np.float64)
    out = np.zeros(rewards.shape, np.float64)
    for t in range(t_len - 1, -1, -1):
        g = rewards[t] + gamma * (1.0 - dones[t]) * g
        out[t] = g
    return out


def random_rollout(rng, t_len=7, n=5, done_p=0.25):
    rewards = rng.normal(size=(t_len, n)).astype(np.float32)
    values = rng.normal(size=(t_len + 1, n)).astype(np.float32)
    dones = rng.random((t_len, n)) < done_p
    return rewards, values, dones


def test_hand_computed_case_with_a_done_in_the_middle():
    gamma, lam = 0.9, 0.8
    rewards = np.array([[1.0], [2.0], [3.0]])
    values = np.array([[0.5], [1.0], [1.5], [2.0]])  # row 3: bootstrap value after step 2
    dones = np.array([[False], [True], [False]])  # step 1 ends its episode
    # deltas: d_t = r_t + gamma * (1 - done_t) * V_{t+1} - V_t
    d2 = 3.0 + 0.9 * 2.0 - 1.5  # 3.3
    d1 = 2.0 + 0.0 - 1.0  # 1.0: nothing bootstrapped across the done
    d0 = 1.0 + 0.9 * 1.0 - 0.5  # 1.4
    # advantages: A_t = d_t + gamma * lam * (1 - done_t) * A_{t+1}
    a2 = d2  # 3.3
    a1 = d1  # 1.0: A_2 belongs to the next episode
    a0 = d0 + 0.9 * 0.8 * a1  # 2.12
    adv, ret = gae(rewards, values, dones, gamma, lam)
    np.testing.assert_allclose(adv[:, 0], [2.12, 1.0, 3.3], rtol=1e-6)
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(ret[:, 0], [2.62, 2.0, 4.8], rtol=1e-6)
    assert adv.dtype == np.float32 and ret.dtype == np.float32
    assert adv.shape == (3, 1)


def test_lambda_one_gives_discounted_returns_minus_values():
    rng = np.random.default_rng(0)
    rewards, values, dones = random_rollout(rng)
    assert dones.any()  # the cut at a done is exercised
    adv, ret = gae(rewards, values, dones, 0.97, 1.0)
    expected = reference_returns(rewards, values, dones, 0.97)
    np.testing.assert_allclose(ret, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(adv, expected - values[:-1], rtol=1e-5, atol=1e-5)


def test_lambda_zero_gives_one_step_td_errors():
    rng = np.random.default_rng(1)
    rewards, values, dones = random_rollout(rng)
    gamma = 0.9
    adv, _ = gae(rewards, values, dones, gamma, 0.0)
    td = rewards + gamma * (1.0 - dones) * values[1:] - values[:-1]
    np.testing.assert_allclose(adv, td, rtol=1e-6, atol=1e-6)


def test_done_broadcasts_over_trailing_agent_axis():
    """The learner passes dones (T, N, 1) against rewards (T, N, A)."""
    rng = np.random.default_rng(2)
    rewards = rng.normal(size=(6, 3, 2)).astype(np.float32)
    values = rng.normal(size=(7, 3, 2)).astype(np.float32)
    dones = rng.random((6, 3)) < 0.3
    adv, _ = gae(rewards, values, dones[..., None], 0.99, 0.95)
    for agent in range(2):
        per_agent, _ = gae(rewards[..., agent], values[..., agent], dones, 0.99, 0.95)
        np.testing.assert_allclose(adv[..., agent], per_agent, rtol=1e-6)


@pytest.mark.parametrize("paused", [[0], [3], [6], [2, 3], [1, 4, 5]])
def test_masked_steps_equal_the_rollout_with_them_deleted(paused):
    rng = np.random.default_rng(len(paused) * 10 + paused[0])
    t_len, gamma, lam = 7, 0.95, 0.9
    rewards, values, dones = random_rollout(rng, t_len=t_len, n=1, done_p=0.3)
    masks = np.ones((t_len, 1), bool)
    masks[paused] = False
    dones[paused] = False  # a paused env neither steps nor ends
    dones[[t - 1 for t in paused if t > 0]] = False  # the recursion must link across the pause
    # garbage at the paused steps must not leak into anything
    rewards[paused] = 1e6
    values[paused] = -1e6
    adv, ret = gae(rewards, values, dones, gamma, lam, masks)

    keep = [t for t in range(t_len) if t not in paused]
    adv_del, ret_del = gae(
        rewards[keep], values[[*keep, t_len]], dones[keep], gamma, lam
    )  # the value row of a paused step is the paused state's: deleted with it
    np.testing.assert_allclose(adv[keep], adv_del, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret[keep], ret_del, rtol=1e-5, atol=1e-5)
    assert np.abs(adv[keep]).max() < 1e3
    if paused[0] > 0:  # ignoring the masks would let the garbage in
        unmasked, _ = gae(rewards, values, dones, gamma, lam)
        assert np.abs(unmasked[keep]).max() > 1e3


def test_masks_are_per_env():
    rng = np.random.default_rng(3)
    rewards, values, dones = random_rollout(rng, t_len=6, n=2, done_p=0.0)
    masks = np.ones((6, 2), bool)
    masks[2, 1] = False  # only env 1 is paused at step 2
    adv, _ = gae(rewards, values, dones, 0.9, 0.9, masks)
    plain, _ = gae(rewards[:, :1], values[:, :1], dones[:, :1], 0.9, 0.9)
    np.testing.assert_allclose(adv[:, 0], plain[:, 0], rtol=1e-6)
    keep = [0, 1, 3, 4, 5]
    deleted, _ = gae(rewards[keep, 1], values[[0, 1, 3, 4, 5, 6], 1], dones[keep, 1], 0.9, 0.9)
    np.testing.assert_allclose(adv[keep, 1], deleted, rtol=1e-5, atol=1e-6)


def test_all_true_mask_changes_nothing():
    rng = np.random.default_rng(4)
    rewards, values, dones = random_rollout(rng)
    a1, r1 = gae(rewards, values, dones, 0.99, 0.95)
    a2, r2 = gae(rewards, values, dones, 0.99, 0.95, np.ones_like(dones))
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(r1, r2)


@pytest.mark.parametrize(
    ("values_shape", "dones_shape", "masks_shape"),
    [
        ((4, 2), (4, 2), None),  # values need T + 1 rows
        ((6, 2), (4, 2), None),
        ((5, 3), (4, 2), None),  # trailing shape of values differs from rewards
        ((5, 2), (5, 2), None),  # dones have T + 1 rows
        ((5, 2), (4, 3), None),
        ((5, 2), (4, 2), (3, 2)),  # masks have the wrong length
        ((5, 2), (4, 2), (4, 3)),
    ],
)
def test_shape_errors_raise_value_error(values_shape, dones_shape, masks_shape):
    rewards = np.zeros((4, 2), np.float32)
    values = np.zeros(values_shape, np.float32)
    dones = np.zeros(dones_shape, bool)
    masks = None if masks_shape is None else np.ones(masks_shape, bool)
    with pytest.raises(ValueError):  # noqa: PT011 - any ValueError: numpy's or the module's
        gae(rewards, values, dones, 0.99, 0.95, masks)


def test_values_row_count_error_names_the_expected_rows():
    with pytest.raises(ValueError, match=r"T \+ 1 = 5"):
        gae(np.zeros((4, 2)), np.zeros((4, 2)), np.zeros((4, 2)), 0.99, 0.95)
