"""First and second derivatives of a population of small MLPs at one point, by hand.

The Stackelberg update needs, at the current parameters, Hessian-vector products of
the follower's objective through its actor, a Jacobian-vector product of that actor,
and per-sample action derivatives of the critic. Autograd's double backward builds
these from generic graphs; for an MLP they are a handful of matrix products each
(Pearlmutter's R-operator: a forward pass of directional derivatives, then a backward
pass of their adjoints), which this module spells out. `tests/test_stackelberg.py`
checks every product against torch.func's materialized Jacobians and Hessians.

Every tensor carries a leading member axis K: a population of K independent MLPs of
one architecture (K = 1 for a single run: the same code). An MLP here, per member:
h_0 = x; z_i = h_{i-1} W_iᵀ + b_i; h_i = σ_i(z_i), with σ_i the hidden activation and
σ_L the output map (`tanh`: c·tanh, or the identity). Layer i's weights are (K, out,
in), its biases (K, out), its activations (K, B, features). The products are batched
over the members (`baddbmm`, broadcast `matmul`): one call for the whole population,
which is what makes a population cheaper than its members one at a time where the
networks are small and each call's overhead dominates.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

Tensor = torch.Tensor
Layers = Sequence[tuple[Tensor, Tensor]]  # (W (K, out, in), b (K, out)) per layer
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


def _t(a: Tensor) -> Tensor:
    return a.transpose(-1, -2)


def _times(a: Tensor, d: Tensor | None) -> Tensor:
    return a if d is None else a * d


def _affine(b: Tensor, x: Tensor, w: Tensor) -> Tensor:
    """x Wᵀ + b per member: (K, B, in) → (K, B, out)."""
    return torch.baddbmm(b.unsqueeze(1), x, _t(w))


def _outer(a: Tensor, h: Tensor, out: Tensor | None = None) -> Tensor:
    """Σ_b aᵀ h per member, (..., K, B, O) and (K, B, I) → (..., K, O, I), into `out`
    where given. Each leading index of `a` is one batched product: a broadcast product
    would first copy h for every one of them."""
    if a.dim() == 3:
        return torch.bmm(_t(a), h, out=out)
    result = a.new_empty(*a.shape[:-2], a.shape[-1], h.shape[-1]) if out is None else out
    for a_j, out_j in zip(a, result, strict=True):
        _outer(a_j, h, out_j)
    return result


def _product(a: Tensor, w: Tensor) -> Tensor:
    """a W per member, (..., K, B, O) and (K, O, I) → (..., K, B, I), one batched product
    per leading index of `a` (as `_outer`)."""
    if a.dim() == 3:
        return torch.bmm(a, w)
    return torch.stack([_product(a_j, w) for a_j in a])


class MLPPoint:
    """A population's forward pass at fixed parameters and inputs, and its derivatives.

    The backward pass takes leading batch dimensions beyond (K, B, features) (e.g. one
    per cotangent). Parameter gradients come in the order (W_1, b_1, W_2, ...), each with
    the member axis (and any leading cotangent axes) in front.
    """

    def __init__(
        self,
        layers: Layers,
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
            z = _affine(b, self.h[-1], w)
            name, scale = (output, output_scale) if i == last else (activation, 1.0)
            h, d1, d2 = _derivatives(name, z, scale)
            self.h.append(h)
            self.d1.append(d1)
            self.d2.append(d2)
        self._gz: list[Tensor | None] = []
        self._gh: list[Tensor | None] = []
        n = len(self.layers)
        # One output unit over a piecewise-linear last hidden layer a (a ReLU actor with a
        # 1-D action): layer a's adjoint is (s w) ⊙ M for the output's adjoint s, the output
        # row w and M = σ'(z_a), and its products factor (see `backward`).
        self.rank_one = (
            n > 1
            and self.layers[-1][0].shape[1] == 1
            and self.d1[-2] is not None
            and self.d2[-2] is None
        )
        self._tail_fixed: tuple[Tensor, Tensor | None] | None = None
        self.tail_adjoint: tuple[Tensor, Tensor, Tensor] | None = None

    @property
    def output(self) -> Tensor:
        return self.h[-1]

    def tail_fixed(self) -> tuple[Tensor, Tensor | None]:
        """M ⊙ w, (K, B, H), and F = (M ⊙ w) W_a, (K, B, H_in) (None where a is the first
        layer) of a rank-one tail: they do not depend on the cotangent."""
        if self._tail_fixed is None:
            a = len(self.layers) - 2
            mask = self.d1[a]
            assert mask is not None
            m_w = mask * self.layers[a + 1][0]
            self._tail_fixed = (m_w, m_w @ self.layers[a][0] if a > 0 else None)
        return self._tail_fixed

    def parameters_like(self) -> list[Tensor]:
        """The parameters in gradient order (W_1, b_1, W_2, ...): shapes to flatten by."""
        return [t for w, b in self.layers for t in (w, b)]

    def backward(self, g_out: Tensor, out: Sequence[Tensor] | None = None) -> list[Tensor]:
        """Parameter gradients of ⟨g_out, output⟩ (per member, summed over samples),
        written into `out` where given (e.g. views of one block of rows).

        With one cotangent ((K, B, out)) the adjoints are kept for `ParameterHessian`:
        that `g_out` is its base point."""
        n = len(self.layers)
        slots: Sequence[Tensor | None] = [None] * (2 * n) if out is None else out
        gz: list[Tensor | None] = [None] * n  # a rank-one tail's layer a keeps None: its
        gh: list[Tensor | None] = [None] * n + [g_out]  # factors are in `tail_adjoint`
        grads: list[Tensor] = [g_out] * (2 * n)
        g = g_out
        for i in reversed(range(n)):
            if self.rank_one and i == n - 2:  # with s = gz_{a+1}: gz_a = (s w) ⊙ M
                s = gz[i + 1]
                w = self.layers[i + 1][0]  # (K, 1, H)
                mask = self.d1[i]
                assert s is not None and mask is not None
                sm = s * mask
                g_fixed = _outer(sm, self.h[i])  # G = (s M)ᵀ h_a: ∂W_a = wᵀ ⊙ G
                m_bar = sm.sum(-2)
                grads[2 * i] = torch.mul(g_fixed, _t(w), out=slots[2 * i])
                grads[2 * i + 1] = torch.mul(m_bar, w[..., 0, :], out=slots[2 * i + 1])
                if g_out.dim() == 3:
                    self.tail_adjoint = (sm, g_fixed, m_bar)
                if i > 0:
                    f = self.tail_fixed()[1]
                    assert f is not None
                    g = s * f  # gh_a = gz_a W_a = s F
                    gh[i] = g
                continue
            gz[i] = z = _times(g, self.d1[i])
            grads[2 * i] = _outer(z, self.h[i], slots[2 * i])
            grads[2 * i + 1] = torch.sum(z, -2, out=slots[2 * i + 1])
            if i > 0 and not (self.rank_one and i == n - 1):  # (the tail needs no s w)
                g = _product(z, self.layers[i][0])
                gh[i] = g
        if g_out.dim() == 3:
            self._gz, self._gh = gz, gh
        return grads

    def adjoint(self, i: int) -> Tensor:
        """∂/∂z_i of the last single-cotangent `backward` (not kept for a rank-one
        tail's layer a, whose factors are `tail_adjoint`)."""
        gz = self._gz[i]
        assert gz is not None, "call backward() with one cotangent first"
        return gz

    def curvature(self) -> list[Tensor | None]:
        """σ''(z_i) ⊙ ∂/∂h_i of the last single-cotangent `backward` (None where σ'' = 0)."""
        assert self._gz, "call backward() with one cotangent first"
        return [
            None if d2 is None or gh is None else gh * d2
            for d2, gh in zip(self.d2, self._gh[1:], strict=True)
        ]


def input_derivatives(
    layers: Layers,
    activation: str,
    x: Tensor,
    cols: slice,
    axes: slice | None = None,
    bound: float | None = None,
) -> tuple[Tensor, Tensor | None]:
    """∂q/∂x_c, (K, B, C), and ∂²q/∂x_a ∂x_c, (A, K, B, C), of a scalar MLP f's output map
    q = f (`bound` None) or q = R·tanh(f/R) (`bound` R) for the input columns c in `cols`
    and the input axes a in `axes`, a part of `cols` (None: the first derivatives alone,
    and None for the second).

    One forward pass that carries the derivatives along the A axes beside it (along an
    axis, R{z_1} is a column of W_1), then one backward pass of the adjoint and of its
    derivatives, R{gz_i} = R{gh_i} ⊙ σ' + gh_i ⊙ σ'' ⊙ R{z_i}. f itself is formed only
    for a bounded output, whose chain rule is q' ∂f and q' ∂²f + q'' ∂f ∂fᵀ.
    """
    assert len(layers) > 1, "input_derivatives needs a hidden layer"
    w, b = layers[0]
    z = _affine(b, x, w)
    # R{z_1} along each axis, (A, K, 1, H): broadcast over the batch
    rz = None if axes is None else w[:, :, axes].permute(2, 0, 1).unsqueeze(2)
    hidden: list[tuple[Tensor | None, Tensor | None, Tensor | None]] = []  # σ', σ'', R{z}
    f: Tensor | None = None  # the MLP's output, formed for a bounded output map only
    for i in range(1, len(layers)):
        h, d1, d2 = _derivatives(activation, z, second=rz is not None)
        hidden.append((d1, d2, rz))
        if i == len(layers) - 1:  # the last hidden layer feeds only f
            f = None if bound is None else _affine(layers[-1][1], h, layers[-1][0])
            break
        w, b = layers[i]
        z = _affine(b, h, w)
        if rz is not None:
            rz = _times(rz, d1) @ _t(w)
    gh: Tensor = layers[-1][0]  # ∂f/∂h of the last hidden layer, (K, 1, H); its R{} is 0
    r_gh: Tensor | None = None
    for i in reversed(range(len(hidden))):
        d1, d2, rz = hidden[i]
        gz = _times(gh, d1)
        r_gz = _times(r_gh, d1) if r_gh is not None else None
        if d2 is not None and rz is not None:
            curvature = gh * d2
            r_gz = curvature * rz if r_gz is None else r_gz + curvature * rz
        w = layers[i][0] if i > 0 else layers[0][0][:, :, cols]
        gh = gz @ w
        r_gh = None if r_gz is None else r_gz @ w
    if r_gh is None and axes is not None:  # piecewise-linear: no second derivatives
        r_gh = gh.new_zeros(axes.stop - axes.start, *gh.shape)
    if f is None or bound is None:
        return gh, r_gh
    return _bounded_output(f, bound, gh, r_gh, cols, axes)


def _bounded_output(
    f: Tensor, bound: float, gf: Tensor, r_gf: Tensor | None, cols: slice, axes: slice | None
) -> tuple[Tensor, Tensor | None]:
    """`input_derivatives` of q = R·tanh(f/R) from f, (K, B, 1), and f's: q' = 1 − t² and
    q'' = −(2/R) t q' for t = tanh(f/R)."""
    t = torch.tanh(f / bound)
    d1 = torch.rsub(t * t, 1.0)  # (K, B, 1)
    gq = gf * d1
    if r_gf is None or axes is None:
        return gq, None
    assert cols.start <= axes.start and axes.stop <= cols.stop, "axes must lie in cols"
    g_axes = gf[..., axes.start - cols.start : axes.stop - cols.start]  # ∂f/∂x_a, (K, B, A)
    d2 = (t * d1).mul_(-2.0 / bound)
    r_gq = r_gf * d1 + (d2 * g_axes).permute(2, 0, 1).unsqueeze(-1) * gf
    return gq, r_gq


class ParameterHessian:
    """(H + λI) v for the Hessian H in the parameters of ⟨g, f(θ)⟩ + ½ Σ_b δf_bᵀ C_b δf_b
    at one point, per member (g the last `backward`'s `g_out`, C the per-sample output
    curvature, (K, B, d, d)), and the output's directional derivative J v with it.

    What does not depend on v is taken once per point: the transposes, the scratch
    buffers (R{h_i} in place of R{z_i} where a piecewise-linear layer needs R{z_i} no
    more; R{gh_i} in place of R{h_i}), and the views of the last direction and output
    lists (a solver applies one direction updated in place), so that `apply` runs its
    products and allocates nothing.

    One output unit over a piecewise-linear last hidden layer (a ReLU actor with a 1-D
    action, as in the cartpoles) has a rank-one tail: that layer's adjoints are its 0/1
    slope scaled per sample, and its products factor (`_RankOneTail`: two products of
    the layer's size in the backward pass instead of four)."""

    def __init__(self, point: MLPPoint, out_curvature: Tensor, lam: float) -> None:
        self.point, self.lam = point, lam
        self.curvature = curvature = point.curvature()
        # R{gz} of the output layer is K R{z}, K = σ' C σ' + diag(σ'' g) per sample.
        k, d1 = out_curvature, point.d1[-1]
        if d1 is not None:
            k = d1.unsqueeze(-1) * k * d1.unsqueeze(-2)
        if curvature[-1] is not None:
            k = k + torch.diag_embed(curvature[-1])
        self.k = k
        self._k1 = k.squeeze(-1) if k.shape[-1] == 1 else None  # 1-D output: a product is a mul
        self.tail = _RankOneTail(point) if point.rank_one else None
        n, h = len(point.layers), point.h
        self.w_t = [_t(w) for w, _ in point.layers]
        self.rz = [torch.empty_like(h[i + 1]) for i in range(n)]
        self.rh: list[Tensor | None] = [None]  # R{h_0} = 0: the input does not move
        for i in range(n):
            shared = point.d1[i] is None or (curvature[i] is None and i < n - 1)
            self.rh.append(self.rz[i] if shared else torch.empty_like(self.rz[i]))
        self.r_out = torch.empty_like(h[-1])  # R{gz} of the output layer
        # R{gz_i} lives in R{h_{i+1}}'s buffer (the output layer's in its own)
        self.rg = [*self.rh[1:n], self.r_out]
        self.rg_t = [_t(t) for t in self.rg if t is not None]  # (none is: R{h_0} is not in rg)
        d = k.shape[-1]  # per-sample (d, d) · (d, 1) products as one batch of K·B
        self._k_flat = k.reshape(-1, d, d)
        self._rz_col, self._r_out_col = (t.view(-1, d, 1) for t in (self.rz[-1], self.r_out))
        last_a = n - 2 if self.tail is not None else None
        self.adj = [point.adjoint(i) if 0 < i != last_a else None for i in range(n)]
        self.adj_t = [None if a is None else _t(a) for a in self.adj]
        self._v: tuple[Sequence[Tensor], _Direction] | None = None
        self._own_out: list[Tensor] | None = None  # where `apply` is given no `out`

    def _direction(self, v: Sequence[Tensor]) -> _Direction:
        if self._v is None or self._v[0] is not v:
            self._v = (v, _Direction(v, self.tail))
        return self._v[1]

    def apply(
        self, v: Sequence[Tensor], out: Sequence[Tensor] | None = None
    ) -> tuple[list[Tensor], Tensor]:
        """(H + λI) v as a per-parameter list (W_1, b_1, W_2, ...), and J v. `out`, where
        given, are the tensors to write the products to (e.g. views of one flat row per
        member); both results are overwritten by the next `apply`."""
        p, lam, n = self.point, self.lam, len(self.point.layers)
        d = self._direction(v)
        if out is None:
            if self._own_out is None:
                self._own_out = [torch.empty_like(t) for t in v]
            out = self._own_out
        slots = list(out)
        rz, rh = self.rz, self.rh
        for i in range(n):
            z = torch.baddbmm(d.b_row[i], p.h[i], d.w_t[i], out=rz[i])
            previous = rh[i]
            if previous is not None:
                z.baddbmm_(previous, self.w_t[i])
            d1, r_h = p.d1[i], rh[i + 1]
            if d1 is not None:
                torch.mul(z, d1, out=r_h) if r_h is not z else z.mul_(d1)
        jv = rh[-1]
        assert jv is not None
        # R{gz} of the output layer
        if self._k1 is not None:
            r_g = torch.mul(self._k1, rz[-1], out=self.r_out)
        else:
            torch.bmm(self._k_flat, self._rz_col, out=self._r_out_col)  # per sample
            r_g = self.r_out
        tail = self.tail
        for i in reversed(range(n)):
            if tail is not None and i == n - 2:  # r_g is still R{gz} of the output layer
                r_g = tail.apply(d, rh[i], r_g, slots, lam)  # R{gh_a}, in R{h_a}'s buffer
                continue
            if i < n - 1:  # R{gz_i} = R{gh_{i+1}} ⊙ σ' + gh_{i+1} ⊙ σ'' ⊙ R{z_i}, in place
                d1 = p.d1[i]
                if d1 is not None:
                    r_g.mul_(d1)
                curvature = self.curvature[i]
                if curvature is not None:
                    r_g.addcmul_(curvature, rz[i])
            # R{∂W_i} = gz_iᵀ R{h_i} + R{gz_i}ᵀ h_i; R{∂b_i} = Σ_b R{gz_i}; + λ v.
            o_w = torch.baddbmm(d.w[i], self.rg_t[i], p.h[i], beta=lam, out=slots[2 * i])
            r_h, adj, adj_t = rh[i], self.adj[i], self.adj_t[i]
            if r_h is not None and adj_t is not None:  # (layers above the input)
                o_w.baddbmm_(adj_t, r_h)
            torch.sum(r_g, -2, out=slots[2 * i + 1]).add_(d.b[i], alpha=lam)
            if adj is not None and not (tail is not None and i == n - 1):
                assert r_h is not None  # R{gh_i} = gz_i R{W_i} + R{gz_i} W_i, in R{h_i}'s
                r_g = torch.bmm(adj, d.w[i], out=r_h).baddbmm_(r_g, p.layers[i][0])
        return slots, jv


class _Direction:
    """The views of a direction v (W_1, b_1, ...) that `ParameterHessian.apply` takes:
    each W transposed, each b as a row to broadcast over the batch, and the tail's."""

    def __init__(self, v: Sequence[Tensor], tail: _RankOneTail | None) -> None:
        self.w, self.b = list(v[0::2]), list(v[1::2])
        self.w_t = [_t(w) for w in self.w]
        self.b_row = [b.unsqueeze(1) for b in self.b]
        if tail is not None:
            u = self.w[tail.a + 1]  # the output row's direction, (K, 1, H)
            self.u_t, self.u_row = _t(u), u[:, 0]
            self.b_col = self.b[tail.a].unsqueeze(-1)


class _RankOneTail:
    """The last hidden layer a of a rank-one tail in `ParameterHessian`.

    With r = R{gz_o} and s = gz_o (K, B, 1), the output row w and its direction u, and
    M the slope of h_{a+1}: R{gz_a} = (r w + s u) ⊙ M, so that

        R{∂W_a} = (M ⊙ w)ᵀ (r h_a + s R{h_a}) + uᵀ ⊙ G,   R{∂b_a} = (M ⊙ w)ᵀ r + u ⊙ Σ_b s M,
        R{gh_a} = r F + (s M) (uᵀ ⊙ W_a + wᵀ ⊙ R{W_a}),

    with G = (s M)ᵀ h_a and F = (M ⊙ w) W_a fixed at this point: two products where
    the generic layer takes four (R{gz_a}ᵀ h_a, gz_aᵀ R{h_a}, R{gz_a} W_a, gz_a R{W_a}).
    """

    def __init__(self, point: MLPPoint) -> None:
        assert point.tail_adjoint is not None, "the base point's backward() takes one cotangent"
        self.a = a = len(point.layers) - 2
        self.h = point.h[a]
        self.w_a = point.layers[a][0]  # (K, H, H_in)
        self.w_t = _t(point.layers[a + 1][0])  # (K, H, 1)
        self.s = point.adjoint(a + 1)  # (K, B, 1)
        # s M (K, B, H), G (K, H, H_in), Σ_b s M (K, H): from the base point's backward
        self.ms, self.g, self.m_bar = point.tail_adjoint
        m_w, self.f = point.tail_fixed()  # F: (K, B, H_in)
        self.m_w_t = _t(m_w)  # (K, H, B)
        self.y = torch.empty_like(self.h)
        self._out: tuple[Tensor, Tensor] | None = None

    def apply(
        self, d: _Direction, r_h: Tensor | None, r: Tensor, out: list[Tensor], lam: float
    ) -> Tensor:
        """Layer a's (H + λI) v into `out`; returns R{gh_a}, written into `r_h` (r where
        a is the first layer)."""
        a = self.a
        dw, o_w = d.w[a], out[2 * a]
        y = torch.mul(r, self.h, out=self.y)
        r_gh = r
        if r_h is not None and self.f is not None:  # a > 0
            y.addcmul_(self.s, r_h)
            t = torch.mul(self.w_a, d.u_t, out=o_w)  # o_w holds uᵀ ⊙ W_a + wᵀ ⊙ R{W_a} first
            t.addcmul_(dw, self.w_t)
            r_gh = torch.bmm(self.ms, t, out=r_h).addcmul_(r, self.f)  # where R{h_a} was
        torch.baddbmm(dw, self.m_w_t, y, beta=lam, out=o_w).addcmul_(d.u_t, self.g)
        if self._out is None or self._out[0] is not out[2 * a + 1]:
            self._out = (out[2 * a + 1], out[2 * a + 1].unsqueeze(-1))
        torch.baddbmm(d.b_col, self.m_w_t, r, beta=lam, out=self._out[1])
        out[2 * a + 1].addcmul_(d.u_row, self.m_bar)
        return r_gh
