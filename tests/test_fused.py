"""The fused update (``ppo.fused``, issue 21): each network's minibatch pass as one fused MLP
(oneDNN matmul + bias + activation per hidden layer, the backward written out), the policy's
softmax across rows, and every parameter a view into one flat buffer for Adam and the clip.
It must be the same update as the unfused learner's, to float rounding."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

from dagcraft.config import HRLConfig, PPOConfig, TrainConfig
from dagcraft.nets import Actor, Critic, fused_available, fused_mlp
from dagcraft.services.commander.core import Commander, OracleBackend
from dagcraft.services.learner.mappo import MAPPOLearner, adam_state_for
from dagcraft.services.sim.worker import SimWorker
from dagcraft.world import load_world

pytestmark = [
    pytest.mark.skipif(not fused_available(), reason="torch without MKLDNN"),
    pytest.mark.usefixtures("one_torch_thread"),
]

THESIS = load_world()
K3 = load_world("worlds/suite/gen-k3-d4-t0.yaml")


def small_cfg(**ppo) -> TrainConfig:
    ppo = {"num_epochs": 2, "num_minibatches": 3, "torch_threads": 1, **ppo}
    return TrainConfig(num_envs=8, num_steps=24, ppo=PPOConfig(**ppo),
                       hrl=HRLConfig(stale_steps=6, cooldown=3))  # fmt: skip


def collect(spec, learner: MAPPOLearner, cfg: TrainConfig, answered: bool = True):
    """A rollout acted by the learner's own actor; ``answered=False``: envs that query the
    commander stay paused (masked transitions in the batch)."""
    worker = SimWorker(spec, cfg, actor=learner.actor, seed=0)
    if answered:
        commander = Commander(spec, OracleBackend(spec))

        def answer(req):
            ans = commander.answer(req.env_ids, req.request_ids, req.bits, req.options,
                                   req.triggers)  # fmt: skip
            return ans.env_ids, ans.request_ids, ans.options

        worker.answer = answer
    return worker.collect()


@pytest.mark.parametrize("act", ["tanh", "relu"])
@pytest.mark.parametrize("transposed", [False, True])
def test_the_fused_mlp_is_the_network_in_value_and_gradient(act, transposed):
    torch.manual_seed(0)
    for net, x in ((Actor(25, 5, 64, act).net, torch.randn(300, 2, 25)),
                   (Critic(40, 3, 128, act).net, torch.randn(7, 50, 40))):  # fmt: skip
        ref = net(x)
        g = torch.randn_like(ref)
        ref_grads = torch.autograd.grad(ref, list(net.parameters()), g)
        out = fused_mlp(net, x, act, bf16=False, transposed=transposed)
        # transposed: (features, rows) with the leading dims flattened
        g_out = g.reshape(-1, g.shape[-1]).t() if transposed else g
        assert out.shape == g_out.shape and out.dtype == torch.float32
        assert out.requires_grad
        torch.testing.assert_close(
            out.t().reshape(ref.shape) if transposed else out, ref, rtol=1e-5, atol=1e-6
        )
        grads = torch.autograd.grad(out, list(net.parameters()), g_out)
        for a, b in zip(grads, ref_grads, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
        with torch.no_grad():  # the inference path saves nothing and gives the same values
            torch.testing.assert_close(fused_mlp(net, x, act, bf16=False, transposed=transposed),
                                       out.detach())  # fmt: skip


def test_the_fused_mlp_in_bf16_is_autocasts_to_bf16_rounding():
    torch.manual_seed(0)
    net, x = Critic(40, 2, 128).net, torch.randn(512, 40)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ref = net(x).float()
    ref_grads = torch.autograd.grad(ref.square().sum(), list(net.parameters()))
    out = fused_mlp(net, x, "tanh", bf16=True)
    grads = torch.autograd.grad(out.square().sum(), list(net.parameters()))
    assert (out - ref).abs().max() <= 0.02 * ref.abs().max()
    for a, b in zip(grads, ref_grads, strict=True):
        assert (a - b).abs().max() <= 0.03 * b.abs().max()


@pytest.mark.parametrize("spec", [THESIS, K3], ids=["thesis-K2", "K3"])
@pytest.mark.parametrize("answered", [True, False], ids=["answered", "paused"])
def test_the_fused_update_is_the_unfused_update(spec, answered):
    """fp32 (bf16 off), the same start, the same rollout: two updates agree to rounding, in
    the networks and in every loss statistic; with paused transitions too."""
    cfg = small_cfg(bf16="off")
    plain = MAPPOLearner(spec, cfg.ppo, seed=0)
    fused = MAPPOLearner(spec, dataclasses.replace(cfg.ppo, fused=True), seed=0)
    start = [p.detach().clone() for p in plain.params]
    for a, b in zip(plain.params, fused.params, strict=True):
        assert torch.equal(a, b)
    for _ in range(2):
        ro = collect(spec, plain, cfg, answered)
        assert answered or not ro.masks.all()
        s_plain, s_fused = plain.update(copy.deepcopy(ro)), fused.update(copy.deepcopy(ro))
        for key in ("policy_loss", "value_loss", "entropy", "approx_kl_mean", "clipfrac",
                    "explained_variance"):  # fmt: skip
            assert s_fused[key] == pytest.approx(s_plain[key], rel=1e-4, abs=1e-6), key
        assert s_fused["epochs_run"] == s_plain["epochs_run"]
    assert any(not torch.equal(a, b) for a, b in zip(plain.params, start, strict=True))
    for a, b in zip(plain.params, fused.params, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)


def _in(buffer: torch.Tensor, t: torch.Tensor) -> bool:
    start = buffer.data_ptr()
    return start <= t.data_ptr() < start + buffer.numel() * buffer.element_size()


def test_the_parameters_stay_views_of_one_buffer_through_copies_and_checkpoints():
    cfg = small_cfg()
    learner = MAPPOLearner(THESIS, dataclasses.replace(cfg.ppo, fused=True), seed=0)
    ro = collect(THESIS, learner, cfg)
    learner.update(copy.deepcopy(ro))
    flat = learner._flat
    assert learner.optimizer.param_groups[0]["params"] == [flat]
    assert all(_in(flat, p) and _in(flat.grad, p.grad) for p in learner.params)

    # a deep copy (the benchmark's profile copies the learner) has its own shared buffer
    twin = copy.deepcopy(learner)
    assert twin._flat.data_ptr() != flat.data_ptr()
    assert all(_in(twin._flat, p) and _in(twin._flat.grad, p.grad) for p in twin.params)
    a, b = learner.update(copy.deepcopy(ro)), twin.update(copy.deepcopy(ro))
    assert a["policy_loss"] == b["policy_loss"]
    assert torch.equal(learner._flat, twin._flat)

    # a fused checkpoint resumes in an unfused learner and back, Adam's moments included
    state = copy.deepcopy(learner.state_dict())
    plain = MAPPOLearner(THESIS, cfg.ppo, seed=1)
    plain.load_state_dict(copy.deepcopy(state))
    assert len(plain.optimizer.state_dict()["state"]) == len(plain.params)
    back = MAPPOLearner(THESIS, dataclasses.replace(cfg.ppo, fused=True), seed=2)
    back.load_state_dict(plain.state_dict())
    assert torch.equal(back._flat, learner._flat)
    assert all(_in(back._flat, p) for p in back.params)
    for key in ("exp_avg", "exp_avg_sq"):
        assert torch.equal(back.optimizer.state[back._flat][key],
                           learner.optimizer.state[flat][key])  # fmt: skip
    # a fresh optimizer's empty state passes through either way
    empty = MAPPOLearner(THESIS, cfg.ppo, seed=0).optimizer.state_dict()
    assert adam_state_for(empty, plain.params, flat=True) is empty


def test_fused_and_compile_together_are_refused():
    with pytest.raises(ValueError, match=r"ppo\.fused"):
        MAPPOLearner(THESIS, PPOConfig(fused=True, compile=True))


@pytest.mark.parametrize("fused", [False, True], ids=["12 tensors", "flat"])
def test_the_written_out_clip_and_adam_are_torchs_bit_for_bit(fused):
    """The clip and the Adam step are written out (no optimizer Python per minibatch), on the
    12 parameter tensors or, fused, on the flat buffer: from the same start and gradients, the
    same parameters and moments as ``clip_grad_norm_`` + ``torch.optim.Adam.step``, with
    gradients clipped and not."""
    from torch import nn

    ppo = PPOConfig(fused=fused)
    ours = MAPPOLearner(THESIS, ppo, seed=0)
    ref = copy.deepcopy(ours)
    tensors = lambda learner: learner.optimizer.param_groups[0]["params"]  # noqa: E731
    torch.manual_seed(1)
    for it in range(6):
        for a, b in zip(tensors(ours), tensors(ref), strict=True):
            g = torch.randn_like(a) * (10.0 if it % 2 else 0.01)  # over and under the clip
            a.grad, b.grad = g.clone(), g.clone()
        ours._clip_and_step()
        nn.utils.clip_grad_norm_(tensors(ref), ppo.max_grad_norm, foreach=False)
        ref.optimizer.step()
        for a, b in zip(tensors(ours), tensors(ref), strict=True):
            assert torch.equal(a, b), it
            for key in ("step", "exp_avg", "exp_avg_sq"):
                assert torch.equal(ours.optimizer.state[a][key], ref.optimizer.state[b][key])
