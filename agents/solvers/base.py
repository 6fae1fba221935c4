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

Per-member scalars (dot products, step sizes, masks) live in a `Scalars` seam: numpy
arrays on the host, where each torch operation on a (K,) tensor would cost more than
the arithmetic (a CPU with few members), (K,) tensors on the device otherwise. The
solvers are written once against it.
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
    """Per-member scalar arithmetic for the solvers, on the host (numpy) or beside the
    vectors (torch): the same steps, and the same numbers up to rounding."""

    def __init__(self, like: Tensor) -> None:
        self.members, self.dtype, self.device = like.shape[0], like.dtype, like.device
        self.host = like.device.type == "cpu" and like.shape[0] <= HOST_MEMBERS
        self.xp: Any = np if self.host else torch

    def dots(self, a: Tensor, b: Tensor) -> Vector:
        """Each member's dot product of two (K, N) blocks' rows. On a CPU one BLAS dot
        per row (a batched product of vectors is 6× slower at K = 8); on a GPU one
        reduction."""
        if self.host:
            return np.array([float(torch.dot(x, y)) for x, y in zip(a, b, strict=True)])
        if a.is_cuda:
            return torch.linalg.vecdot(a, b, dim=1)
        return torch.stack([torch.dot(x, y) for x, y in zip(a, b, strict=True)])

    def full(self, value: float) -> Vector:
        if self.host:
            return np.full(self.members, value, dtype=np.float64)
        return torch.full((self.members,), value, dtype=self.dtype, device=self.device)

    def column(self, s: Vector) -> Tensor:
        """(K, 1) tensor of scalars, to scale each member's row of a (K, N) block."""
        if self.host:
            return torch.from_numpy(np.asarray(s, dtype=np.float64)).to(self.dtype).unsqueeze(1)
        return s.to(self.dtype).unsqueeze(1)

    def tensor(self, s: Vector) -> Tensor:
        """(K,) tensor of the solver's dtype, beside the vectors (the stats returned)."""
        if self.host:
            return torch.as_tensor(np.asarray(s, dtype=np.float64), dtype=self.dtype)
        return torch.as_tensor(s, device=self.device).to(self.dtype)

    def where(self, mask: Vector, a: Vector, b: Vector | float) -> Vector:
        return self.xp.where(mask, a, b)

    def minimum(self, a: Vector, b: Vector) -> Vector:
        return self.xp.minimum(a, b)

    def sqrt(self, a: Vector) -> Vector:
        return self.xp.sqrt(a)

    def abs(self, a: Vector) -> Vector:
        return self.xp.abs(a)

    def safe(self, a: Vector) -> Vector:
        """`a` where it is non-zero, 1 elsewhere: a denominator that is never 0."""
        return self.xp.where(a != 0, a, 1.0)

    def any(self, mask: Vector) -> bool:
        return bool(mask.any())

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
    _built: dict[str, Operator] = field(default_factory=dict)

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
    return {k: s.tensor(v) for k, v in values.items()}
