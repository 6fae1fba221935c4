"""`gauss-newton`: CG on G + λI, G = J_Fᵀ [∂²f_F/∂a_F²]₊ J_F the generalized Gauss–Newton
part of the follower's Hessian (Martens 2010): each sample's d×d action Hessian of the
follower's loss projected onto the PSD cone, seen through the follower's actor Jacobian
J_F. G is PSD, so for λ > 0 the system is positive definite and CG never truncates; it
is a different system from H + λI (the paper's), and the `residual_true` diagnostic
says how far its solution is from that one's.
"""

from __future__ import annotations

from typing import ClassVar

import torch

from stackarena.agents.solvers.base import Tensor
from stackarena.agents.solvers.cg import ConjugateGradient


def psd_part(curvature: Tensor) -> Tensor:
    """Each (…, d, d) symmetric matrix projected onto the PSD cone (negative eigenvalues
    set to 0); for d = 1, max(c, 0)."""
    if curvature.shape[-1] == 1:
        return curvature.clamp(min=0.0)
    values, vectors = torch.linalg.eigh(curvature)
    return (vectors * values.clamp(min=0.0).unsqueeze(-2)) @ vectors.transpose(-1, -2)


class GaussNewton(ConjugateGradient):
    """The paper's CG, on the Gauss–Newton curvature instead of the Hessian."""

    name: ClassVar[str] = "gauss-newton"
    curvature: ClassVar[str] = "gauss-newton"
    summary: ClassVar[str] = (
        "CG on the PSD Gauss–Newton part of the follower's curvature + λI (never truncates)"
    )
