"""First and second derivatives of a small MLP at one point, by hand.

The Stackelberg update needs, at the current parameters, Hessian-vector products of
the follower's objective through its actor, a Jacobian-vector product of that actor,
and per-sample action derivatives of the critic. Autograd's double backward builds
these from generic graphs; for an MLP they are a handful of matrix products each
(Pearlmutter's R-operator: a forward pass of directional derivatives, then a backward
pass of their adjoints), which this module spells out. `tests/test_stackelberg.py`
checks every product against torch.func's materialized Jacobians and Hessians.

An MLP here: h_0 = x; z_i = h_{i-1} W_iᵀ + b_i; h_i = σ_i(z_i), with σ_i the hidden
activation and σ_L the output map (`tanh`: c·tanh, or the identity).

The passes run at a few hundred samples by a few hundred units, where an elementwise
operation costs a sizeable fraction of a matrix product: derivatives that are 1 or 0
are left out (None), products go straight into their destination (`out`), and terms
that stay fixed across the R-passes of one point are formed once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

Tensor = torch.Tensor
Derivatives = tuple[Tensor, Tensor | None, Tensor | None]  # σ(z), σ'(z), σ''(z); None: 1 or 0


def _derivatives(name: str, z: Tensor, scale: float = 1.0) -> Derivatives:
    """σ(z), σ'(z) (None: 1) and σ''(z) (None: 0) of an activation or output map."""
    if name == "relu":
        h = torch.relu(z)
        return h, torch.sign(h), None  # sign(relu(z)) is the 0/1 step, in one pass
    if name == "tanh":
        t = torch.tanh(z)
        d1 = 1.0 - t * t
        d2 = (t * d1).mul_(-2.0 * scale)
        if scale != 1.0:
            t.mul_(scale), d1.mul_(scale)
        return t, d1, d2
    if name == "silu":
        s = torch.sigmoid(z)
        u = 1.0 - s
        zs, zu = z * s, z * u
        d1 = torch.addcmul(s, s, zu)  # s (1 + z (1 − s))
        d2 = (s * u).mul_(zu.sub_(zs).add_(2.0))  # s (1 − s) (2 + z (1 − 2s))
        return zs, d1, d2
    if name == "softplus":
        s = torch.sigmoid(z)
        return nn.functional.softplus(z), s, s * (1.0 - s)
    if name == "elu":
        e = torch.exp(torch.clamp(z, max=0))
        pos = z > 0
        return torch.where(pos, z, e - 1), torch.where(pos, 1.0, e), torch.where(pos, 0.0, e)
    if name == "identity":
        return z, None, None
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


def _times(a: Tensor, d: Tensor | None) -> Tensor:
    return a if d is None else a * d


def _outer_sum(a: Tensor, b: Tensor, out: Tensor | None = None) -> Tensor:
    """Σ_batch aᵀ b over the sample axis (-2), for 2-D or batched 3-D operands.

    Leading axes of `a` alone (b 2-D) go one 2-D product each: a batched product
    would first copy b for every one of them."""
    if a.dim() == 2 and b.dim() == 2:
        return torch.mm(a.t(), b, out=out) if out is not None else a.t() @ b
    if a.dim() == 3 and b.dim() == 2:
        result = out if out is not None else a.new_empty(a.shape[0], a.shape[2], b.shape[1])
        for k in range(a.shape[0]):
            torch.mm(a[k].t(), b, out=result[k])
        return result
    if out is not None:
        return torch.matmul(a.transpose(-1, -2), b, out=out)
    return a.transpose(-1, -2) @ b


def _sum_rows(a: Tensor, out: Tensor | None = None) -> Tensor:
    return torch.sum(a, -2, out=out) if out is not None else a.sum(-2)


