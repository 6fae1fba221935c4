"""First and second derivatives of a small MLP at one point, by hand.

The Stackelberg update needs, at the current parameters, Hessian-vector products of
the follower's objective through its actor, a Jacobian-vector product of that actor,
and per-sample action derivatives of the critic. Autograd's double backward builds
these from generic graphs; for an MLP they are a handful of matrix products each
(Pearlmutter's R-operator: a forward pass of directional derivatives, then a backward
pass of their adjoints), which this module spells out. `tests/test_stackelberg.py`
checks every product against torch.func's materialized Jacobians and Hessians.

An MLP here: h_0 = x; z_i = h_{i-1} W_iᵀ + b_i; h_i = σ_i(z_i), with σ_i the hidden
activation and σ_L the output map (`tanh_scale`: c·tanh, or the identity).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

Tensor = torch.Tensor


def _derivatives(name: str, z: Tensor, scale: float = 1.0) -> tuple[Tensor, Tensor, Tensor]:
    """σ(z), σ'(z), σ''(z) of an activation (or output map) `name`."""
    if name == "relu":
        return torch.relu(z), (z > 0).to(z.dtype), torch.zeros_like(z)
    if name == "tanh":
        t = torch.tanh(z)
        d1 = 1 - t * t
        return scale * t, scale * d1, (-2 * scale) * t * d1
    if name == "silu":
        s = torch.sigmoid(z)
        return z * s, s * (1 + z * (1 - s)), s * (1 - s) * (2 + z * (1 - 2 * s))
    if name == "softplus":
        s = torch.sigmoid(z)
        return nn.functional.softplus(z), s, s * (1 - s)
    if name == "elu":
        e = torch.exp(torch.clamp(z, max=0))
        pos = z > 0
        return torch.where(pos, z, e - 1), torch.where(pos, 1.0, e), torch.where(pos, 0.0, e)
    if name == "identity":
        return z, torch.ones_like(z), torch.zeros_like(z)
    raise ValueError(f"no derivatives for activation {name!r}")


def linear_layers(net: nn.Sequential) -> list[tuple[Tensor, Tensor]]:
    """(W, b) of each Linear layer of `net`, detached."""
    return [(m.weight.detach(), m.bias.detach()) for m in net if isinstance(m, nn.Linear)]


@dataclass
class RForward:
    """Directional derivatives R{z_i}, R{h_i} of a forward pass."""

    rz: list[Tensor]
    rh: list[Tensor | None]  # rh[0] is the input direction (None: zero)

    @property
    def output(self) -> Tensor:
        out = self.rh[-1]
        assert out is not None
        return out


class MLPPoint:
    """An MLP's forward pass at fixed parameters and input, and its derivatives there.

    Tensors may carry leading batch dimensions beyond (B, features) in the R-passes
    (e.g. one per input direction).
    """

    def __init__(
        self,
        layers: Sequence[tuple[Tensor, Tensor]],
        activation: str,
        x: Tensor,
        output: str = "identity",
        output_scale: float = 1.0,
    ) -> None:
        self.layers = list(layers)
        self.h: list[Tensor] = [x]
        self.d1: list[Tensor] = []
        self.d2: list[Tensor] = []
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            z = torch.addmm(b, self.h[-1], w.t())
            h, d1, d2 = (
                _derivatives(output, z, output_scale) if i == last else _derivatives(activation, z)
            )
            self.h.append(h)
            self.d1.append(d1)
            self.d2.append(d2)
        # Layers whose activation has a second derivative (the rest are piecewise linear).
        self.curved = [activation != "relu"] * last + [output != "identity"]
        self._gz: list[Tensor] | None = None
        self._gh: list[Tensor] | None = None

    @property
    def output(self) -> Tensor:
        return self.h[-1]

    def backward(
        self, g_out: Tensor, need_input: bool = False, need_params: bool = True
    ) -> tuple[list[Tensor], Tensor | None]:
        """Parameter gradients (W_1, b_1, W_2, ...) of ⟨g_out, output⟩, and the input's.

        The adjoints are kept for `r_backward` (the last call's `g_out` is the base point).
        """
        n = len(self.layers)
        gz: list[Tensor] = [g_out] * n
        gh: list[Tensor] = [g_out] * (n + 1)
        grads: list[Tensor] = []
        g = g_out
        for i in reversed(range(n)):
            w, _ = self.layers[i]
            gz[i] = g * self.d1[i]
            if need_params:
                grads[:0] = [gz[i].t() @ self.h[i], gz[i].sum(0)]
            if i > 0 or need_input:
                g = gz[i] @ w
                gh[i] = g
        self._gz, self._gh = gz, gh
        return grads, (g if need_input else None)

    def r_forward(
        self, d_params: Sequence[Tensor] | None = None, d_input: Tensor | None = None
    ) -> RForward:
        """Derivatives of every z_i, h_i along a parameter and/or input direction."""
        rz: list[Tensor] = []
        rh: list[Tensor | None] = [d_input]
        for i, (w, _) in enumerate(self.layers):
            r: Tensor | None = None
            prev = rh[-1]
            if d_params is not None:
                dw, db = d_params[2 * i], d_params[2 * i + 1]
                r = torch.addmm(db, self.h[i], dw.t())
                if prev is not None:  # accumulate in place of a separate add
                    r = torch.addmm(r, prev, w.t()) if prev.dim() == 2 else r + prev @ w.t()
            elif prev is not None:
                r = prev @ w.t()
            assert r is not None, "r_forward needs a direction"
            rz.append(r)
            rh.append(self.d1[i] * r)
        return RForward(rz, rh)

    def r_backward(
        self,
        rf: RForward,
        r_g_out: Tensor | None,
        d_params: Sequence[Tensor] | None = None,
        need_params: bool = True,
        need_input: bool = False,
    ) -> tuple[list[Tensor], Tensor | None]:
        """Derivatives, along the direction of `rf`, of the gradients of the last
        `backward`; `r_g_out` is the derivative of its `g_out` (None: constant)."""
        assert self._gz is not None and self._gh is not None, "call backward() first"
        n = len(self.layers)
        grads: list[Tensor] = []
        r_gh = r_g_out
        for i in reversed(range(n)):
            w, _ = self.layers[i]
            if self.curved[i]:
                r_gz = self._gh[i + 1] * self.d2[i] * rf.rz[i]
                if r_gh is not None:
                    r_gz = r_gz + r_gh * self.d1[i]
            elif r_gh is not None:  # piecewise-linear layer: σ'' = 0
                r_gz = r_gh * self.d1[i]
            else:
                r_gz = torch.zeros_like(rf.rz[i])
            if need_params:
                prev = rf.rh[i]
                if prev is not None and prev.dim() == 2:
                    r_gw = torch.addmm(self._gz[i].t() @ prev, r_gz.t(), self.h[i])
                else:
                    r_gw = _outer_sum(r_gz, self.h[i])
                    if prev is not None:
                        r_gw = r_gw + _outer_sum(self._gz[i], prev)
                grads[:0] = [r_gw, r_gz.sum(-2)]
            if i > 0 or need_input:
                if d_params is not None:
                    r_gh = torch.addmm(r_gz @ w, self._gz[i], d_params[2 * i])
                else:
                    r_gh = r_gz @ w
        return grads, (r_gh if need_input else None)


def _outer_sum(a: Tensor, b: Tensor) -> Tensor:
    """Σ_batch aᵀ b over the sample axis (-2), for 2-D or batched 3-D operands."""
    if a.dim() == 2 and b.dim() == 2:
        return a.t() @ b
    return a.transpose(-1, -2) @ b
