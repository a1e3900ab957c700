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
