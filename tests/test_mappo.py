"""The MAPPO learner on small collected rollouts: one update, the target-KL guard, paused
transitions, and the observations the learner rebuilds from the global state."""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import shutil

import numpy as np
import pytest
import torch

from dagcraft.config import HRLConfig, PPOConfig, TrainConfig
from dagcraft.layout import N_ACTIONS, obs_from_state
from dagcraft.rollout import Rollout
from dagcraft.services.commander.core import Commander, OracleBackend
from dagcraft.services.learner.mappo import MAPPOLearner, minibatch_size
from dagcraft.services.sim.core import CraftSim
from dagcraft.services.sim.worker import SimWorker
from dagcraft.world import load_world

SPEC = load_world()
COMMANDER = Commander(SPEC, OracleBackend(SPEC))
N_ENVS, N_STEPS = 8, 24


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def small_cfg(**ppo) -> TrainConfig:
    ppo = {"num_epochs": 2, "torch_threads": 1, **ppo}
    return TrainConfig(
        num_envs=N_ENVS,
        num_steps=N_STEPS,
        ppo=PPOConfig(**ppo),
        hrl=HRLConfig(stale_steps=6, cooldown=3),
    )


def oracle_answer(req):
    ans = COMMANDER.answer(req.env_ids, req.request_ids, req.bits, req.options, req.triggers)
    return ans.env_ids, ans.request_ids, ans.options


def collect(
    learner: MAPPOLearner, cfg: TrainConfig, seed: int = 0, answered: bool = True
) -> Rollout:
    """A rollout acted by the learner's own actor (so the behaviour log-probs are its own);
    ``answered=False``: no commander, so envs that query stay paused."""
    worker = SimWorker(SPEC, cfg, actor=learner.actor, seed=seed)
    if answered:
        worker.answer = oracle_answer
    return worker.collect()


def copy_rollout(ro: Rollout) -> Rollout:
    return dataclasses.replace(
        ro, **{f.name: getattr(ro, f.name).copy() for f in dataclasses.fields(ro) if
               isinstance(getattr(ro, f.name), np.ndarray)}
    )  # fmt: skip


def weights(learner: MAPPOLearner) -> dict[str, torch.Tensor]:
    out = {f"actor.{k}": v.clone() for k, v in learner.actor.state_dict().items()}
    out.update({f"critic.{k}": v.clone() for k, v in learner.critic.state_dict().items()})
    return out


def test_one_update_is_finite_and_bumps_the_policy_version():
    cfg = small_cfg()
    learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    before = weights(learner)
    ro = collect(learner, cfg)
    assert ro.actions.shape == (N_STEPS, N_ENVS, SPEC.n_agents)
    stats = learner.update(ro)
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl_mean", "approx_kl_max"):
        assert math.isfinite(stats[key]), (key, stats[key])
    assert 0.0 < stats["entropy"] <= math.log(N_ACTIONS) + 1e-6
    assert stats["policy_version"] == 1 == learner.version
    assert stats["update"] == 1
    assert stats["samples"] == ro.real_steps() == N_STEPS * N_ENVS  # answered at once
    assert len(stats["td_error_mean"]) == SPEC.n_agents
    after = weights(learner)
    assert any(not torch.equal(before[k], after[k]) for k in before)  # it learned something
    assert all(torch.isfinite(v).all() for v in after.values())

    stats2 = learner.update(collect(learner, cfg, seed=1))
    assert stats2["policy_version"] == 2 and stats2["update"] == 2


def test_target_kl_guard_stops_after_the_first_epoch():
    cfg = small_cfg(target_kl=1e-9, num_epochs=4, lr=1e-2, kl_guard="epoch_mean")
    learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    stats = learner.update(collect(learner, cfg))
    assert stats["early_stop"] is True
    assert stats["epochs_run"] == 1
    assert stats["kl_early_stops_total"] == 1
    assert stats["approx_kl_max"] > 1e-9
    stats = learner.update(collect(learner, cfg, seed=1))
    assert stats["kl_early_stops_total"] == 2 == learner.kl_early_stops


