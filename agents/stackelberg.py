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
  `plain_game_gradients` takes the same passes without the implicit term: MADDPG's
  update, so that the two learners differ by the Stackelberg term alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from stackarena.agents.mlp_calculus import (
    MLPPoint,
    ParameterHessian,
    input_derivatives,
    linear_layers,
)
from stackarena.agents.networks import ACTIVATIONS, Actor, Critic

Tensor = torch.Tensor
Params = Sequence[Tensor]


@dataclass(frozen=True)
class CGResult:
    """Solution of A x = b and how the solve went."""

    x: torch.Tensor  # empty where the caller did not ask for it
    iterations: int
    residual: float  # ‖b − A x‖ / ‖b‖ (recursive residual; 0 when b = 0)
    min_curvature: float  # smallest pᵀAp / pᵀp seen; ≤ 0 means A is not positive definite


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor],
    b: torch.Tensor,
    iters: int,
    tol: float = 1e-10,
    on_step: Callable[[float], object] | None = None,
    solution: bool = True,
    buffers: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> CGResult:
    """Solve A x = b for a symmetric A given as `matvec`, from x = 0.

    Stops after `iters` iterations, when ‖r‖ ≤ tol·‖b‖, or when pᵀAp ≤ 0 (A is not
    positive definite along p: the step would not be a descent step). x = Σ αₖ pₖ:
    `on_step(αₖ)` follows each step taken along the last `matvec`'s direction, so that
    callers can accumulate any linear image of x (e.g. J x from the J p of each product)
    and skip x itself (`solution=False`: `x` is then empty). `matvec` may return the
    same buffer each call; `b` is only read. The residuals after the first, and the
    directions after the first, each take one buffer (`buffers`: those two, else new).
    """
    x = torch.zeros_like(b) if solution else b.new_empty(0)
    r_buffer, p_buffer = buffers if buffers is not None else (None, None)
    r = b  # r₀ = b, p₀ = b; the later ones are updated in place
    p = b
    rs = float(b.dot(b))
    pp = rs
    b_norm = math.sqrt(rs)
    min_curvature = math.inf
    done = 0
    while done < iters and b_norm > 0.0 and math.sqrt(rs) > tol * b_norm:
        ap = matvec(p)
        p_ap = float(p.dot(ap))
        min_curvature = min(min_curvature, p_ap / pp)
        if p_ap <= 0.0:
            break
        alpha = rs / p_ap
        if solution:
            x.add_(p, alpha=alpha)
        if on_step is not None:
            on_step(alpha)
        r = torch.add(b, ap, alpha=-alpha, out=r_buffer) if r is b else r.add_(ap, alpha=-alpha)
        rs_new = float(r.dot(r))
        done += 1
        if done < iters:  # the next direction; rₖ₊₁ ⊥ pₖ gives its norm without a product
            beta = rs_new / rs
            p = torch.add(r, p, alpha=beta, out=p_buffer if p is b else p)
            pp = rs_new + beta * beta * pp
        rs = rs_new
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


class Workspace:
    """Buffers of `critic_game_gradients` kept from one call to the next, with their views.

    Shapes are part of each key, so one workspace serves a learner across all its updates
    and allocates (and views) almost nothing after the first. Tensors taken from it are
    overwritten by its next use: the gradients it returns live in it too.
    """

    def __init__(self) -> None:
        self._kept: dict[tuple, Any] = {}

    def _keep(self, key: tuple, make: Callable[[], Any]) -> Any:
        kept = self._kept.get(key)
        if kept is None:
            kept = self._kept[key] = make()
        return kept

    def flat(self, name: str, like: Params) -> tuple[Tensor, list[Tensor]]:
        """A flat buffer for tensors shaped as `like`, and its views shaped as them."""
        buffer, _, views = self.rows(name, 1, like)
        return buffer[0], views

    def rows(self, name: str, rows: int, like: Params) -> tuple[Tensor, list[Tensor], list[Tensor]]:
        """A (rows, N) buffer, views of all rows shaped as `like` ((rows, *shape) each), and
        views of its first row."""

        def make() -> tuple[Tensor, list[Tensor], list[Tensor]]:
            buffer = like[0].new_empty(rows, sum(t.numel() for t in like))
            return buffer, _unflat_rows(buffer, like), unflat(buffer[0], like)

        return self._keep((name, rows, *_signature(like)), make)

    def like(self, name: str, t: Tensor) -> Tensor:
        """A buffer shaped as `t`."""
        return self._keep((name, *_signature([t])), lambda: torch.empty_like(t))


def _signature(like: Params) -> tuple:
    return (like[0].dtype, like[0].device, *(t.shape for t in like))


def diagnostics(cg: CGResult, direct_norm: float, implicit_norm: float) -> dict[str, float]:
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
    metrics = diagnostics(cg, float(direct.norm()), float(implicit.norm()))
    return unflat(grads.detach(), leader_params), metrics


