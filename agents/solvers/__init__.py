"""Solvers of the Stackelberg system (∇²θF f_F + λI) x = ∇θF f_L, as registered parts.

One module per solver, one entry in `SOLVERS`; the config's `solver` key picks one (a
grid axis like any key). Adding one is a `Solver` subclass and its entry
(`tests/test_solvers.py::test_a_new_solver_is_one_class_and_one_entry`).

| name | system solved | on non-positive curvature |
| --- | --- | --- |
| `cg-reference` | H + λI (the paper's CG, as its co-author runs it) | reports it, goes on |
| `cg` | H + λI | stops: x is the partial sum (not the paper's) |
| `minres` | H + λI | reports it, goes on (indefinite systems) |
| `damped` | H + (λ + μ)I, μ adaptive | raises μ and restarts |
| `gauss-newton` | G + λI, G the PSD Gauss–Newton part | cannot meet it (λ > 0) |

`DIAGNOSTICS` are the per-update numbers every solve reports (`update/<name>`), which
reports read from here.

This module imports no torch (configs check a solver's name against `SOLVERS`): each
entry is the "module:Class" of its solver, imported when first used; `solve.py` runs
one and measures its residuals.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

SOLVERS: dict[str, str] = {
    "cg": "stackarena.agents.solvers.cg:ConjugateGradient",
    "cg-reference": "stackarena.agents.solvers.cg:ReferenceConjugateGradient",
    "minres": "stackarena.agents.solvers.minres:Minres",
    "damped": "stackarena.agents.solvers.damped:Damped",
    "gauss-newton": "stackarena.agents.solvers.gauss_newton:GaussNewton",
}


def solver(name: str) -> Any:
    """An instance of the registered solver `name` (a `base.Solver`)."""
    try:
        module, cls = SOLVERS[name].split(":")
    except KeyError:
        known = ", ".join(SOLVERS)
        raise ValueError(f"unknown solver {name!r}; known: {known}") from None
    return getattr(importlib.import_module(module), cls)()


@dataclass(frozen=True)
class Diagnostic:
    """One per-update number of the leader's solve, as reports show it."""

    name: str  # stored as update/<name>
    label: str  # axis and column label
    flag_above: float | None = None  # a setting whose median lies above this is flagged
    share: bool = False  # a 0/1 per update: its mean is a share of updates
    # also shown: the share of log intervals whose mean is at most this (flagged below 95%)
    within: float | None = None
    spread: bool = False  # also shown: its 10th and 90th percentiles over log intervals


DIAGNOSTICS: tuple[Diagnostic, ...] = (
    Diagnostic("solver_iterations", "solver products per update"),
    Diagnostic("truncated", "updates truncated at non-positive curvature", 0.05, share=True),
    Diagnostic("nonpositive", "updates that met non-positive curvature", share=True),
    Diagnostic("residual_estimate", "solver's residual estimate"),
    Diagnostic("residual_own", "residual, own system", 0.1, within=0.1),
    Diagnostic("residual_true", "residual against H + λI"),
    Diagnostic("rayleigh", "bᵀHb / ‖b‖²"),
    Diagnostic("lam_eff", "λ_eff"),
    Diagnostic("implicit_ratio", "implicit / direct norm", spread=True),
)
# Every stat a solve may report (`update/<name>`): the DIAGNOSTICS and the solver's own.
STAT_NAMES = (
    *(d.name for d in DIAGNOSTICS if d.name != "implicit_ratio"),
    "nonpositive_at",
    "min_curvature",
    "restarts",
)
# The names the first releases stored for cg's stats: reports read them as these.
LEGACY_NAMES = {"cg_residual": "residual_estimate", "cg_nonpositive": "truncated"}
