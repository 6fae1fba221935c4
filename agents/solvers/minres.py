"""`minres`: MINRES (Paige & Saunders 1975) on the symmetric, possibly indefinite system
(H + λI) x = b itself. It minimizes ‖b − (H + λI)x‖ over the Krylov space, so it needs
no positive definiteness and never stops at non-positive curvature; it reports it
(a Lanczos direction v with vᵀ(H + λI)v ≤ 0, as Liu & Roosta 2022 detect it).
"""

from __future__ import annotations

from typing import ClassVar

from stackarena.agents.solvers.base import Scalars, Solution, Solver, System, Tensor, stats


def minres(system: System) -> Solution:
    """MINRES per member (SciPy's recurrences, no preconditioner, x₀ = 0). The iterate
    x = Σ φₖ wₖ, each w a combination of Lanczos vectors v the operator was applied to,
    so out(x) is built from the out(v)."""
    op, b = system.operator("hessian"), system.b
    s = Scalars(b)
    beta1 = s.sqrt(s.dots(b, b))
    active = beta1 > 0
    beta, oldb, dbar, epsln, phibar = beta1, s.full(0.0), s.full(0.0), s.full(0.0), beta1
    cs, sn = s.full(-1.0), s.full(0.0)
    y, r1, r2 = b, b, b  # only read: the Lanczos vectors go to three scratch blocks
    v_block = system.block("v")
    x: Tensor | None = None
    w: Tensor | None = None
    w2: Tensor | None = None
    products, first_bad = s.full(0.0), s.full(0.0)
    min_curvature = s.full(float("inf"))
    for step in range(1, system.iters + 1):
        if not s.any(active):
            break
        v = s.scaled(y, s.where(active, 1.0 / s.safe(beta), 0.0), out=v_block)  # unit
        av, out_v = op(v)  # (av: the operator's buffer, not to be written)
        # y ← av − (β/β_old) r1 into r1's block (r1 is not needed after; b is only read)
        target = r1 if r1 is not b else system.block("y" if r2 is b else "y2")
        y = s.add(av, -s.where(active & (step > 1), beta / s.safe(oldb), 0.0), r1, out=target)
        alfa = s.dots(v, y)
        y = s.add(y, -s.where(active, alfa / s.safe(beta), 0.0), r2, out=y)
        r1, r2 = r2, y
        products = products + active
        min_curvature = s.where(active, s.minimum(min_curvature, alfa), min_curvature)
        first_bad = s.where(active & (alfa <= 0) & (first_bad == 0), float(step), first_bad)
        beta_new = s.sqrt(s.dots(y, y))
        oldeps = epsln
        delta = cs * dbar + sn * alfa
        gbar = sn * dbar - cs * alfa
        gamma = s.sqrt(gbar * gbar + beta_new * beta_new)
        gamma = s.where(gamma > 0, gamma, 1e-300)
        new_cs, new_sn = gbar / gamma, beta_new / gamma
        phi = new_cs * phibar
        denom = s.where(active, 1.0 / gamma, 0.0)
        # w = (v − ε w₁ − δ w₂)/γ over the out images, and x += φ w
        w_new = s.scaled(out_v, denom)
        if w2 is not None:
            w_new = s.add(w_new, -oldeps * denom, w2, out=w_new)
        if w is not None:
            w_new = s.add(w_new, -delta * denom, w, out=w_new)
        w2, w = w, w_new
        step_size = s.where(active, phi, 0.0)
        x = s.scaled(w_new, step_size) if x is None else s.add(x, step_size, w_new, out=x)
        epsln = s.where(active, sn * beta_new, epsln)
        dbar = s.where(active, -cs * beta_new, dbar)
        cs, sn = s.where(active, new_cs, cs), s.where(active, new_sn, sn)
        phibar = s.where(active, new_sn * phibar, phibar)
        oldb, beta = s.where(active, beta, oldb), s.where(active, beta_new, beta)
        active = active & (phibar > system.tol * beta1) & (beta_new > 0)
    residual = s.where(beta1 > 0, phibar / s.safe(beta1), 0.0)
    never = s.full(0.0) > 0  # MINRES does not stop at non-positive curvature
    found = stats(s, products, first_bad, never, residual, min_curvature, s.full(system.lam))
    return Solution(x, found)


class Minres(Solver):
    name: ClassVar[str] = "minres"
    curvature: ClassVar[str] = "hessian"
    summary: ClassVar[str] = (
        "MINRES on the indefinite H + λI itself; non-positive curvature reported, no stop"
    )

    def solve(self, system: System, state: dict[str, Tensor]) -> Solution:
        return minres(system)
