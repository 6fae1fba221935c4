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
are left out (None), products go straight into their destination (`out`) or into
buffers allocated once, and terms that stay fixed across the R-passes of one point are
formed once.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

Tensor = torch.Tensor
Derivatives = tuple[Tensor, Tensor | None, Tensor | None]  # σ(z), σ'(z), σ''(z); None: 1 or 0


def _derivatives(name: str, z: Tensor, scale: float = 1.0, second: bool = True) -> Derivatives:
    """σ(z), σ'(z) (None: 1) and σ''(z) (None: 0) of an activation or output map; σ'' may be
    left out (None) where `second` is false.

    `z` is a scratch buffer: it may be overwritten."""
    if name == "relu":
        h = torch.relu_(z)
        return h, torch.sign(h), None  # sign(relu(z)) is the 0/1 step, in one pass
    if name == "tanh":
        t = torch.tanh(z)
        d1 = torch.rsub(t * t, 1.0)  # (a Python scalar first goes a slower way)
        d2 = (t * d1).mul_(-2.0 * scale) if second else None
        if scale != 1.0:
            t.mul_(scale), d1.mul_(scale)
        return t, d1, d2
    if name == "silu":
        s = torch.sigmoid(z)
        h = z * s
        u = torch.rsub(s, 1.0)
        d1 = torch.addcmul(s, h, u)  # s (1 + z (1 − s))
        if not second:
            return h, d1, None
        d2 = u.mul_(s).mul_(z.add_(h, alpha=-2.0).add_(2.0))  # s (1 − s) (2 + z (1 − 2s))
        return h, d1, d2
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


def _product(a: Tensor, b: Tensor, out: Tensor | None = None) -> Tensor:
    """a @ b; with an inner dimension of 1 (a one-unit output layer's weights) by
    broadcasting, which costs a fraction of a matrix-product call."""
    if b.shape[0] == 1:
        return torch.mul(a, b, out=out) if out is not None else a * b
    return torch.matmul(a, b, out=out) if out is not None else a @ b