class StepCounter:
    """Counts the optimizer steps an update takes (one per applied minibatch): the learner's
    clip + Adam step (written out for the for-loop Adam, torch's otherwise)."""

    def __init__(self, learner: MAPPOLearner):
        self.n, step = 0, learner._clip_and_step

        def counted(*args, **kwargs):
            self.n += 1
            return step(*args, **kwargs)

        learner._clip_and_step = counted


def scripted_kl(monkeypatch, values):
    """The guard reads ``values`` (then 0) as the minibatches' approx-KL, in order."""
    it = iter(values)
    monkeypatch.setattr(MAPPOLearner, "_approx_kl", staticmethod(lambda *_: next(it, 0.0)))


@pytest.mark.parametrize(
    ("guard", "kls", "steps", "epochs", "stop"),
    [
        # Listing 5: the third minibatch's estimate is over 0.015, so its step is not taken
        ("minibatch", [0.001, 0.002, 0.5], 2, 1, True),
        # the epoch mean (0.126 over 4 minibatches) is over too, but only after the epoch
        ("epoch_mean", [0.001, 0.002, 0.5], 4, 1, True),
        # a spike the epoch mean hides (0.0108 < 0.015): epoch_mean runs every epoch
        ("minibatch", [0.001, 0.001, 0.04, 0.001], 2, 1, True),
        ("epoch_mean", [0.001, 0.001, 0.04, 0.001], 16, 4, False),
        # a spike in the second epoch: the minibatch guard stops there, mid-epoch
        ("minibatch", [0.001] * 5 + [0.02], 5, 2, True),
    ],
)  # fmt: skip
def test_kl_guard_modes(monkeypatch, guard, kls, steps, epochs, stop):
    cfg = small_cfg(target_kl=0.015, num_epochs=4, num_minibatches=4, kl_guard=guard)
    learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    ro = collect(learner, cfg)
    assert minibatch_size(ro.real_steps(), 4) * 4 == ro.real_steps()  # 4 minibatches an epoch
    scripted_kl(monkeypatch, kls)
    counter = StepCounter(learner)
    stats = learner.update(ro)
    assert (counter.n, stats["epochs_run"], stats["early_stop"]) == (steps, epochs, stop)
    assert stats["kl_early_stops_total"] == learner.kl_early_stops == int(stop)
    assert stats["approx_kl_max"] == max(kls)  # the stopping minibatch's estimate is counted


def test_minibatch_kl_guard_stops_mid_epoch_on_a_real_update():
    # one big Adam step moves the policy: the next minibatch's k3 estimate is far over 1e-6
    # (the first one's is ~0: the rollout was acted by the same fp32 actor)
    cfg = small_cfg(target_kl=1e-6, num_epochs=4, lr=1e-2, bf16="off", kl_guard="minibatch")
    learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    ro = collect(learner, cfg)
    counter = StepCounter(learner)
    stats = learner.update(ro)
    assert stats["early_stop"] and stats["epochs_run"] == 1
    assert counter.n == 1 and stats["approx_kl_max"] > 1e-6
    assert learner.kl_early_stops == 1


def test_kl_guard_is_validated():
    with pytest.raises(ValueError, match=r"ppo\.kl_guard"):
        MAPPOLearner(SPEC, PPOConfig(kl_guard="epoch"))
    assert PPOConfig().kl_guard == "minibatch"  # Listing 5 (docs/decisions.md)