class MLPPoint:
    """An MLP's forward pass at fixed parameters and input, and its derivatives there.

    Tensors may carry leading batch dimensions beyond (B, features) in the backward and
    R-passes (e.g. one per input direction). Parameter gradients come in the order
    (W_1, b_1, W_2, ...); `out`, where given, is that list of tensors to write them to.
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
        self.d1: list[Tensor | None] = []
        self.d2: list[Tensor | None] = []
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            z = torch.addmm(b, self.h[-1], w.t())
            h, d1, d2 = (
                _derivatives(output, z, output_scale) if i == last else _derivatives(activation, z)
            )
            self.h.append(h)
            self.d1.append(d1)
            self.d2.append(d2)
        self._gz: list[Tensor] = []
        self._gh: list[Tensor | None] = []
        self._curvature: list[Tensor | None] | None = None

    @property
    def output(self) -> Tensor:
        return self.h[-1]

    def backward(
        self,
        g_out: Tensor,
        need_input: bool = False,
        need_params: bool = True,
        out: Sequence[Tensor] | None = None,
        input_cols: slice | None = None,
    ) -> tuple[list[Tensor], Tensor | None]:
        """Parameter gradients of ⟨g_out, output⟩, and the input's (its `input_cols`).

        The adjoints are kept for `r_backward` (the last call's `g_out` is the base point).
        """
        n = len(self.layers)
        gz: list[Tensor] = [g_out] * n
        gh: list[Tensor | None] = [None] * n + [g_out]
        grads: list[Tensor] = []
        g = g_out
        for i in reversed(range(n)):
            w, _ = self.layers[i]
            gz[i] = _times(g, self.d1[i])
            if need_params:
                o_w, o_b = (out[2 * i], out[2 * i + 1]) if out is not None else (None, None)
                grads[:0] = [_outer_sum(gz[i], self.h[i], o_w), _sum_rows(gz[i], o_b)]
            if i > 0:
                g = gz[i] @ w
                gh[i] = g
            elif need_input:
                g = gz[0] @ (w if input_cols is None else w[:, input_cols])
        self._gz, self._gh, self._curvature = gz, gh, None
        return grads, (g if need_input else None)

    def r_forward(
        self,
        d_params: Sequence[Tensor] | None = None,
        d_input: Tensor | None = None,
        d_first: Tensor | None = None,
    ) -> RForward:
        """Derivatives of every z_i, h_i along a parameter and/or input direction.

        `d_first`, instead of `d_input`, gives the first layer's R{z_1} directly (for an
        input direction along a coordinate axis: a column of W_1, no product needed).
        """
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
            if i == 0 and d_first is not None:
                r = d_first if r is None else r + d_first
            assert r is not None, "r_forward needs a direction"
            rz.append(r)
            rh.append(_times(r, self.d1[i]))
        return RForward(rz, rh)

    def r_backward(
        self,
        rf: RForward,
        r_g_out: Tensor | None,
        d_params: Sequence[Tensor] | None = None,
        need_params: bool = True,
        need_input: bool = False,
        out: Sequence[Tensor] | None = None,
        input_cols: slice | None = None,
    ) -> tuple[list[Tensor], Tensor | None]:
        """Derivatives, along the direction of `rf`, of the gradients of the last
        `backward`; `r_g_out` is the derivative of its `g_out` (None: constant)."""
        assert self._gz, "call backward() first"
        if self._curvature is None:  # σ''(z_i) ⊙ ∂/∂h_i: fixed at this point
            self._curvature = [
                None if d2 is None or gh is None else gh * d2
                for d2, gh in zip(self.d2, self._gh[1:], strict=True)
            ]
        n = len(self.layers)
        grads: list[Tensor] = []
        r_gh = r_g_out
        for i in reversed(range(n)):
            w, _ = self.layers[i]
            # R{gz_i} = R{gh_{i+1}} ⊙ σ' + gh_{i+1} ⊙ σ'' ⊙ R{z_i}
            curvature, d1 = self._curvature[i], self.d1[i]
            r_gz: Tensor | None
            if curvature is None:
                r_gz = None if r_gh is None else _times(r_gh, d1)
            elif r_gh is None:
                r_gz = curvature * rf.rz[i]
            elif d1 is None:
                r_gz = torch.addcmul(r_gh, curvature, rf.rz[i])
            else:
                r_gz = torch.addcmul(r_gh * d1, curvature, rf.rz[i])
            if need_params:
                o_w, o_b = (out[2 * i], out[2 * i + 1]) if out is not None else (None, None)
                if r_gz is None:
                    r_gz = torch.zeros_like(rf.rz[i])
                prev = rf.rh[i]
                if prev is not None and prev.dim() == 2 and r_gz.dim() == 2:
                    r_gw = _outer_sum(self._gz[i], prev, o_w).addmm_(r_gz.t(), self.h[i])
                else:
                    r_gw = _outer_sum(r_gz, self.h[i], o_w)
                    if prev is not None:
                        r_gw.add_(_outer_sum(self._gz[i], prev))
                grads[:0] = [r_gw, _sum_rows(r_gz, o_b)]
            if i > 0 or need_input:
                if i == 0 and input_cols is not None:
                    assert d_params is None, "input columns along a parameter direction"
                    w = w[:, input_cols]
                if d_params is not None:  # R{gz_i W_i} = R{gz_i} W_i + gz_i R{W_i}
                    base = self._gz[i] @ d_params[2 * i]
                    if r_gz is None:
                        r_gh = base
                    elif r_gz.dim() == 2:
                        r_gh = base.addmm_(r_gz, w)
                    else:
                        r_gh = base + r_gz @ w
                else:
                    r_gh = None if r_gz is None else r_gz @ w
        if need_input and r_gh is None:  # a piecewise-linear net along an input direction
            x = self.h[0] if input_cols is None else self.h[0][:, input_cols]
            r_gh = x.new_zeros(*rf.rz[0].shape[:-2], *x.shape)
        return grads, (r_gh if need_input else None)
