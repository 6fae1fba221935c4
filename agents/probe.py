"""The Stackelberg term at one checkpoint, measured densely (small networks only).

For a few replay batches of a run's saved state: the follower's Hessian H of its own
loss, materialized (one row per Hessian-vector product), its spectrum (λ_min, λ_max, how
many eigenvalues lie below −λ), the Rayleigh quotient bᵀHb/‖b‖² of the right-hand side
b = ∇θF f_L, and each registered solver's x — run with the run's own budget, tolerance
and saved solver state — against the exact dense solves of the system it says it
solves and of the paper's H + λI (relative residual and cosine). This is how a
researcher sees what the Stackelberg term is doing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from stackarena.agents.maddpg import MADDPG
from stackarena.agents.solvers import SOLVERS, solver
from stackarena.agents.solvers.base import System
from stackarena.agents.solvers.gauss_newton import psd_part
from stackarena.agents.stackelberg import flat

Tensor = torch.Tensor
MAX_PARAMETERS = 20_000  # the follower's parameters a dense probe takes (N² float64s)


@dataclass(frozen=True)
class Spectrum:
    batch: int
    parameters: int
    lam: float
    lam_min: float
    lam_max: float
    below_minus_lam: int  # eigenvalues of H below −λ: H + λI is indefinite along them
    rayleigh: float  # bᵀHb / ‖b‖²
    eigenvalues: np.ndarray


@dataclass(frozen=True)
class SolverRow:
    batch: int
    solver: str
    lam_eff: float
    iterations: float
    truncated: bool
    residual_own: float  # ‖A_own x − b‖/‖b‖, A_own the system the solver says it solves
    residual_true: float  # ‖(H + λI) x − b‖/‖b‖
    cosine_own: float  # cos(x, A_own⁻¹ b)
    cosine_true: float  # cos(x, (H + λI)⁻¹ b)


def _cosine(a: Tensor, b: Tensor) -> float:
    norms = float(torch.linalg.vector_norm(a) * torch.linalg.vector_norm(b))
    return float(a @ b) / norms if norms > 0 else float("nan")


def _residual(a: Tensor, x: Tensor, b: Tensor) -> float:
    return float(torch.linalg.vector_norm(a @ x - b) / torch.linalg.vector_norm(b))


def _rows_of(output: Tensor, params: Sequence[Tensor], n_rows: int, chunk: int = 256) -> Tensor:
    """d⟨e_i, output⟩/dθ for every i < n_rows (output flat, a graph to θ): (n_rows, N)."""
    rows = []
    eye = torch.eye(n_rows, dtype=output.dtype)
    for start in range(0, n_rows, chunk):
        block = eye[start : start + chunk]
        grads = torch.autograd.grad(output, params, block, retain_graph=True, is_grads_batched=True)
        rows.append(torch.cat([g.reshape(block.shape[0], -1) for g in grads], dim=1))
    return torch.cat(rows)


def dense_system(
    learner: MADDPG, batch: dict[str, Tensor], leader: int
) -> tuple[Tensor, Tensor, Tensor]:
    """(H, G, b) of member 0 at a batch, float64: the follower's Hessian of its loss, its
    Gauss–Newton part J_Fᵀ [∂²f_F/∂a²]₊ J_F, and b = ∇θF f_L."""
    follower = 1 - leader
    critic, actors = learner.critic, learner.actors
    state, obs = batch["state"], (batch["obs0"], batch["obs1"])
    sign_l = -1.0 if leader == 0 else 1.0
    params = list(actors[follower].parameters())
    with torch.enable_grad():
        acts = [actors[0](obs[0]), actors[1](obs[1])]
        j = critic(state, acts[0], acts[1]).mean(-1).sum()
        grad_ff = flat(torch.autograd.grad(-sign_l * j, params, create_graph=True))[0]
        b = flat(torch.autograd.grad(sign_l * j, params, retain_graph=True))[0].detach()
        h = _rows_of(grad_ff, params, grad_ff.numel()).detach()
        a_f = acts[follower]
        jac = _rows_of(a_f.reshape(-1), params, a_f.numel()).detach()  # (B·d, N)
        action = a_f.detach().requires_grad_(True)
        inputs = [acts[0].detach(), acts[1].detach()]
        inputs[follower] = action
        q = critic(state, *inputs)
        (g,) = torch.autograd.grad(q.sum(), action, create_graph=True)
        q_aa = torch.stack(
            [torch.autograd.grad(g[..., i].sum(), action, retain_graph=True)[0]
             for i in range(g.shape[-1])], dim=-2,
        )  # fmt: skip
    batch_size, d = a_f.shape[1], a_f.shape[2]
    c_plus = psd_part(q_aa.detach()[0] * (-sign_l / batch_size))  # (B, d, d)
    jb = jac.view(batch_size, d, -1)
    gn = torch.einsum("bin,bij,bjm->nm", jb, c_plus, jb)
    return (h + h.T) / 2, gn, b


def _operator_maker(a: Tensor) -> Any:
    """A `System` curvature maker of a dense symmetric A (out(v) = v: the solver's x)."""
    return lambda: lambda v: (v @ a, v.clone())


def probe(
    learner: MADDPG, batches: list[dict[str, Tensor]], leader: int
) -> tuple[list[Spectrum], list[SolverRow]]:
    """The dense probe of member 0 of `learner` (float64) at each batch ((1, B, ·))."""
    c = learner.config
    lam = c.lam_mean  # the shift the learner applies (λ/B where λ is read on the summed loss)
    n = sum(p[0].numel() for p in learner.actors[1 - leader].parameters())
    if n > MAX_PARAMETERS:
        raise ValueError(
            f"the follower has {n} parameters; a dense probe takes at most {MAX_PARAMETERS} "
            "(small networks)"
        )
    learner.critic.double()
    for actor in learner.actors:
        actor.double()
    spectra, rows = [], []
    for i, batch in enumerate(batches):
        h, gn, b = dense_system(learner, {k: v.double() for k, v in batch.items()}, leader)
        eye = torch.eye(h.shape[0], dtype=h.dtype)
        values = torch.linalg.eigvalsh(h)
        spectra.append(
            Spectrum(
                i, n, lam, float(values[0]), float(values[-1]), int((values < -lam).sum()),
                float(b @ h @ b / (b @ b)), values.numpy(),
            )
        )  # fmt: skip
        true_a = h + lam * eye
        x_true = torch.linalg.solve(true_a, b)
        for name in SOLVERS:
            part = solver(name)
            curvature = {"hessian": h, "gauss-newton": gn}

            system = System(
                b.unsqueeze(0), lam, c.cg_iters, c.cg_tol,
                {k: _operator_maker(m + lam * eye) for k, m in curvature.items()},
            )  # fmt: skip
            state = {k: v[:1].clone() for k, v in learner.solver_state.items()}
            if not state:
                state = part.initial_state(1, lam)
            found = part.solve(system, state)
            x = torch.zeros_like(b) if found.out is None else found.out[0]
            lam_eff = float(found.stats["lam_eff"][0])
            own_a = curvature[part.curvature] + lam_eff * eye
            x_own = torch.linalg.solve(own_a, b)
            rows.append(
                SolverRow(
                    i, name, lam_eff, float(found.stats["iterations"][0]),
                    bool(found.stats["truncated"][0]), _residual(own_a, x, b),
                    _residual(true_a, x, b), _cosine(x, x_own), _cosine(x, x_true),
                )
            )  # fmt: skip
    return spectra, rows


def sample_batches(
    saved: dict[str, Any], batch_size: int, count: int, seed: int = 0
) -> list[dict[str, Tensor]]:
    """`count` replay batches from a saved member state's buffer ((1, B, ·) tensors)."""
    arrays = saved["buffer"]["arrays"]
    size = int(saved["buffer"]["size"])
    if size < 1:
        raise ValueError("the saved replay buffer is empty")
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        idx = torch.from_numpy(rng.integers(0, size, batch_size))
        out.append({k: a[idx].unsqueeze(0) for k, a in arrays.items()})
    return out
