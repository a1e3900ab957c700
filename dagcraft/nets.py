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


ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}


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
