"""Actor and centralized critic (CTDE, thesis 2.2.2 and eq. 33), orthogonal init."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn


def layer(n_in: int, n_out: int, gain: float = float(np.sqrt(2))) -> nn.Linear:
    lin = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(lin.weight, gain)
    nn.init.zeros_(lin.bias)
    return lin


class _SigmoidTanh(torch.autograd.Function):
    """tanh(x) = 2 sigmoid(2x) - 1, the gradient from the output (1 - y^2)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        y = torch.sigmoid(x * 2.0).mul_(2.0).sub_(1.0)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


class Tanh(nn.Module):
    """tanh through the sigmoid: on these CPUs torch's vectorised sigmoid is ~6x faster than its
    tanh (fp32, 8192 x 64: 124 vs 733 us; bf16 153 vs 403), which made tanh a fifth of the PPO
    update (docs/benchmarks.md, issue 21). Equal to ``torch.tanh`` within 2e-7 (tested), no
    parameters (a state dict with ``nn.Tanh`` loads)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.is_grad_enabled() or not x.requires_grad:
            return torch.sigmoid(x * 2.0).mul_(2.0).sub_(1.0)
        return _SigmoidTanh.apply(x)


#: 'tanh' is :class:`Tanh`; 'tanh_torch' the same function as ``nn.Tanh`` (the comparison).
ACTIVATIONS = {"relu": nn.ReLU, "tanh": Tanh, "tanh_torch": nn.Tanh}


def activation(name: str) -> type[nn.Module]:
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r} (choose from {sorted(ACTIVATIONS)})")
    return ACTIVATIONS[name]


class Actor(nn.Module):
    """One policy shared by every agent (parameter sharing), conditioned on the option one-hot
    that the local observation carries: pi(a | o_i, option_i)."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: int = 64, act: str = "tanh"):
        super().__init__()
        f = activation(act)
        self.net = nn.Sequential(
            layer(obs_dim, hidden), f(),
            layer(hidden, hidden), f(),
            layer(hidden, n_actions, gain=0.01),
        )  # fmt: skip

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Log-probabilities over actions."""
        return torch.log_softmax(self.net(obs), dim=-1)

    def act_log_probs(self, obs: torch.Tensor) -> torch.Tensor:
        """``forward`` without autograd and without the modules' call machinery (the rollout
        calls it every step on a few hundred rows, where each module call costs as much as its
        op): the same ops on the same weights, so the same values bit for bit."""
        x = obs
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                x = torch.nn.functional.linear(x, layer.weight, layer.bias)
            elif isinstance(layer, Tanh):
                x = torch.sigmoid(x * 2.0).mul_(2.0).sub_(1.0)
            else:
                x = layer(x)
        return torch.log_softmax(x, dim=-1)


class Critic(nn.Module):
    """V(s, o_joint): the global state plus every agent's option one-hot, one value head per
    agent (each agent's return differs through its intrinsic reward)."""

    def __init__(self, in_dim: int, n_agents: int, hidden: int = 128, act: str = "tanh"):
        super().__init__()
        f = activation(act)
        self.net = nn.Sequential(
            layer(in_dim, hidden), f(),
            layer(hidden, hidden), f(),
            layer(hidden, n_agents, gain=1.0),
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def sample(logp: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Sample actions from log-probabilities by the Gumbel-max trick (faster than
    torch.distributions.Categorical on small batches)."""
    u = torch.rand(logp.shape, generator=generator).clamp_(1e-10, 1.0)
    return torch.argmax(logp - torch.log(-torch.log(u)), dim=-1)


def check_state_dict(
    state: Mapping[str, torch.Tensor], reference: Mapping[str, torch.Tensor]
) -> None:
    """ValueError unless ``state`` has exactly ``reference``'s tensor names and shapes."""
    for name, t in state.items():
        if name not in reference:
            raise ValueError(f"policy: unexpected tensor {name!r}")
        if tuple(reference[name].shape) != tuple(t.shape):
            raise ValueError(
                f"policy: {name} has shape {tuple(t.shape)}, expected {tuple(reference[name].shape)}"
            )
    missing = set(reference) - set(state)
    if missing:
        raise ValueError(f"policy: missing tensors {sorted(missing)}")


# ---- the fused MLP (``ppo.fused``, issue 21) -------------------------------------------------
#: the hidden activations oneDNN can apply inside its matmul (a post-op); 'tanh' is tanh itself
_POST_OPS = {"tanh": "tanh", "tanh_torch": "tanh", "relu": "relu"}


def fused_available() -> bool:
    """Whether this torch has oneDNN's linear with a pointwise epilogue (CPU builds with MKLDNN)."""
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


class _FusedMLP(torch.autograd.Function):
    """Linear, act, Linear, act, ..., Linear in one node: each hidden layer is one oneDNN call
    (matmul + bias + activation), the backward is written out (act' from the saved outputs, two
    matmuls a layer). Computes in ``dtype`` (bf16 where the CPU has it natively, as autocast
    does: fp32 weights and their gradients, low-precision activations); returns fp32."""

    @staticmethod
    def forward(ctx, x, act: str, dtype, transposed: bool, *params):
        ws = [p.to(dtype) for p in params[0::2]]
        bs = [p.to(dtype) for p in params[1::2]]
        h = x.reshape(-1, x.shape[-1]).to(dtype)
        saved = [h]
        for w, b in zip(ws[:-1], bs[:-1], strict=True):
            h = torch.ops.mkldnn._linear_pointwise(h, w, b, act, [], "")
            saved.append(h)
        if transposed:  # (out, rows): the output's features first
            out = torch.addmm(bs[-1][:, None], ws[-1], h.t())
        else:
            out = torch.addmm(bs[-1], h, ws[-1].t()).reshape(*x.shape[:-1], -1)
        ctx.act, ctx.transposed = act, transposed
        ctx.save_for_backward(*saved, *ws)
        return out.float()

    @staticmethod
    def backward(ctx, grad):
        n = len(ctx.saved_tensors) // 2  # layers; hs[i] is layer i's input
        hs, ws = ctx.saved_tensors[:n], ctx.saved_tensors[n:]
        dtype = hs[0].dtype
        grads: list[torch.Tensor] = []  # bias n-1, weight n-1, bias n-2, ...
        # the gradient of layer i's output (before its activation) as (rows, out); a transposed
        # output's is a view of its (out, rows) gradient
        g = grad.to(dtype)
        g = g.t() if ctx.transposed else g.reshape(-1, g.shape[-1])
        for i in range(n - 1, -1, -1):
            # sum(dtype=float32) would first copy g to fp32 (~1 ms here); bf16's sum
            # accumulates in fp32 and rounds once, as autocast's bias gradient does
            grads += [g.sum(0).float(), g.t().mm(hs[i]).float()]
            if i == 0:
                break
            # back through layer i-1's activation, from its saved output hs[i]
            g = g.mm(ws[i])
            if ctx.act == "tanh":
                g = torch.ops.aten.tanh_backward(g, hs[i])
            else:
                g = torch.ops.aten.threshold_backward(g, hs[i], 0)
        grads.reverse()  # weight 0, bias 0, weight 1, ...
        return (None, None, None, None, *grads)


def fused_mlp(net: nn.Sequential, x: torch.Tensor, act: str, bf16: bool,
              transposed: bool = False) -> torch.Tensor:  # fmt: skip
    """``net(x)`` for a Linear/activation stack through :class:`_FusedMLP`, fp32 out.
    ``transposed``: the output as (features, rows) with the rows of ``x`` flattened; a softmax
    over 5 actions is ~15x faster along a leading dim than along a contiguous last dim of 5."""
    params = [t for lin in net if isinstance(lin, nn.Linear) for t in (lin.weight, lin.bias)]
    dtype = torch.bfloat16 if bf16 else torch.float32
    if not torch.is_grad_enabled():  # inference: the same forward, nothing saved
        with torch.no_grad():
            return _FusedMLP.forward(_NoCtx(), x, _POST_OPS[act], dtype, transposed, *params)
    return _FusedMLP.apply(x, _POST_OPS[act], dtype, transposed, *params)


class _NoCtx:
    """Stands in for autograd's context when :class:`_FusedMLP`'s forward runs alone."""

    def save_for_backward(self, *tensors) -> None:
        pass