def _add_product_(acc: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """acc += a @ b for 2-D operands (see `_product`)."""
    return acc.addcmul_(a, b) if b.shape[0] == 1 else acc.addmm_(a, b)


def _times(a: Tensor, d: Tensor | None) -> Tensor:
    return a if d is None else a * d


def _outer_sum(a: Tensor, b: Tensor, out: Tensor | None = None) -> Tensor:
    """Σ_batch aᵀ b over the sample axis (-2); `a` may carry one leading axis (b 2-D).

    Each leading index goes one 2-D product: a batched product would first copy b for
    every one of them."""
    if a.dim() == 2:
        return torch.mm(a.t(), b, out=out) if out is not None else a.t() @ b
    result = out if out is not None else a.new_empty(a.shape[0], a.shape[2], b.shape[1])
    for k in range(a.shape[0]):
        torch.mm(a[k].t(), b, out=result[k])
    return result


def _sum_rows(a: Tensor, out: Tensor | None = None) -> Tensor:
    return torch.sum(a, -2, out=out) if out is not None else a.sum(-2)


class MLPPoint:
    """An MLP's forward pass at fixed parameters and input, and its derivatives there.

    The backward pass takes leading batch dimensions beyond (B, features) (e.g. one per
    cotangent). Parameter gradients come in the order (W_1, b_1, W_2, ...); `out`, where
    given, is that list of tensors to write them to.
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
        # One output unit over a piecewise-linear last hidden layer (a ReLU actor with a
        # 1-D action): that layer's adjoints are then its 0/1 slope M scaled per sample
        # and per unit, and the products through it factor (`_backward_tail`).
        self.rank_one_tail = (
            len(self.layers) > 1
            and self.layers[-1][0].shape[0] == 1
            and self.d1[-2] is not None
            and self.d2[-2] is None
        )
        self._tail_fixed: tuple[Tensor, Tensor | None] | None = None
        self.tail_adjoint: tuple[Tensor, Tensor, Tensor] | None = None

    @property
    def output(self) -> Tensor:
        return self.h[-1]

    def backward(self, g_out: Tensor, out: Sequence[Tensor] | None = None) -> list[Tensor]:
        """Parameter gradients of ⟨g_out, output⟩.

        The adjoints are kept for `ParameterHessian` (the last call's `g_out` is the base
        point).
        """
        n = len(self.layers)
        gz: list[Tensor] = [g_out] * n
        gh: list[Tensor | None] = [None] * n + [g_out]
        grads: list[Tensor] = [g_out] * (2 * n)
        top, g = n, g_out
        if self.rank_one_tail:
            top, g = n - 2, self._backward_tail(g_out, out, grads, gz, gh)
        for i in reversed(range(top)):
            gz[i] = _times(g, self.d1[i])
            o_w, o_b = (out[2 * i], out[2 * i + 1]) if out is not None else (None, None)
            grads[2 * i] = _outer_sum(gz[i], self.h[i], o_w)
            grads[2 * i + 1] = _sum_rows(gz[i], o_b)
            if i > 0:
                g = _product(gz[i], self.layers[i][0])
                gh[i] = g
        self._gz, self._gh, self._curvature = gz, gh, None
        return grads

    def _backward_tail(
        self,
        g_out: Tensor,
        out: Sequence[Tensor] | None,
        grads: list[Tensor],
        gz: list[Tensor],
        gh: list[Tensor | None],
    ) -> Tensor:
        """The output layer o and the last hidden layer a of a rank-one tail.

        With s = gz_o (B, 1), the output row w and M the slope of h_{a+1}: gz_a = s M ⊙ w,
        so ∂W_a = w ⊙ G with G = (s M)ᵀ h_a, ∂b_a = w ⊙ Σ_b s M, and gh_a = s F with
        F = (M ⊙ w) W_a fixed at this point: one product for any number of cotangents.
        """
        o, a = len(self.layers) - 1, len(self.layers) - 2
        w = self.layers[o][0]  # (1, H)
        slots = (out[2 * a], out[2 * a + 1], out[2 * o], out[2 * o + 1]) if out else (None,) * 4
        s, mask = _times(g_out, self.d1[o]), self.d1[a]
        assert mask is not None
        gz[o] = s
        grads[2 * o] = _outer_sum(s, self.h[o], slots[2])
        grads[2 * o + 1] = _sum_rows(s, slots[3])
        ms = s * mask
        g_w = _outer_sum(ms, self.h[a])
        m_bar = _sum_rows(ms)
        grads[2 * a] = torch.mul(g_w, w.t(), out=slots[0])
        grads[2 * a + 1] = torch.mul(m_bar, w[0], out=slots[1])
        self.tail_adjoint = (ms, g_w, m_bar) if ms.dim() == 2 else None
        if a == 0:
            return g_out  # nothing below
        f = self.tail_fixed()[1]
        assert f is not None
        g = s * f
        gh[a] = g
        return g

    def tail_fixed(self) -> tuple[Tensor, Tensor | None]:
        """M ⊙ w and F = (M ⊙ w) W_a of a rank-one tail (F None where a is the first layer)."""
        if self._tail_fixed is None:
            a = len(self.layers) - 2
            mask = self.d1[a]
            assert mask is not None
            m_w = mask * self.layers[-1][0]
            self._tail_fixed = (m_w, m_w @ self.layers[a][0] if a > 0 else None)
        return self._tail_fixed

    def curvature(self) -> list[Tensor | None]:
        """σ''(z_i) ⊙ ∂/∂h_i of the last `backward` (None where σ'' = 0): fixed at this point."""
        assert self._gz, "call backward() first"
        if self._curvature is None:
            self._curvature = [
                None if d2 is None or gh is None else gh * d2
                for d2, gh in zip(self.d2, self._gh[1:], strict=True)
            ]
        return self._curvature


def input_derivatives(
    layers: Sequence[tuple[Tensor, Tensor]],
    activation: str,
    x: Tensor,
    cols: slice,
    axes: slice | None = None,
) -> tuple[Tensor, Tensor | None]:
    """∂f/∂x_c, (B, C), and ∂²f/∂x_a ∂x_c, (A, B, C), of a scalar MLP f (identity output)
    for the input columns c in `cols` and the input axes a in `axes` (None: the first
    derivatives alone, and None for the second).

    One forward pass that carries the derivatives along the A axes beside it (along an
    axis, R{z_1} is a column of W_1), then one backward pass of the adjoint and of its
    derivatives, R{gz_i} = R{gh_i} ⊙ σ' + gh_i ⊙ σ'' ⊙ R{z_i}. f itself is never formed.
    """
    assert len(layers) > 1, "input_derivatives needs a hidden layer"
    w, b = layers[0]
    z = torch.addmm(b, x, w.t())
    # R{z_1} along each axis, (A, 1, H): broadcast over the batch
    rz = None if axes is None else w[:, axes].t().contiguous().unsqueeze(1)
    hidden: list[tuple[Tensor | None, Tensor | None, Tensor | None]] = []  # σ', σ'', R{z}
    for i in range(1, len(layers)):
        h, d1, d2 = _derivatives(activation, z, second=rz is not None)
        hidden.append((d1, d2, rz))
        if i == len(layers) - 1:  # the last hidden layer feeds only f
            break
        w, b = layers[i]
        z = torch.addmm(b, h, w.t())
        if rz is not None:
            rz = _times(rz, d1) @ w.t()
    gh: Tensor = layers[-1][0]  # ∂f/∂h of the last hidden layer, (1, H); its R{} is 0
    r_gh: Tensor | None = None
    for i in reversed(range(len(hidden))):
        d1, d2, rz = hidden[i]
        gz = _times(gh, d1)
        r_gz = _times(r_gh, d1) if r_gh is not None else None
        if d2 is not None and rz is not None:
            curvature = gh * d2
            r_gz = curvature * rz if r_gz is None else r_gz.addcmul_(curvature, rz)
        w = layers[i][0] if i > 0 else layers[0][0][:, cols].contiguous()
        gh = gz @ w
        r_gh = None if r_gz is None else r_gz @ w
    if r_gh is None and axes is not None:  # piecewise-linear: no second derivatives
        r_gh = gh.new_zeros(axes.stop - axes.start, *gh.shape)
    return gh, r_gh


class ParameterHessian:
    """(H + λI) v for the Hessian H in the parameters of ⟨g, f(θ)⟩ + ½ Σ_b δf_bᵀ C_b δf_b
    at one point (g the last `backward`'s `g_out`, C the per-sample output curvature,
    (B, d, d)), and the output's directional derivative J v that comes with it.

    The products go straight into buffers allocated once: `apply` allocates nothing, so
    that the conjugate-gradient loop that calls it keeps a small, cache-resident working
    set. λ v enters as the β·C term of the parameter products. A rank-one tail
    (`MLPPoint.rank_one_tail`) takes 4 products of the last hidden layer's size instead
    of 6 (`_RankOneTail`).
    """

    def __init__(
        self,
        point: MLPPoint,
        out_curvature: Tensor,
        lam: float,
        empty_like: Callable[[str, Tensor], Tensor] = lambda _, t: torch.empty_like(t),
    ) -> None:
        """`empty_like(name, t)` gives the buffers (e.g. kept from an earlier point)."""
        assert point._gz, "call backward() first"
        self.lam = lam
        curvature, h, gz = point.curvature(), point.h, point._gz
        n = len(point.layers)
        # R{gz} of the output layer is K R{z}, K = σ' C σ' + diag(σ'' g) per sample.
        k, d1 = out_curvature, point.d1[-1]
        if d1 is not None:
            k = d1.unsqueeze(-1) * k * d1.unsqueeze(-2)
        if curvature[-1] is not None:
            k = k + torch.diag_embed(curvature[-1])
        self.k = k[:, :, 0] if k.shape[2] == 1 else k
        self.ones = empty_like("ones", h[0][:, 0]).fill_(1.0)
        self.r_g_out = empty_like("R{gz_out}", h[-1])
        # Layer i's R{z_i} buffer, then that of R{h_{i+1}} (the same one where R{z_i} is
        # not needed later), which R{gh_{i+1}} and R{gz_i} overwrite in the backward pass.
        rz = [empty_like(f"R{{z_{i}}}", h[i + 1]) for i in range(n)]
        rh: list[Tensor] = [h[0]]  # unused: the input does not move
        for i in range(n):
            separate = (curvature[i] is not None and point.d1[i] is not None) or i == n - 1
            rh.append(empty_like(f"R{{h_{i + 1}}}", rz[i]) if separate else rz[i])
        self.output = rh[-1]  # J v of the last `apply`, overwritten by the next
        self.layers = [
            _HessianLayer(
                w,
                point.d1[i],
                curvature[i],
                h[i],
                gz[i],
                rz[i],
                rh[i],
                rh[i + 1],
                self.r_g_out if i == n - 1 else rh[i + 1],
            )
            for i, (w, _) in enumerate(point.layers)
        ]
        self.tail = _RankOneTail(point, self.layers, empty_like) if point.rank_one_tail else None

    def apply(self, v: Sequence[Tensor], out: Sequence[Tensor]) -> None:
        """out = (H + λI) v, both as per-parameter lists (W_1, b_1, W_2, ...)."""
        lam = self.lam
        for i, layer in enumerate(self.layers):
            rz = torch.addmm(v[2 * i + 1], layer.h, v[2 * i].t(), out=layer.rz)
            if i > 0:
                rz.addmm_(layer.rh_in, layer.wt)
            rh, d1 = layer.rh_out, layer.d1
            if d1 is None:
                if rh is not rz:
                    rh.copy_(rz)
            elif rh is rz:
                rh.mul_(d1)
            else:
                torch.mul(rz, d1, out=rh)
        n = len(self.layers)
        if self.k.dim() == 2:
            torch.mul(self.k, self.layers[-1].rz, out=self.r_g_out)
        else:
            torch.bmm(self.k, self.layers[-1].rz.unsqueeze(-1), out=self.r_g_out.unsqueeze(-1))
        for i in reversed(range(n)):
            layer = self.layers[i]
            if self.tail is not None and i == n - 2:
                self.tail.apply(v, out, lam)
                continue
            dw, db, o_w, o_b = v[2 * i], v[2 * i + 1], out[2 * i], out[2 * i + 1]
            r_gz = layer.r_g  # R{gz_i}, in place of R{gh_{i+1}}
            if i < n - 1:
                if layer.d1 is not None:
                    r_gz.mul_(layer.d1)
                if layer.curvature is not None:
                    r_gz.addcmul_(layer.curvature, layer.rz)
            # R{∂W_i} = gz_iᵀ R{h_i} + R{gz_i}ᵀ h_i (R{h_0} = 0); R{∂b_i} = Σ_b R{gz_i}.
            torch.addmm(dw, layer.r_g_t, layer.h, beta=lam, out=o_w)
            torch.addmv(db, layer.r_g_t, self.ones, beta=lam, out=o_b)
            if i > 0:
                o_w.addmm_(layer.gz_t, layer.rh_in)
                if self.tail is None or i < n - 2:
                    # R{gh_i} = R{gz_i} W_i + gz_i R{W_i}, where R{h_i} was
                    _add_product_(_product(layer.gz, dw, out=layer.rh_in), r_gz, layer.w)


class _HessianLayer:
    """One layer's fixed terms and buffers for `ParameterHessian` (transposes taken once)."""

    def __init__(
        self,
        w: Tensor,
        d1: Tensor | None,
        curvature: Tensor | None,
        h: Tensor,
        gz: Tensor,
        rz: Tensor,
        rh_in: Tensor,
        rh_out: Tensor,
        r_g: Tensor,
    ) -> None:
        self.w, self.wt, self.d1, self.curvature = w, w.t(), d1, curvature
        self.h, self.gz, self.gz_t = h, gz, gz.t()
        self.rz, self.rh_in, self.rh_out = rz, rh_in, rh_out
        self.r_g, self.r_g_t = r_g, r_g.t()


class _RankOneTail:
    """The last hidden layer a of a rank-one tail in `ParameterHessian`.

    With r = R{gz_o} and s = gz_o (B, 1), the output row w and its direction u, and M the
    slope of h_{a+1}: R{gz_a} = (r w + s u) ⊙ M, so that

        R{∂W_a} = (M ⊙ w)ᵀ (r h_a + s R{h_a}) + uᵀ ⊙ G,   R{∂b_a} = (M ⊙ w)ᵀ r + u ⊙ Σ_b s M,
        R{gh_a} = r F + (s M) (uᵀ ⊙ W_a + wᵀ ⊙ R{W_a}),

    G and F as in `MLPPoint._backward_tail`: two products where the generic layer takes
    four (R{gz_a}ᵀ h_a, gz_aᵀ R{h_a}, R{gz_a} W_a and gz_a R{W_a}).
    """

    def __init__(
        self,
        point: MLPPoint,
        layers: Sequence[_HessianLayer],
        empty_like: Callable[[str, Tensor], Tensor],
    ) -> None:
        assert point.tail_adjoint is not None, "the base point's backward() takes one cotangent"
        self.a = a = len(layers) - 2
        self.ms, self.g, self.m_bar = point.tail_adjoint
        m_w, self.f = point.tail_fixed()
        self.m_w_t = m_w.t()
        self.layer, self.out_layer = layers[a], layers[a + 1]
        self.w_t = self.out_layer.w.t()  # (H, 1)
        self.s = self.out_layer.gz  # (B, 1)
        self.y = empty_like("r h + s R{h}", point.h[a])

    def apply(self, v: Sequence[Tensor], out: Sequence[Tensor], lam: float) -> None:
        a, layer = self.a, self.layer
        u_t, dw, db, o_w, o_b = v[2 * a + 2].t(), v[2 * a], v[2 * a + 1], out[2 * a], out[2 * a + 1]
        r = self.out_layer.r_g
        y = torch.mul(r, layer.h, out=self.y)
        if self.f is not None:  # a > 0
            y.addcmul_(self.s, layer.rh_in)
            t = torch.mul(layer.w, u_t, out=o_w)  # o_w's slot holds uᵀ ⊙ W_a + wᵀ ⊙ R{W_a}
            t.addcmul_(dw, self.w_t)
            torch.mm(self.ms, t, out=layer.rh_in).addcmul_(r, self.f)  # R{gh_a}, where R{h_a} was
        torch.addmm(dw, self.m_w_t, y, beta=lam, out=o_w).addcmul_(self.g, u_t)
        torch.addmv(db, self.m_w_t, r[:, 0], beta=lam, out=o_b).addcmul_(self.m_bar, u_t[:, 0])
