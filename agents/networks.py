"""Actors and the centralized critic.

The critic's activation must be smooth: the Stackelberg term goes through the critic's
action cross-derivative ∂²Q/∂a1∂a2, which is zero almost everywhere for a ReLU network.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence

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
FUNCTIONAL: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "silu": nn.functional.silu,
    "tanh": torch.tanh,
    "elu": nn.functional.elu,
    "softplus": nn.functional.softplus,
    "relu": torch.relu,
}


class UnsupportedNetworkError(ValueError):
    """A network the stacked, hand-differentiated MLPs do not model (one clear sentence)."""


def check_modelled(net: nn.Sequential, activation: str, what: str) -> None:
    """Refuse any Sequential but Linear layers (with biases) and, between them, the
    activation `activation` at its default parameters: what `StackedMLP` and the fast
    Stackelberg passes compute (an ELU with α = 2 or a LayerNorm would be computed as
    something else)."""
    expected = repr(ACTIVATIONS[activation]()) if activation in ACTIVATIONS else None
    hint = "(set stackelberg_backend=reference for the Stackelberg term; stacking needs plain MLPs)"
    for i, module in enumerate(net):
        if i % 2 == 0:
            ok = isinstance(module, nn.Linear) and module.bias is not None
        else:
            ok = repr(module) == expected
        if not ok:
            raise UnsupportedNetworkError(
                f"{what}: the stacked networks model Linear layers with {expected} between "
                f"them; found {module!r} at position {i} {hint}"
            )
    if len(net) % 2 == 0:
        raise UnsupportedNetworkError(f"{what}: an MLP ends with a Linear layer {hint}")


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


def bounded(f: torch.Tensor, bound: float | None) -> torch.Tensor:
    """The critic's output map: Q = f (None: the paper's linear head) or
    Q = R·tanh(f/R), R = `bound` (a head that cannot leave ±R; Q ≈ f where |f| ≪ R)."""
    return f if bound is None else torch.tanh(f / bound) * bound


class Critic(nn.Module):
    """Centralized Q(s, a1, a2): player 1's (`player_0`'s) expected return, the MLP's
    output itself or, with a `bound` R, R·tanh(MLP/R) (`bounded`)."""

    def __init__(
        self,
        state_dim: int,
        act_dims: tuple[int, int],
        hidden: Sequence[int],
        activation: str,
        warn_piecewise_linear: bool = True,
        bound: float | None = None,
    ) -> None:
        super().__init__()
        if bound is not None and not (math.isfinite(bound) and bound > 0):
            raise ValueError(f"a bounded critic's bound must be finite and > 0, got {bound!r}")
        self.net = mlp([state_dim + act_dims[0] + act_dims[1], *hidden, 1], activation)
        self.activation = activation
        self.bound = bound
        if warn_piecewise_linear and activation in PIECEWISE_LINEAR:
            warnings.warn(
                f"a {activation} critic has ∂²Q/∂a1∂a2 = 0 almost everywhere: the Stackelberg "
                "term vanishes and ST-MADDPG is plain MADDPG; use a smooth activation",
                stacklevel=2,
            )

    def forward(self, state: torch.Tensor, a1: torch.Tensor, a2: torch.Tensor) -> torch.Tensor:
        return bounded(self.net(torch.cat((state, a1, a2), dim=-1)).squeeze(-1), self.bound)


def per_member(metrics: dict[str, torch.Tensor], members: int) -> list[dict[str, float]]:
    """(K,) metric tensors as one dict of floats per member, in one transfer."""
    names = list(metrics)
    values = torch.stack([metrics[n].to(torch.float64) for n in names]).cpu().tolist()
    return [{n: row[k] for n, row in zip(names, values, strict=True)} for k in range(members)]


class StackedMLP(nn.Module):
    """K independent MLPs of one architecture, as one module: layer i's weights are
    (K, out, in) and its biases (K, out), and `forward` maps (K, B, in) to (K, B, out)
    with one batched product per layer.

    Built from K `mlp` Sequentials (each member's initialization as its own), and gives
    each member's parameters back under that Sequential's names, so that a member's
    files are those of a single network."""

    def __init__(self, members: Sequence[nn.Sequential], activation: str) -> None:
        super().__init__()
        for member in members:  # refuse, never stack something else silently
            check_modelled(member, activation, "StackedMLP")
        linears = [[m for m in member if isinstance(m, nn.Linear)] for member in members]
        self.names = [name for name, m in members[0].named_children() if isinstance(m, nn.Linear)]
        self.params = nn.ParameterList()
        for i in range(len(linears[0])):
            for part in ("weight", "bias"):
                stacked = torch.stack([getattr(ms[i], part).detach() for ms in linears])
                self.params.append(nn.Parameter(stacked))
        self.activation_name = activation
        # Plain references (a ParameterList's indexing costs microseconds a call, which
        # small networks feel); `to()` and `load_state_dict` keep the same objects.
        self._pairs = list(zip(self.params[0::2], self.params[1::2], strict=True))

    def _apply(self, fn, recurse=True):
        out = super()._apply(fn, recurse)  # (to(), half(): the parameters may be new)
        self._pairs = list(zip(self.params[0::2], self.params[1::2], strict=True))
        return out

    @property
    def members(self) -> int:
        return self._pairs[0][0].shape[0]

    def layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(W, b) of each layer, detached, with the member axis first."""
        return [(w.detach(), b.detach()) for w, b in self._pairs]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        act, last = FUNCTIONAL[self.activation_name], len(self._pairs) - 1
        for i, (w, b) in enumerate(self._pairs):
            x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
            if i < last:
                x = act(x)
        return x

    def member_state(self, k: int, prefix: str = "net.") -> dict[str, torch.Tensor]:
        """Member k's parameters, named as in its `mlp` Sequential under `prefix`."""
        out = {}
        for i, name in enumerate(self.names):
            w, b = self._pairs[i]
            out[f"{prefix}{name}.weight"] = w[k].detach().clone()
            out[f"{prefix}{name}.bias"] = b[k].detach().clone()
        return out

    @torch.no_grad()
    def load_member(self, k: int, state: dict[str, torch.Tensor], prefix: str = "net.") -> None:
        for i, name in enumerate(self.names):
            w, b = self._pairs[i]
            w[k].copy_(state[f"{prefix}{name}.weight"])
            b[k].copy_(state[f"{prefix}{name}.bias"])


class StackedActor(nn.Module):
    """K deterministic policies a = act_limit · tanh(MLP(o)), stacked (`StackedMLP`)."""

    def __init__(self, members: Sequence[Actor]) -> None:
        super().__init__()
        self.act_limit = members[0].act_limit
        self.activation = members[0].activation
        self.net = StackedMLP([m.net for m in members], self.activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.act_limit * torch.tanh(self.net(obs))


class StackedCritic(nn.Module):
    """K centralized critics Q(s, a1, a2) of one output map, stacked (`StackedMLP`)."""

    def __init__(self, members: Sequence[Critic]) -> None:
        super().__init__()
        if len({m.bound for m in members}) > 1:
            raise UnsupportedNetworkError("StackedCritic: the members' output bounds differ")
        self.activation = members[0].activation
        self.bound = members[0].bound
        self.net = StackedMLP([m.net for m in members], self.activation)

    def forward(self, state: torch.Tensor, a1: torch.Tensor, a2: torch.Tensor) -> torch.Tensor:
        return bounded(self.net(torch.cat((state, a1, a2), dim=-1)).squeeze(-1), self.bound)
