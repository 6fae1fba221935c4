"""The regularized total derivative of the leader (the paper's Stackelberg update).

Minimization convention: the leader's loss f_L, the follower's f_F. The leader's
gradient is

    g_L = ∇θL f_L − ∇θL(∇θF f_F · x),   where (∇²θF f_F + λI) x = ∇θF f_L,

x solved by matrix-free conjugate gradient on Hessian-vector products. λI regularizes
the Hessian of the follower's own loss, whichever player leads. λ → 0 gives the exact
total derivative, λ → ∞ the plain gradient ∇θL f_L.

Two implementations:

- `total_derivative`: any pair of differentiable losses, by double backward. Used for
  checks and small problems.
- `critic_game_gradients`: the MADDPG game J = mean_b Q(s_b, μ1(o1_b), μ2(o2_b)), where
  f_1 = −J and f_2 = J. The action dimensions are small, so the per-sample action
  derivatives of Q (first and second order) are formed once, and the follower's
  Hessian-vector products go through the follower's actor alone: its Hessian of J is
  that of the surrogate mean_b [q_b·a_b + ½ Δa_bᵀ Q_aa,b Δa_b] (Δa = a − a.detach()),
  which has the same first and second derivatives at the current parameters.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from stackarena.agents.mlp_calculus import MLPPoint, linear_layers
from stackarena.agents.networks import Actor, Critic

Tensor = torch.Tensor
Params = Sequence[Tensor]


@dataclass(frozen=True)
class CGResult:
    """Solution of A x = b and how the solve went."""

    x: torch.Tensor
    iterations: int
    residual: float  # ‖b − A x‖ / ‖b‖ (recursive residual; 0 when b = 0)
    min_curvature: float  # smallest pᵀAp / pᵀp seen; ≤ 0 means A is not positive definite


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int, tol: float = 1e-10
) -> CGResult:
    """Solve A x = b for a symmetric A given as `matvec`, from x = 0.

    Stops after `iters` iterations, when ‖r‖ ≤ tol·‖b‖, or when pᵀAp ≤ 0 (A is not
    positive definite along p: the step would not be a descent step).
    """
    x = torch.zeros_like(b)
    r = b.clone()
    p = r.clone()
    rs = float(r @ r)
    b_norm = math.sqrt(rs)
    min_curvature = math.inf
    done = 0
    for _ in range(iters):
        if math.sqrt(rs) <= tol * b_norm or b_norm == 0.0:
            break
        ap = matvec(p)
        p_ap = float(p @ ap)
        min_curvature = min(min_curvature, p_ap / float(p @ p))
        if p_ap <= 0.0:
            break
        alpha = rs / p_ap
        x.add_(p, alpha=alpha)
        r.add_(ap, alpha=-alpha)
        rs_new = float(r @ r)
        p = r + (rs_new / rs) * p
        rs = rs_new
        done += 1
    residual = math.sqrt(rs) / b_norm if b_norm > 0 else 0.0
    return CGResult(x, done, residual, min_curvature)


def flat(tensors: Sequence[torch.Tensor]) -> torch.Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


def unflat(vector: torch.Tensor, like: Params) -> list[torch.Tensor]:
    out, i = [], 0
    for t in like:
        n = t.numel()
        out.append(vector[i : i + n].view_as(t))
        i += n
    return out


def diagnostics(cg: CGResult, direct: torch.Tensor, implicit: torch.Tensor) -> dict[str, float]:
    direct_norm = float(direct.norm())
    implicit_norm = float(implicit.norm())
    return {
        "cg_iterations": float(cg.iterations),
        "cg_residual": cg.residual,
        "cg_min_curvature": cg.min_curvature if math.isfinite(cg.min_curvature) else 0.0,
        "cg_nonpositive": float(cg.min_curvature <= 0.0),
        "direct_grad_norm": direct_norm,
        "implicit_norm": implicit_norm,
        "implicit_ratio": implicit_norm / direct_norm if direct_norm > 0 else 0.0,
    }


def total_derivative(
    leader_loss: torch.Tensor,
    follower_loss: torch.Tensor,
    leader_params: Params,
    follower_params: Params,
    lam: float,
    cg_iters: int,
    cg_tol: float = 1e-10,
) -> tuple[list[torch.Tensor], dict[str, float]]:
    """g_L for two arbitrary losses (graphs built from both parameter sets)."""
    grad_ff = torch.autograd.grad(follower_loss, follower_params, create_graph=True)
    grad_ff_flat = flat(grad_ff)
    b = flat(torch.autograd.grad(leader_loss, follower_params, retain_graph=True)).detach()

    def matvec(v: torch.Tensor) -> torch.Tensor:
        hv = torch.autograd.grad(grad_ff_flat, follower_params, v, retain_graph=True)
        return flat(hv).detach() + lam * v

    cg = conjugate_gradient(matvec, b, cg_iters, cg_tol)
    direct = flat(torch.autograd.grad(leader_loss, leader_params, retain_graph=True))
    mixed = torch.autograd.grad(
        grad_ff_flat, leader_params, cg.x, retain_graph=True, allow_unused=True
    )
    implicit = flat(
        [torch.zeros_like(p) if m is None else m for p, m in zip(leader_params, mixed, strict=True)]
    )
    grads = direct - implicit
    return unflat(grads.detach(), leader_params), diagnostics(cg, direct, implicit)


@dataclass
class ActionDerivatives:
    """Per-sample derivatives of Q(s, a1, a2) with respect to the actions."""

    q: tuple[Tensor, Tensor]  # ∂Q/∂a_i, (B, d_i)
    q_ff: Tensor  # [b, i, k] = ∂²Q/∂a_F,i ∂a_F,k, (B, d_F, d_F)
    q_lf: Tensor  # [b, i, k] = ∂²Q/∂a_L,i ∂a_F,k, (B, d_L, d_F)


@torch.no_grad()
def action_derivatives(
    critic: Critic, state: Tensor, actions: tuple[Tensor, Tensor], leader: int
) -> ActionDerivatives:
    """First derivatives of Q in both actions, second derivatives in the follower's.

    One backward pass for ∂Q/∂x, then one R-pass per follower action dimension, all
    dimensions at once along a leading axis.
    """
    follower = 1 - leader
    batch, ds = state.shape
    d0, d1 = actions[0].shape[1], actions[1].shape[1]
    x = torch.cat((state, actions[0], actions[1]), dim=-1)
    point = MLPPoint(linear_layers(critic.net), critic.activation, x)
    ones = torch.ones(batch, 1, dtype=x.dtype, device=x.device)
    _, gx = point.backward(ones, need_input=True, need_params=False)
    assert gx is not None
    cols = (slice(ds, ds + d0), slice(ds + d0, ds + d0 + d1))
    d_f = (d0, d1)[follower]
    directions = torch.zeros(d_f, batch, x.shape[1], dtype=x.dtype, device=x.device)
    for k in range(d_f):
        directions[k, :, cols[follower].start + k] = 1.0
    rf = point.r_forward(d_input=directions)
    _, r_gx = point.r_backward(rf, None, need_params=False, need_input=True)
    assert r_gx is not None  # (d_F, B, in): row k is ∂(∂Q/∂x)/∂a_F,k
    return ActionDerivatives(
        q=(gx[:, cols[0]], gx[:, cols[1]]),
        q_ff=r_gx[:, :, cols[follower]].permute(1, 2, 0),
        q_lf=r_gx[:, :, cols[leader]].permute(1, 2, 0),
    )


def _actor_point(actor: Actor, obs: Tensor) -> MLPPoint:
    return MLPPoint(linear_layers(actor.net), actor.activation, obs, "tanh", actor.act_limit)


@torch.no_grad()
def critic_game_gradients(
    critic: Critic,
    actors: tuple[Actor, Actor],
    state: Tensor,
    obs: tuple[Tensor, Tensor],
    leader: int,
    lam: float,
    cg_iters: int,
    cg_tol: float = 1e-10,
) -> tuple[tuple[list[Tensor], list[Tensor]], dict[str, float]]:
    """Both players' descent gradients in the MADDPG game with `leader` leading.

    J = mean_b Q(s, μ1(o1), μ2(o2)); player 0 (the paper's player 1) maximizes J. The
    leader's gradient is the regularized total derivative, the follower's the plain
    gradient of its own loss. Returns ((grads of actor 0, grads of actor 1), metrics),
    each list in `parameters()` order.
    """
    follower = 1 - leader
    sign_l = -1.0 if leader == 0 else 1.0  # f_L = sign_l · J, f_F = −sign_l · J
    batch = state.shape[0]
    points = (_actor_point(actors[0], obs[0]), _actor_point(actors[1], obs[1]))
    deriv = action_derivatives(critic, state, (points[0].output, points[1].output), leader)
    point_l, point_f = points[leader], points[follower]

    # ∇θF J, and Hessian-vector products of J through the follower's actor: the
    # objective's curvature in a_F is Q_FF, its slope q_F (module doc).
    grad_j_f, _ = point_f.backward(deriv.q[follower] / batch)

    def hessian_j_f(v: Tensor) -> Tensor:
        dv = unflat(v, grad_j_f)
        rf = point_f.r_forward(dv)
        r_g = torch.einsum("bik,bk->bi", deriv.q_ff, rf.output) / batch
        hv, _ = point_f.r_backward(rf, r_g, dv)
        return flat(hv)

    # (∇²θF f_F + λI) x = ∇θF f_L, with ∇²θF f_F = −sign_l ∇²θF J, ∇θF f_L = sign_l ∇θF J.
    cg = conjugate_gradient(
        lambda v: (-sign_l) * hessian_j_f(v) + lam * v,
        sign_l * flat(grad_j_f),
        cg_iters,
        cg_tol,
    )
    # g_L = sign_l (∇θL J + ∇θLθF J x): ∇θLθF J x = J_Lᵀ Q_LF (J_F x) / B, so both parts
    # are backward passes through the leader's actor, with cotangents q_L and Q_LF u.
    u = point_f.r_forward(unflat(cg.x, grad_j_f)).output
    scale = sign_l / batch
    direct = flat(point_l.backward(deriv.q[leader])[0]) * scale
    implicit_cot = torch.einsum("bik,bk->bi", deriv.q_lf, u)
    implicit = flat(point_l.backward(implicit_cot)[0]) * scale
    grads_l = unflat(direct + implicit, _like(point_l))
    grads_f = [(-sign_l) * g for g in grad_j_f]
    metrics = diagnostics(cg, direct, implicit)
    ordered = (grads_l, grads_f) if leader == 0 else (grads_f, grads_l)
    return ordered, metrics


def _like(point: MLPPoint) -> list[Tensor]:
    return [t for w, b in point.layers for t in (w, b)]
