"""What every solver of the Stackelberg system is: a small function of matrix-vector
products that returns its stats beside the solution (Krylov.jl's habit).

The system is, per member k of a population, (C_k + λ_k I) x_k = b_k, with C the
follower's curvature: its Hessian H (the paper's system) or a PSD surrogate (the
Gauss–Newton part of H). A solver never sees C itself: it gets an `Operator`, which
maps a (K, N) block of directions v to ((C + λI) v, out(v)), where out is linear and
chosen by the caller — v itself when the caller wants x, or a linear image of v such as
J_F v when the fast path needs only J_F x. Every solver builds its answer as a linear
combination of the vectors it applies the operator to, so it returns out(x) whatever
out is, and one interface serves both.

Per-member scalars (dot products, step sizes, masks) live in a `Scalars` seam: on the
host, where each torch operation on a (K,) tensor would cost more than the arithmetic (a
CPU with few members), numpy arrays, or numpy scalars for one member (a one-element
array costs about 1 µs an operation, a scalar a tenth of that); (K,) tensors on the
device otherwise. The solvers are written once against it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch

Tensor = torch.Tensor
Operator = Callable[[Tensor], tuple[Tensor, Tensor]]  # v (K, N) → ((C + λI) v, out(v))
Vector = Any  # per-member scalars: a (K,) numpy array (host) or tensor (device)

HOST_MEMBERS = 2  # up to this many members on a CPU, per-member scalars live on the host


class Scalars:
    """Per-member scalar arithmetic for the solvers, on the host (numpy arrays; numpy
    scalars for one member) or beside the vectors (torch): the same steps, and the same
    numbers up to rounding."""

    def __init__(self, like: Tensor) -> None:
        self.members, self.dtype, self.device = like.shape[0], like.dtype, like.device
        self.host = like.device.type == "cpu" and like.shape[0] <= HOST_MEMBERS
        self.scalar = self.host and self.members == 1  # one member: numpy scalars
        self.xp: Any = np if self.host else torch
        self._rows: dict[int, tuple[Tensor, Tensor]] = {}  # one member: block → its row

    def _row(self, block: Tensor) -> Tensor:
        """A one-member block's row as a 1-D view, taken once per block and solve (the
        solvers take dot products of the same few blocks at every step)."""
        kept = self._rows.get(id(block))
        if kept is None or kept[0] is not block:
            kept = self._rows[id(block)] = (block, block.view(-1))
        return kept[1]

    def dots(self, a: Tensor, b: Tensor) -> Vector:
        """Each member's dot product of two (K, N) blocks' rows. On a CPU one BLAS dot
        per row (a batched product of vectors is 6× slower at K = 8); on a GPU one
        reduction."""
        if self.scalar:  # the block is the row
            return np.float64(float(torch.dot(self._row(a), self._row(b))))
        if self.host:
            return np.array([float(torch.dot(x, y)) for x, y in zip(a, b, strict=True)])
        if a.is_cuda:
            return torch.linalg.vecdot(a, b, dim=1)
        return torch.stack([torch.dot(x, y) for x, y in zip(a, b, strict=True)])

    def add(self, y: Tensor, a: Vector, x: Tensor, out: Tensor | None = None) -> Tensor:
        """y + a_k x_k for each member's row k of (K, N) blocks, into `out` (y itself:
        in place; None: a new block). On the host each row is one BLAS axpy with a
        Python float (a (K, 1) tensor of scalars costs a conversion and a broadcast)."""
        if self.scalar:
            return torch.add(y, x, alpha=float(a), out=out)
        if not self.host:
            return torch.addcmul(y, self.column(a), x, out=out)
        out = torch.empty_like(y) if out is None else out
        for k in range(self.members):
            torch.add(y[k], x[k], alpha=float(a[k]), out=out[k])
        return out

    def scaled(self, x: Tensor, a: Vector, out: Tensor | None = None) -> Tensor:
        """a_k x_k for each member's row k, into `out` (None: a new block)."""
        if self.scalar:
            return torch.mul(x, float(a), out=out)
        if not self.host:
            return torch.mul(x, self.column(a), out=out)
        out = torch.empty_like(x) if out is None else out
        for k in range(self.members):
            torch.mul(x[k], float(a[k]), out=out[k])
        return out

    def full(self, value: float) -> Vector:
        if self.scalar:
            return np.float64(value)
        if self.host:
            return np.full(self.members, value, dtype=np.float64)
        return torch.full((self.members,), value, dtype=self.dtype, device=self.device)

    def vector(self, t: Tensor) -> Vector:
        """Per-member scalars from a (K,) tensor (e.g. a solver's saved state)."""
        if self.scalar:
            return np.float64(float(t[0]))
        if self.host:
            return t.detach().cpu().to(torch.float64).numpy()
        return t.to(self.device)

    def column(self, s: Vector) -> Tensor:
        """(K, 1) tensor of scalars, to scale each member's row of a (K, N) block."""
        if self.host:
            host = np.asarray(s, dtype=np.float64).reshape(-1)
            return torch.from_numpy(host).to(self.dtype).unsqueeze(1)
        return s.to(self.dtype).unsqueeze(1)

    def tensor(self, s: Vector, dtype: torch.dtype | None = None) -> Tensor:
        """(K,) tensor beside the vectors, of the solver's dtype unless `dtype` says."""
        dtype = dtype or self.dtype
        if self.host:
            return torch.as_tensor(np.asarray(s, dtype=np.float64).reshape(-1), dtype=dtype)
        return torch.as_tensor(s, device=self.device).to(dtype)

    def where(self, mask: Vector, a: Vector, b: Vector | float) -> Vector:
        if self.scalar:
            return np.float64(a if mask else b)
        return self.xp.where(mask, a, b)

    def minimum(self, a: Vector, b: Vector) -> Vector:
        if self.scalar:
            return a if a <= b or a != a else b  # a NaN wins, as in np.minimum
        return self.xp.minimum(a, b)

    def sqrt(self, a: Vector) -> Vector:
        return self.xp.sqrt(a)

    def abs(self, a: Vector) -> Vector:
        return self.xp.abs(a)

    def safe(self, a: Vector) -> Vector:
        """`a` where it is non-zero, 1 elsewhere: a denominator that is never 0."""
        if self.scalar:
            return a if a != 0 else np.float64(1.0)
        return self.xp.where(a != 0, a, 1.0)

    def any(self, mask: Vector) -> bool:
        return bool(mask) if self.scalar else bool(mask.any())

    def rows(self, mask: Vector) -> Tensor:
        """(K, 1) boolean column of `mask`, to select members' rows of a block."""
        return self.column(mask) != 0