def test_kl_estimators_are_listing_5s_k1_and_cleanrls_k3():
    logratio = torch.tensor([[0.2, -0.1], [-0.3, 0.05]])
    ratio = logratio.exp()
    k1 = MAPPOLearner._approx_kl(ratio, logratio, estimator="k1")
    k3 = MAPPOLearner._approx_kl(ratio, logratio, estimator="k3")
    assert k1 == pytest.approx(float((-logratio).mean()))  # Listing 5: (-logratio).mean()
    assert k3 == pytest.approx(float(((ratio - 1) - logratio).mean()))
    assert k3 >= 0 and k1 != pytest.approx(k3)
    # k1 of a minibatch can be negative (k3 never is): the two guards can stop differently
    assert MAPPOLearner._approx_kl(torch.tensor([1.2]), torch.tensor([0.18]), estimator="k1") < 0
    # paused rows weigh 0 in both
    w = torch.tensor([1.0, 0.0])
    assert MAPPOLearner._approx_kl(ratio, logratio, w, w.sum(), "k1") == pytest.approx(-0.05)


def test_the_guard_reads_the_configured_estimator_on_a_real_update():
    """The same update under k1 and k3: each reports its own estimator's minibatch values."""
    out = {}
    for est in ("k1", "k3"):
        cfg = small_cfg(target_kl=None, num_epochs=2, lr=1e-2, bf16="off", kl_estimator=est)
        learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
        out[est] = learner.update(collect(learner, cfg))
    assert out["k3"]["approx_kl_mean"] > 0
    assert out["k1"]["approx_kl_mean"] != pytest.approx(out["k3"]["approx_kl_mean"], rel=1e-3)
    with pytest.raises(ValueError, match=r"ppo\.kl_estimator"):
        MAPPOLearner(SPEC, PPOConfig(kl_estimator="k2"))
    assert PPOConfig().kl_estimator == "k3"  # the documented choice (docs/decisions.md)


def test_no_target_kl_runs_every_epoch():
    cfg = small_cfg(target_kl=None, num_epochs=4, lr=1e-2)
    learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    stats = learner.update(collect(learner, cfg))
    assert stats["early_stop"] is False
    assert stats["epochs_run"] == 4
    assert stats["kl_early_stops_total"] == 0
    assert stats["approx_kl_max"] > 1e-9  # the guard would have fired


def test_paused_transitions_are_excluded():
    """Two rollouts that differ only in their masked steps train identically."""
    cfg = small_cfg()
    rng = np.random.default_rng(0)
    learner_a = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    learner_b = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    ro = collect(learner_a, cfg)
    masks = rng.random(ro.masks.shape) > 0.3
    masks[:, 0] = True
    ro.masks = masks
    ro_b = copy_rollout(ro)
    off = ~masks
    n_off = int(off.sum())
    assert n_off > 0
    # garbage in every field of the paused transitions
    ro_b.actions[off] = rng.integers(0, N_ACTIONS, (n_off, SPEC.n_agents))
    ro_b.logp[off] = rng.normal(size=(n_off, SPEC.n_agents)) * 10
    ro_b.rewards[off] = rng.normal(size=(n_off, SPEC.n_agents)) * 1e3
    ro_b.state[:-1][off] = rng.normal(size=(n_off, SPEC.state_dim)) * 1e3
    ro_b.options[:-1][off] = rng.integers(0, len(SPEC.options), (n_off, SPEC.n_agents))

    stats_a = learner_a.update(ro)
    stats_b = learner_b.update(ro_b)
    assert stats_a["samples"] == stats_b["samples"] == int(masks.sum()) < masks.size
    wa, wb = weights(learner_a), weights(learner_b)
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl_max", "clipfrac"):
        assert stats_a[key] == stats_b[key], key


def test_envs_paused_while_awaiting_the_commander_are_not_samples():
    """Without a commander, envs that query stay paused: only their real steps are trained on."""
    cfg = small_cfg()
    learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    ro = collect(learner, cfg, answered=False)
    real = ro.real_steps()
    assert 0 < real < N_STEPS * N_ENVS  # stale_steps=6 < N_STEPS: every env pauses
    assert not ro.masks[-1].any()
    # a paused step earns nothing and ends nothing
    assert (ro.rewards[~ro.masks] == 0).all() and not ro.dones[~ro.masks].any()
    stats = learner.update(ro)
    assert stats["samples"] == real
    assert math.isfinite(stats["policy_loss"])


