"""Running a registered solver on the leader's system, and measuring how good its
solution is (the residuals against its own system and against H + λI)."""

from __future__ import annotations

import torch

from stackarena.agents.solvers import solver
from stackarena.agents.solvers.base import Operator, Scalars, Solution, Solver, System, Tensor


def solve(
    name: str,
    system: System,
    state: dict[str, Tensor],
    check: bool,
    split: int | None = None,
) -> tuple[Tensor | None, dict[str, Tensor], dict[str, Tensor]]:
    """Run solver `name` on `system`; returns (out(x), its stats, its new state).

    The stats hold the solver's own (`residual_estimate`: its recursive residual) and,
    where `check`, the measured ones: the operators' out(v) then holds v itself in its
    first `split` columns (all of them where `split` is None), so that x is at hand, and
    the residuals against the system the solver solves (`residual_own`) and against
    H + λI (`residual_true`) take one product each, the Rayleigh quotient bᵀHb/‖b‖²
    (`rayleigh`) one more. Unchecked updates leave those three out."""
    part = solver(name)
    solution = part.solve(system, state)
    found = dict(solution.stats)
    found["residual_estimate"] = found.pop("residual_own")
    found["solver_iterations"] = found.pop("iterations")
    if check:
        found.update(_check(part, system, solution, split))
    return solution.out, found, solution.state


def _check(
    part: Solver, system: System, solution: Solution, split: int | None
) -> dict[str, Tensor]:
    b = system.b
    s = Scalars(b)
    b_norm = torch.linalg.vector_norm(b, dim=1)
    safe = torch.where(b_norm > 0, b_norm, 1.0)
    x = torch.zeros_like(b) if solution.out is None else solution.out[:, : split or b.shape[1]]
    hessian: Operator = system.operator("hessian")
    hx = hessian(x.contiguous())[0].clone()
    extra = (solution.stats["lam_eff"] - system.lam).to(b.dtype).unsqueeze(1)
    if part.curvature == "hessian":
        own = hx + extra * x
    else:
        own = system.operator(part.curvature)(x.contiguous())[0] + extra * x
    hb = hessian(b.clone())[0]
    rayleigh = torch.as_tensor(s.dots(b, hb), dtype=b.dtype) / (safe * safe) - system.lam
    return {
        "residual_own": torch.linalg.vector_norm(own - b, dim=1) / safe,
        "residual_true": torch.linalg.vector_norm(hx - b, dim=1) / safe,
        "rayleigh": rayleigh,
    }