@dataclass
class System:
    """The system a leader update asks a solver for, per member: b, λ, the budget, and
    the operators of the curvatures the caller can apply (built on first use)."""

    b: Tensor  # (K, N)
    lam: float
    iters: int  # the budget of operator products
    tol: float  # stop where the residual estimate is ≤ tol·‖b‖
    curvatures: dict[str, Callable[[], Operator]]  # "hessian", "gauss-newton": makers
    # scratch(name): a (K, N) block shaped as b that the solver may overwrite, the same
    # one for a name through the solve (a caller may keep them from one solve to the next:
    # fresh blocks of the parameters' size each update cost page faults and cache misses)
    scratch: Callable[[str], Tensor] | None = None
    _built: dict[str, Operator] = field(default_factory=dict)
    _blocks: dict[str, Tensor] = field(default_factory=dict)

    def block(self, name: str) -> Tensor:
        """The solver's scratch block `name` (its contents undefined)."""
        kept = self._blocks.get(name)
        if kept is None:
            make = self.scratch
            kept = self._blocks[name] = torch.empty_like(self.b) if make is None else make(name)
        return kept

    def operator(self, curvature: str) -> Operator:
        """(C + λI) for the curvature named, C the follower's Hessian or its Gauss–Newton
        part."""
        if curvature not in self._built:
            if curvature not in self.curvatures:
                raise ValueError(f"this system has no {curvature!r} curvature")
            self._built[curvature] = self.curvatures[curvature]()
        return self._built[curvature]


@dataclass(frozen=True)
class Solution:
    """out(x) and how each member's solve went ((K,) each, the solver's dtype).

    `stats` holds at least `iterations` (operator products), `nonpositive` (1 where the
    solver met a direction p with pᵀAp ≤ 0), `nonpositive_at` (the product at which it
    first did, 0: never), `truncated` (1 where the solve stopped short because of it:
    its x is partial), `residual_own` (the solver's estimate of ‖b − A x‖/‖b‖ for the
    system it solves), `min_curvature` (the smallest pᵀAp/pᵀp it saw; 0 where none)
    and `lam_eff` (the shift of the system it solved: λ, or λ plus its damping)."""

    out: Tensor | None  # (K, M): out(x); None where no product was taken (x = 0)
    stats: dict[str, Tensor]
    state: dict[str, Tensor] = field(default_factory=dict)  # the solver's state after it


class Solver:
    """A registered solver of the Stackelberg system (one module each, an entry in
    `SOLVERS`). Subclasses set `name`, `curvature` and `summary`, and define `solve`;
    one with state across updates (an adaptive shift) also defines `initial_state`."""

    name: ClassVar[str]
    curvature: ClassVar[str] = "hessian"  # the operator it applies: "hessian", "gauss-newton"
    summary: ClassVar[str]  # one line for the README, --help and reports

    def initial_state(self, members: int, lam: float) -> dict[str, Tensor]:
        """Per-member state carried across updates ((K,) tensors), saved in checkpoints."""
        return {}

    def solve(self, system: System, state: dict[str, Tensor]) -> Solution:
        raise NotImplementedError


def stats(
    s: Scalars,
    iterations: Vector,
    nonpositive_at: Vector,
    truncated: Vector,
    residual: Vector,
    min_curvature: Vector,
    lam_eff: Vector,
    **extra: Vector,
) -> dict[str, Tensor]:
    """A solver's stats as the (K,) tensors `Solution` holds."""
    values = {
        "iterations": iterations,
        "nonpositive": nonpositive_at > 0,
        "nonpositive_at": nonpositive_at,
        "truncated": truncated,
        "residual_own": residual,
        "min_curvature": s.where(min_curvature < np.inf, min_curvature, 0.0),
        "lam_eff": lam_eff,
        **extra,
    }
    if not s.host:
        return {k: s.tensor(v) for k, v in values.items()}
    # on the host: one conversion for them all, a row each
    rows = np.array([np.asarray(v, dtype=np.float64).reshape(-1) for v in values.values()])
    return dict(zip(values, torch.as_tensor(rows, dtype=s.dtype).unbind(0), strict=True))