def test_the_minibatch_shape_does_not_follow_the_paused_count(monkeypatch) -> None:
    """Rollouts with 0, a few and most transitions paused are trained in minibatches of one
    shape (the rollout's T x N / 4), and every update still counts only the real samples."""
    cfg = small_cfg(num_minibatches=4)
    learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    ro = collect(learner, cfg)
    shapes: set[tuple[int, ...]] = set()
    forward = learner.critic.forward
    monkeypatch.setattr(
        learner.critic, "forward", lambda x: shapes.add(tuple(x.shape)) or forward(x)
    )
    rng = np.random.default_rng(0)
    for paused_share in (0.0, 0.1, 0.7):
        ro.masks = rng.random(ro.masks.shape) >= paused_share
        stats = learner.update(ro)
        assert stats["samples"] == int(ro.masks.sum())
    width = SPEC.state_dim + SPEC.n_agents * len(SPEC.options)  # [s || one-hot options]
    whole = (N_STEPS + 1, N_ENVS, width)  # the values of the whole rollout, before the epochs
    assert shapes - {whole} == {(N_STEPS * N_ENVS // 4, width)}


def test_minibatch_size_is_cleanrls() -> None:
    assert minibatch_size(16_384, 4) == 4096
    assert minibatch_size(100, 4) == 25
    assert minibatch_size(3, 4) == 1


def test_a_minibatch_with_no_real_transition_takes_no_step() -> None:
    cfg = small_cfg(num_minibatches=4, num_epochs=1)
    learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    ro = collect(learner, cfg)
    ro.masks[:] = False
    before = weights(learner)
    stats = learner.update(ro)
    assert stats["samples"] == 0
    for k, v in weights(learner).items():
        assert torch.equal(v, before[k]), k


def test_masking_changes_the_sample_count():
    cfg = small_cfg()
    learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    ro = collect(learner, cfg)
    ro.masks[: N_STEPS // 2, : N_ENVS // 2] = False
    stats = learner.update(ro)
    assert stats["samples"] == N_STEPS * N_ENVS - (N_STEPS // 2) * (N_ENVS // 2)


def random_steps(sim: CraftSim, steps: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        sim.step(rng.integers(0, N_ACTIONS, (sim.num_envs, sim.n_agents)))


def test_obs_from_state_rebuilds_the_hrl_observation_exactly():
    sim = CraftSim(SPEC, 16, obs_mode="hrl", seed=0)
    sim.reset(seed=0)
    rng = np.random.default_rng(5)
    random_steps(sim, 40, seed=1)
    # vary everything the observation shows: inventories, options, enemy hp and position
    sim.bits[:] = rng.integers(0, 1 << len(SPEC.items), sim.num_envs)
    sim.options[:] = rng.integers(0, len(SPEC.options), sim.options.shape)
    sim.ehp[:] = rng.integers(1, SPEC.enemy.hp + 1, sim.num_envs)
    sim.ex[:] = rng.integers(32, 60, sim.num_envs)
    sim.build_obs()
    random_steps(sim, 5, seed=2)
    rebuilt = obs_from_state(SPEC, sim.state, sim.options, "hrl")
    assert rebuilt.dtype == np.float32
    assert rebuilt.shape == sim.obs.shape
    np.testing.assert_array_equal(rebuilt, sim.obs)


def test_obs_from_state_rebuilds_the_mixing_observation_exactly():
    sim = CraftSim(SPEC, 16, obs_mode="mixing", seed=3)
    sim.reset(seed=3)
    random_steps(sim, 30, seed=4)
    rng = np.random.default_rng(6)
    sim.goals[:] = rng.integers(-1, len(SPEC.targets), sim.goals.shape)
    assert (sim.goals == -1).any() and (sim.goals >= 0).any()
    sim.build_obs()
    rebuilt = obs_from_state(SPEC, sim.state, sim.goals + 1, "mixing")
    assert rebuilt.shape == sim.obs.shape == (16, SPEC.n_agents, SPEC.obs_dim_mixing)
    np.testing.assert_array_equal(rebuilt, sim.obs)


def test_obs_from_state_over_a_rollouts_leading_axes():
    cfg = small_cfg()
    learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    worker = SimWorker(SPEC, cfg, actor=learner.actor, seed=0)
    ro = worker.collect(num_steps=4)
    out = obs_from_state(SPEC, ro.state, ro.options, "hrl")
    assert out.shape == (5, N_ENVS, SPEC.n_agents, SPEC.obs_dim_hrl)
    np.testing.assert_array_equal(out[-1], worker.sim.obs)  # the bootstrap row is the live obs


def test_obs_from_state_rejects_an_unknown_mode():
    sim = CraftSim(SPEC, 2, seed=0)
    sim.reset(seed=0)
    with pytest.raises(ValueError, match="unknown obs mode"):
        obs_from_state(SPEC, sim.state, sim.options, "pixels")


def test_the_sigmoid_tanh_is_tanh_in_value_and_gradient():
    """dagcraft.nets.Tanh (2 sigmoid(2x) - 1, faster on CPU) against torch.tanh: values and
    gradients over a wide range, in and out of autograd; gradcheck in float64."""
    from dagcraft.nets import Tanh

    x = torch.linspace(-30, 30, 200_001, requires_grad=True)
    y = Tanh()(x)
    y.sum().backward()
    ours = x.grad.clone()
    x.grad = None
    torch.tanh(x).sum().backward()
    assert (y - torch.tanh(x)).abs().max().item() < 5e-7
    assert (ours - x.grad).abs().max().item() < 1e-6
    with torch.no_grad():
        assert (Tanh()(x) - torch.tanh(x)).abs().max().item() < 5e-7
    x64 = torch.randn(6, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(Tanh(), (x64,))


def test_tanh_torch_is_the_same_network_as_tanh():
    """The two tanh implementations give the same actor output (state dicts interchange)."""
    from dagcraft.nets import Actor

    a = Actor(25, 5, 64, "tanh")
    b = Actor(25, 5, 64, "tanh_torch")
    b.load_state_dict(a.state_dict())
    obs = torch.randn(512, 25)
    assert torch.allclose(a(obs), b(obs), atol=1e-5)


def test_compile_without_a_cxx_compiler_is_an_error_naming_the_setting(monkeypatch):
    monkeypatch.setenv("CXX", "no-such-cxx-compiler")
    with pytest.raises(ValueError, match=r"ppo\.compile.*no-such-cxx-compiler"):
        MAPPOLearner(SPEC, PPOConfig(compile=True))


def test_a_copy_of_a_compiled_learner_computes_with_its_own_networks(monkeypatch):
    """A compiled function closes over the learner it was made for: a deepcopy (the benchmark
    profiles a copy of the run's learner) must compile its own, not train the original's."""
    from dagcraft.services.learner import mappo

    made = []

    def fake_compile(fn):  # like torch.compile: a new function closing over the bound method
        made.append(fn.__self__)
        return lambda *args: fn(*args)

    monkeypatch.setattr(mappo, "compiled", fake_compile)
    cfg = small_cfg(bf16="off", compile=True)
    learner = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    ro = collect(learner, cfg)
    twin = copy.deepcopy(learner)
    assert made == [learner, twin]
    before = {k: v.clone() for k, v in learner.actor.state_dict().items()}
    twin.update(ro)
    for k, v in learner.actor.state_dict().items():
        assert torch.equal(v, before[k])  # the original is untouched
    assert all(p.grad is None for p in learner.params)
    assert any(not torch.equal(v, before[k]) for k, v in twin.actor.state_dict().items())


@pytest.mark.slow
@pytest.mark.skipif(
    shutil.which(os.environ.get("CXX", "g++")) is None, reason="TorchInductor needs a C++ compiler"
)
def test_the_compiled_loss_is_the_eager_loss():
    """ppo.compile hands _minibatch_loss to torch.compile (TorchInductor, ~1 min to build
    here): the same losses, ratio and gradients as eager on the same minibatch, fp32."""
    cfg = small_cfg(bf16="off", num_minibatches=2)
    eager = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    comp = MAPPOLearner(SPEC, dataclasses.replace(cfg.ppo, compile=True), seed=0)
    comp.actor.load_state_dict(eager.actor.state_dict())
    comp.critic.load_state_dict(eager.critic.state_dict())
    ro = collect(eager, cfg)
    t_len, n, a = ro.actions.shape
    obs = obs_from_state(SPEC, ro.state[:t_len], ro.options[:t_len], "hrl")
    crit = eager.critic_input(ro.state, ro.options)[:-1].reshape(t_len * n, -1)
    rng = np.random.default_rng(0)
    args = [
        torch.from_numpy(obs.reshape(-1, a, obs.shape[-1])),
        torch.from_numpy(ro.actions.reshape(-1, a).astype(np.int64)),
        torch.from_numpy(ro.logp.reshape(-1, a)),
        torch.from_numpy(rng.normal(size=(t_len * n, a)).astype(np.float32)),
        torch.from_numpy(rng.normal(size=(t_len * n, a)).astype(np.float32)),
        torch.from_numpy(rng.normal(size=(t_len * n, a)).astype(np.float32)),
        torch.from_numpy(crit),
    ]
    for w in (None, torch.from_numpy((rng.random(t_len * n) > 0.3).astype(np.float32))):
        grads = []
        for learner in (eager, comp):
            learner.optimizer.zero_grad(set_to_none=True)
            out = learner._loss_fn(*args, w, None if w is None else w.sum())
            out[0].backward()
            grads.append([p.grad.clone() for p in learner.params])
            if learner is eager:
                ref = [t.detach() for t in out]
            else:
                for x, y in zip(out, ref, strict=True):
                    torch.testing.assert_close(x.detach(), y, rtol=1e-4, atol=1e-5)
        for g_e, g_c in zip(*grads, strict=True):
            torch.testing.assert_close(g_c, g_e, rtol=1e-3, atol=1e-5)
    stats = comp.update(ro)  # a whole update runs on the compiled loss
    assert stats["epochs_run"] >= 1 and math.isfinite(stats["policy_loss"])


def test_the_adam_implementations_make_the_same_update():
    """ppo.adam picks torch's for-loop (the CPU default), foreach or fused Adam (and the clip's
    foreach): after one update from the same start on the same rollout the networks agree
    to float rounding. An unknown name is refused."""
    cfg = small_cfg(bf16="off")
    base = MAPPOLearner(SPEC, cfg.ppo, seed=0)
    ro = collect(base, cfg)
    states = {}
    for impl in ("for_loop", "foreach", "fused"):
        learner = MAPPOLearner(SPEC, dataclasses.replace(cfg.ppo, adam=impl), seed=0)
        learner.update(copy.deepcopy(ro))
        states[impl] = [p.detach().clone() for p in learner.params]
    start = [p.detach() for p in MAPPOLearner(SPEC, cfg.ppo, seed=0).params]
    assert any(not torch.equal(a, b) for a, b in zip(states["for_loop"], start, strict=True))
    for impl in ("foreach", "fused"):
        for a, b in zip(states["for_loop"], states[impl], strict=True):
            assert torch.allclose(a, b, atol=1e-5), impl
    with pytest.raises(ValueError, match=r"ppo\.adam"):
        MAPPOLearner(SPEC, PPOConfig(adam="sgd"))


@pytest.mark.parametrize("act", ["tanh", "tanh_torch", "relu"])
def test_the_rollouts_forward_is_the_actors_bit_for_bit(act):
    """The sim samples actions from ``Actor.act_log_probs`` (the forward without the module
    machinery): exactly the actor's log-probabilities, so a rollout is the same either way."""
    from dagcraft.nets import Actor

    torch.manual_seed(0)
    actor = Actor(25, N_ACTIONS, 64, act)
    obs = torch.randn(256, 2, 25)
    with torch.inference_mode():
        assert torch.equal(actor.act_log_probs(obs), actor(obs))
