"""`damped`: CG on H + (λ + μ)I with an adaptive shift μ ≥ 0 per member (the paper's
future work: λ chosen as training goes), by a Levenberg–Marquardt-style rule:

- on non-positive curvature pᵀ(H + (λ + μ)I)p ≤ 0, raise μ by |pᵀAp/pᵀp| + λ (so the
  curvature along p becomes λ > 0) and restart that member's solve from x = 0 with the
  products left;
- after a solve that met none, shrink μ by `DECAY` (to 0 once below 1e-3·λ), back
  towards the paper's λ.

μ is part of the learner's saved state, so a resumed run continues with the same
shifts. The system it solves, H + λ_eff I, is stated in its `lam_eff` stat.
"""

from __future__ import annotations

from typing import ClassVar

import torch

from stackarena.agents.solvers.base import Scalars, Solution, Solver, System, Tensor
from stackarena.agents.solvers.cg import Restart, conjugate_gradient

DECAY = 0.5  # μ ← DECAY·μ after a solve with no non-positive curvature
FLOOR = 1e-3  # μ below FLOOR·λ is 0
MIN_MARGIN = 1e-3  # the restart margin where λ = 0


class Damped(Solver):
    name: ClassVar[str] = "damped"
    curvature: ClassVar[str] = "hessian"
    summary: ClassVar[str] = (
        "CG on H + (λ+μ)I, μ raised on non-positive curvature and decayed after (adaptive λ)"
    )

    def initial_state(self, members: int, lam: float) -> dict[str, Tensor]:
        return {"shift": torch.zeros(members, dtype=torch.float64)}

    def solve(self, system: System, state: dict[str, Tensor]) -> Solution:
        s = Scalars(system.b)
        mu = state["shift"].to(torch.float64)
        start = s.vector(mu)
        margin = max(system.lam, MIN_MARGIN)
        solution, shift = conjugate_gradient(
            system.operator(self.curvature),
            system.b,
            system.iters,
            system.tol,
            shift=start,
            restart=Restart(margin),
            lam=system.lam,
            blocks=(system.block("r"), system.block("p")),
        )
        met = solution.stats["nonpositive"] > 0
        raised = s.tensor(shift, torch.float64).to(mu.device)  # μ, without λ
        decayed = torch.where(raised * DECAY < FLOOR * system.lam, 0.0, raised * DECAY)
        new_mu = torch.where(met.to(mu.device), raised, decayed)
        return Solution(solution.out, solution.stats, {"shift": new_mu.cpu()})
