"""Actors and the centralized critic.

The critic's activation must be smooth: the Stackelberg term goes through the critic's
action cross-derivative ∂²Q/∂a1∂a2, which is zero almost everywhere for a ReLU network.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
from torch import nn

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "silu": nn.SiLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "softplus": nn.Softplus,
    "relu": nn.ReLU,
}
PIECEWISE_LINEAR = {"relu"}


def mlp(sizes: Sequence[int], activation: str) -> nn.Sequential:
    """Linear layers of `sizes` with `activation` between them (none after the last)."""
    try:
        act = ACTIVATIONS[activation]
    except KeyError:
        known = ", ".join(ACTIVATIONS)
        raise ValueError(f"unknown activation {activation!r}; known: {known}") from None
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(act())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic policy a = act_limit · tanh(MLP(o))."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: Sequence[int], act_limit: float, activation: str
    ) -> None:
        super().__init__()
        self.net = mlp([obs_dim, *hidden, act_dim], activation)
        self.act_limit = act_limit
        self.activation = activation

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.act_limit * torch.tanh(self.net(obs))


class Critic(nn.Module):
    """Centralized Q(s, a1, a2): player 1's (`player_0`'s) expected return."""

    def __init__(
        self,
        state_dim: int,
        act_dims: tuple[int, int],
        hidden: Sequence[int],
        activation: str,
        warn_piecewise_linear: bool = True,
    ) -> None:
        super().__init__()
        self.net = mlp([state_dim + act_dims[0] + act_dims[1], *hidden, 1], activation)
        self.activation = activation
        if warn_piecewise_linear and activation in PIECEWISE_LINEAR:
            warnings.warn(
                f"a {activation} critic has ∂²Q/∂a1∂a2 = 0 almost everywhere: the Stackelberg "
                "term vanishes and ST-MADDPG is plain MADDPG; use a smooth activation",
                stacklevel=2,
            )

    def forward(self, state: torch.Tensor, a1: torch.Tensor, a2: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((state, a1, a2), dim=-1)).squeeze(-1)
