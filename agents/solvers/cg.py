"""Conjugate gradient on (H + λI) x = b, two registered solvers:

- `cg-reference`: the paper's CG as its co-author's public code runs it (x₀ = 0, up to
  `cg_iters` steps, α = rᵀr / pᵀAp with no test of pᵀAp's sign, stop once rᵀr falls
  below an absolute 1e-18). It goes on through non-positive curvature (reporting it),
  and on the indefinite systems of real games matches the exact solve.
- `cg`: CG with a non-positive-curvature stop: where pᵀ(H + λI)p ≤ 0 it stops and keeps
  the partial sum (x = 0 where that is the first direction). Not the paper's: the two
  agree to every digit where the curvature stays positive, and differ exactly where it
  does not. The default of earlier releases, kept under its name so that stored runs
  keep their meaning.

`conjugate_gradient` is the one CG of StackArena: `damped` runs it with a shift that it
raises and restarts on, `gauss-newton` on a PSD curvature, `cg-reference` through
negative curvature.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from stackarena.agents.solvers.base import (
    Operator,
    Scalars,
    Solution,
    Solver,
    System,
    Tensor,
    Vector,
    stats,
)


@dataclass(frozen=True)
class Restart:
    """On non-positive curvature, raise the member's shift by |pᵀAp/pᵀp| + `margin` and
    restart its solve from x = 0 with the budget left (instead of stopping)."""

    margin: float


def conjugate_gradient(
    op: Operator,
    b: Tensor,
    iters: int,
    tol: float,
    shift: Vector | None = None,
    restart: Restart | None = None,
    lam: float = 0.0,
    blocks: tuple[Tensor, Tensor] | None = None,
    through: bool = False,
    abs_tol: float | None = None,
) -> tuple[Solution, Vector]:
    """Solve (A_k + shift_k I) x_k = b_k per member from x = 0, A the operator's; returns
    out(x) with the stats, and the final shifts.

    A member stops after `iters` products, when ‖r‖ ≤ tol·‖b‖ (rᵀr < `abs_tol` where
    given, in place of the relative test), or at pᵀAp ≤ 0 (unless `restart`, or
    `through`: then it steps on with α = rᵀr / pᵀAp whatever its sign, and stops only
    at an exact pᵀAp = 0); a stopped member's step size is 0 from then on, so its x and
    r stay as they were. `lam` is the shift the operator already holds (reported in `lam_eff`
    beside the extra shift). x = Σ αₖ pₖ, each pₖ a vector the operator was applied to, so out(x) =
    Σ αₖ out(pₖ) whatever linear map out is. `blocks`: where r and p go after the first
    step (`System.block`; new blocks where None)."""
    s = Scalars(b)
    shift = s.full(0.0) if shift is None else shift
    x: Tensor | None = None
    r, p = b, b  # r₀ = p₀ = b, only read: the first step writes r and p to their blocks
    r_block, p_block = blocks if blocks is not None else (None, None)
    rs0 = s.dots(b, b)
    rs, pp = rs0, rs0
    b_norm = s.sqrt(rs0)
    stop = (tol * b_norm) ** 2 if abs_tol is None else s.full(abs_tol)
    active = b_norm > 0
    min_curvature, products, first_bad = s.full(float("inf")), s.full(0.0), s.full(0.0)
    truncated, restarts, since = s.full(0.0) > 0, s.full(0.0), s.full(0.0)
    for step in range(1, iters + 1):
        if not s.any(active):
            break
        ap, out_p = op(p)
        if s.any(shift != 0):
            ap = s.add(ap, shift, p)  # (not in place: the operator's buffer)
        products = products + active
        p_ap = s.dots(p, ap)
        curvature = p_ap / s.safe(pp)
        min_curvature = s.where(active, s.minimum(min_curvature, curvature), min_curvature)
        bad = active & (p_ap <= 0)
        first_bad = s.where(bad & (first_bad == 0), float(step), first_bad)
        if through:  # the co-author's CG: no sign test, only an exact zero stops it
            bad = active & (p_ap == 0)
        going = active & ~bad
        since = s.where(bad, 0.0, since + going)  # steps since the last restart
        if s.any(bad):
            if restart is None:
                truncated = truncated | bad
                active = going
            else:  # raise the shift and start again from x = 0: r = b (and p = b below)
                shift = s.where(bad, shift + s.abs(curvature) + restart.margin, shift)
                restarts = restarts + bad
                rows = s.rows(bad)
                r = torch.where(rows, b, r)
                if x is not None:
                    x = torch.where(rows, 0.0, x)
                rs = s.where(bad, rs0, rs)
        alpha = s.where(going, rs / s.safe(p_ap), 0.0)
        x = s.scaled(out_p, alpha) if x is None else s.add(x, alpha, out_p, out=x)
        r = s.add(r, -alpha, ap, out=r_block if r is b else r)
        rs_new = s.where(going, s.dots(r, r), rs)
        if step < iters:  # the next direction (none after the last product)
            beta = s.where(going, rs_new / s.safe(rs), 0.0)  # 0 where restarted: p = r = b
            p = s.add(r, beta, p, out=p_block if p is b else p)
            pp = s.where(going, rs_new + beta * beta * pp, s.where(bad, rs0, pp))
        rs = rs_new
        active = active & (rs > stop)
    if restart is not None:  # restarted with no step left: x = 0, the plain gradient
        truncated = (restarts > 0) & (since == 0)
    residual = s.where(b_norm > 0, s.sqrt(rs) / s.safe(b_norm), 0.0)
    found = stats(
        s,
        products,
        first_bad,
        truncated,
        residual,
        min_curvature,
        shift + lam,
        restarts=restarts,
    )
    return Solution(x, found), shift


class ConjugateGradient(Solver):
    name: ClassVar[str] = "cg"
    curvature: ClassVar[str] = "hessian"
    summary: ClassVar[str] = (
        "CG on H + λI with a non-positive-curvature stop (keeps the partial sum)"
    )
    through: ClassVar[bool] = False  # step on through non-positive curvature
    abs_tol: ClassVar[float | None] = None  # stop at rᵀr below it (None: cg_tol·‖b‖)

    def solve(self, system: System, state: dict[str, Tensor]) -> Solution:
        solution, _ = conjugate_gradient(
            system.operator(self.curvature),
            system.b,
            system.iters,
            system.tol,
            lam=system.lam,
            blocks=(system.block("r"), system.block("p")),
            through=self.through,
            abs_tol=self.abs_tol,
        )
        return solution


class ReferenceConjugateGradient(ConjugateGradient):
    """The co-author's CG (Zheng et al.'s Stackelberg actor-critic, after Schäfer's CGD
    utilities): no curvature guard, an absolute stop on rᵀr. It never truncates; where
    it meets pᵀAp ≤ 0 its stats say so (`nonpositive`, `nonpositive_at`) and it steps
    on. `cg_tol` does not apply: its stop is the code's, 1e-18 on rᵀr."""

    name: ClassVar[str] = "cg-reference"
    curvature: ClassVar[str] = "hessian"
    summary: ClassVar[str] = (
        "the paper's CG as its co-author's code runs it: no curvature guard, goes on"
    )
    through: ClassVar[bool] = True
    abs_tol: ClassVar[float | None] = 1e-18  # the code's stop: rᵀr below it