@dataclass
class ActionDerivatives:
    """Per-sample derivatives of Q(s, a1, a2) with respect to the actions."""

    q: tuple[Tensor, Tensor]  # ∂Q/∂a_i, (B, d_i)
    q_ff: Tensor  # [b, i, k] = ∂²Q/∂a_F,i ∂a_F,k, (B, d_F, d_F)
    q_lf: Tensor  # [b, i, k] = ∂²Q/∂a_L,i ∂a_F,k, (B, d_L, d_F)


def action_derivatives(
    critic: Critic, state: Tensor, actions: tuple[Tensor, Tensor], leader: int
) -> ActionDerivatives:
    """First derivatives of Q in both actions, second derivatives in the follower's (from
    the critic's detached parameters: no graph is built)."""
    follower, d0 = 1 - leader, actions[0].shape[1]
    start = state.shape[1] + (0 if follower == 0 else d0)
    q, r_ga = _critic_input_derivatives(
        critic, state, actions, slice(start, start + actions[follower].shape[1])
    )
    assert r_ga is not None
    r_ga = r_ga.permute(1, 2, 0)  # [b, i, k] = ∂²Q/∂a_i ∂a_F,k, i over both actions
    own = (slice(0, d0), slice(d0, None))
    return ActionDerivatives(q=q, q_ff=r_ga[:, own[follower]], q_lf=r_ga[:, own[leader]])


def _critic_input_derivatives(
    critic: Critic, state: Tensor, actions: tuple[Tensor, Tensor], axes: slice | None
) -> tuple[tuple[Tensor, Tensor], Tensor | None]:
    """∂Q/∂a_i of both players, (B, d_i) each, and ∂²Q/∂x_k ∂a for the critic's input axes
    k in `axes` ([k, b, i], i over both actions; None where `axes` is None)."""
    ds, d0 = state.shape[1], actions[0].shape[1]
    x = torch.cat((state, *actions), dim=-1)
    ga, r_ga = input_derivatives(
        linear_layers(critic.net), critic.activation, x, slice(ds, x.shape[1]), axes
    )
    return (ga[:, :d0], ga[:, d0:]), r_ga


@torch.no_grad()
def plain_game_gradients(
    critic: Critic,
    actors: tuple[Actor, Actor],
    state: Tensor,
    obs: tuple[Tensor, Tensor],
    workspace: Workspace | None = None,
) -> tuple[list[Tensor], list[Tensor]]:
    """Both players' plain descent gradients in the MADDPG game, −∇θ0 J and ∇θ1 J: one
    backward pass of J through the critic for both actions, then one through each actor.

    The passes of `critic_game_gradients` without the implicit term (MADDPG's update);
    the gradients live in `workspace` where one is given.
    """
    ws = workspace if workspace is not None else Workspace()
    points = (_actor_point(actors[0], obs[0]), _actor_point(actors[1], obs[1]))
    q, _ = _critic_input_derivatives(critic, state, (points[0].output, points[1].output), None)
    grads = []
    for i, sign in enumerate((-1.0, 1.0)):
        _, parts = ws.flat(f"plain gradient {i}", _like(points[i]))
        points[i].backward(q[i] * (sign / state.shape[0]), out=parts)
        grads.append(parts)
    return grads[0], grads[1]


def _batched_matvec(m: Tensor, v: Tensor) -> Tensor:
    """[b, i] = Σ_k m[b, i, k] v[b, k]."""
    if m.shape[2] == 1:
        return m[:, :, 0] * v
    return torch.bmm(m, v.unsqueeze(-1)).squeeze(-1)


class UnsupportedNetworkError(ValueError):
    """The fast MLP passes cannot differentiate this network (use the reference path)."""


def check_fast_path(net: nn.Module) -> None:
    """Refuse what the hand-written passes do not model: anything but a Sequential of
    Linear layers with one known elementwise activation between them."""
    body = getattr(net, "net", None)
    if not isinstance(body, nn.Sequential):
        raise UnsupportedNetworkError(f"{type(net).__name__} is no Sequential MLP")
    kinds = {type(m) for m in body if not isinstance(m, nn.Linear)}
    known = set(ACTIVATIONS.values())
    if not kinds <= known or len(kinds) > 1:
        names = ", ".join(sorted(k.__name__ for k in kinds - known)) or "mixed activations"
        raise UnsupportedNetworkError(
            f"the fast Stackelberg path supports Linear layers with one of "
            f"{', '.join(ACTIVATIONS)}; {type(net).__name__} has {names} "
            "(set stackelberg_backend=reference)"
        )


def reference_game_gradients(
    critic: Critic,
    actors: tuple[Actor, Actor],
    state: Tensor,
    obs: tuple[Tensor, Tensor],
    leader: int,
    lam: float,
    cg_iters: int,
    cg_tol: float = 1e-10,
) -> tuple[tuple[list[Tensor], list[Tensor]], dict[str, float]]:
    """`critic_game_gradients` by autograd's double backward (`total_derivative`), for
    any differentiable actors and critic: the readable reference of the fast path."""
    follower = 1 - leader
    with torch.enable_grad():
        j = critic(state, actors[0](obs[0]), actors[1](obs[1])).mean()
        sign_l = -1.0 if leader == 0 else 1.0  # f_L = sign_l · J, f_F = −sign_l · J
        params = [list(a.parameters()) for a in actors]
        g_leader, diag = total_derivative(
            sign_l * j, -sign_l * j, params[leader], params[follower], lam, cg_iters, cg_tol
        )
        g_follower = list(torch.autograd.grad(-sign_l * j, params[follower]))
    grads: list[list[Tensor]] = [[], []]
    grads[leader], grads[follower] = [g.detach() for g in g_leader], g_follower
    return (grads[0], grads[1]), diag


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
    workspace: Workspace | None = None,
) -> tuple[tuple[list[Tensor], list[Tensor]], dict[str, float]]:
    """Both players' descent gradients in the MADDPG game with `leader` leading.

    J = mean_b Q(s, μ1(o1), μ2(o2)); player 0 (the paper's player 1) maximizes J. The
    leader's gradient is the regularized total derivative, the follower's the plain
    gradient of its own loss. Returns ((grads of actor 0, grads of actor 1), metrics),
    each list in `parameters()` order; they live in `workspace` where one is given.
    """
    ws = workspace if workspace is not None else Workspace()
    follower = 1 - leader
    sign_l = -1.0 if leader == 0 else 1.0  # f_L = sign_l · J, f_F = −sign_l · J
    batch = state.shape[0]
    points = (_actor_point(actors[0], obs[0]), _actor_point(actors[1], obs[1]))
    deriv = action_derivatives(critic, state, (points[0].output, points[1].output), leader)
    point_l, point_f = points[leader], points[follower]

    # ∇θF f_F = −sign_l ∇θF J, through the follower's actor with cotangent −sign_l q_F / B,
    # into one flat vector; ∇θF f_L is its negative.
    like_f = _like(point_f)
    grad_f, grads_f = ws.flat("follower gradient", like_f)
    point_f.backward(deriv.q[follower] * (-sign_l / batch), out=grads_f)

    # (∇²θF f_F + λI) p by an R-pass through the follower's actor: the objective's
    # curvature in a_F is −sign_l Q_FF / B, its slope the cotangent above (module doc).
    # CG solves for y = −x (b = ∇θF f_F, no negated copy) and tracks u = J_F x only.
    hessian = ParameterHessian(point_f, deriv.q_ff * (-sign_l / batch), lam, ws.like)
    product, product_parts = ws.flat("product", like_f)
    direction, direction_parts = ws.flat("direction", like_f)
    u = torch.zeros_like(point_f.output)

    def matvec(p: Tensor) -> Tensor:
        hessian.apply(grads_f if p is grad_f else direction_parts, product_parts)
        return product

    cg = conjugate_gradient(
        matvec,
        grad_f,
        cg_iters,
        cg_tol,
        on_step=lambda alpha: u.add_(hessian.output, alpha=-alpha),
        solution=False,
        buffers=(ws.like("residual", grad_f), direction),
    )
    # g_L = sign_l (∇θL J + ∇θLθF J x): ∇θLθF J x = J_Lᵀ Q_LF (J_F x) / B, so both parts
    # are backward passes through the leader's actor, taken together along a leading axis,
    # with cotangents q_L and Q_LF u.
    cotangents = torch.stack((deriv.q[leader], _batched_matvec(deriv.q_lf, u)))
    parts, part_rows, grads_l = ws.rows("leader gradients", 2, _like(point_l))
    point_l.backward(cotangents.mul_(sign_l / batch), out=part_rows)
    direct_norm, implicit_norm = torch.linalg.vector_norm(parts, dim=1).tolist()
    parts[0].add_(parts[1])  # into grads_l (a sum over dim 0 would zero-fill first)
    metrics = diagnostics(cg, direct_norm, implicit_norm)
    ordered = (grads_l, grads_f) if leader == 0 else (grads_f, grads_l)
    return ordered, metrics


def _unflat_rows(rows: Tensor, like: Params) -> list[Tensor]:
    """Views of each row of `rows`, (R, N), shaped as `like`: (R, *shape) each."""
    out, i = [], 0
    for t in like:
        n = t.numel()
        out.append(rows[:, i : i + n].unflatten(1, t.shape))
        i += n
    return out


def _like(point: MLPPoint) -> list[Tensor]:
    return [t for w, b in point.layers for t in (w, b)]
