"""The regularized total derivative of the leader (the paper's Stackelberg update).

Minimization convention: the leader's loss f_L, the follower's f_F. The leader's
gradient is

    g_L = ∇θL f_L − ∇θL(∇θF f_F · x),   where (∇²θF f_F + λI) x = ∇θF f_L,

x solved matrix-free from Hessian-vector products by a registered solver
(`agents.solvers`: the paper's conjugate gradient, MINRES, an adaptively damped CG, or
CG on the Gauss–Newton part of the curvature). λI regularizes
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

Both work on populations: K independent members, each parameter with a leading member
axis, the losses summed over the members (so that the Hessian is block-diagonal, one
block per member). The solvers run per member — their dot products, step sizes, early
stops and curvature guards are per member, masked where a member has stopped — and so
do the diagnostics. K = 1 is a single run.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from stackarena.agents.mlp_calculus import MLPPoint, ParameterHessian, input_derivatives
from stackarena.agents.networks import (
    Actor,
    Critic,
    StackedActor,
    StackedCritic,
    StackedMLP,
    UnsupportedNetworkError,
    check_modelled,
)
from stackarena.agents.solvers import solver
from stackarena.agents.solvers.base import Operator, System
from stackarena.agents.solvers.gauss_newton import psd_part
from stackarena.agents.solvers.solve import solve

Tensor = torch.Tensor
Params = Sequence[Tensor]
Matvec = Callable[[Tensor], Tensor]  # (K, N) → (K, N): A_k applied to each member's row


@dataclass
class LeaderSolve:
    """How the leader's system is solved in one update, for every member: the registered
    solver (`agents.solvers`), λ, the budget of products, the tolerance, the solver's
    per-member state (replaced by the state after the solve) and whether this update
    measures the residuals and the direct and implicit parts' norms (`check`: a
    few products and a backward pass more), and the `Workspace` its blocks live in (a
    learner keeps one from update to update)."""

    lam: float
    iters: int
    tol: float = 1e-10
    solver: str = "cg"
    state: dict[str, Tensor] = field(default_factory=dict)
    check: bool = False
    workspace: Workspace = field(default_factory=lambda: Workspace())


class Workspace:
    """Blocks of rows that the fast path writes gradients and products into, kept from
    one leader update to the next (by name and shapes) with their views: after the
    first update nothing of the parameters' size is allocated or viewed again, and the
    solver's working set stays where the caches hold it. What is taken from a workspace
    is overwritten by its next use: a learner keeps one and consumes each update's
    gradients before the next."""

    def __init__(self) -> None:
        self._kept: dict[tuple[Any, ...], tuple[Tensor, list[Tensor]]] = {}

    def rows(
        self, name: str, like: Params, lead: tuple[int, ...] = ()
    ) -> tuple[Tensor, list[Tensor]]:
        """A (*lead, K, N) block for tensors shaped as `like` ((K, ...) each, N their
        sizes per member) and its views shaped (*lead, K, ...) as they are."""
        key = (name, lead, like[0].dtype, like[0].device, *(t.shape for t in like))
        kept = self._kept.get(key)
        if kept is None:
            width = sum(t[0].numel() for t in like)
            block = like[0].new_empty(*lead, like[0].shape[0], width)
            kept = self._kept[key] = (block, unflat(block, like))
        return kept


def flat(tensors: Sequence[Tensor], members: int = 1) -> Tensor:
    """Tensors with a leading member axis as one (K, N) matrix, a row per member."""
    return torch.cat([t.reshape(members, -1) for t in tensors], dim=1)


def unflat(rows: Tensor, like: Params) -> list[Tensor]:
    """Views of `rows`, (..., K, N), shaped as `like` (whose first axis is the member
    axis): (..., K, *shape) each."""
    out, i = [], 0
    for t in like:
        n = t[0].numel()
        out.append(rows[..., i : i + n].unflatten(-1, t.shape[1:]))
        i += n
    return out


def diagnostics(
    found: dict[str, Tensor],
    direct_norm: Tensor | None = None,
    implicit_norm: Tensor | None = None,
) -> dict[str, Tensor]:
    """Per-member diagnostics of the leader's update, (K,) each: the solver's stats and,
    where given, the norms of the direct and implicit parts."""
    if direct_norm is None or implicit_norm is None:
        return dict(found)
    dtype = direct_norm.dtype
    return {
        **{name: v if v.dtype == dtype else v.to(dtype) for name, v in found.items()},
        "direct_grad_norm": direct_norm,
        "implicit_norm": implicit_norm,
        "implicit_ratio": torch.where(direct_norm > 0, implicit_norm / direct_norm, 0.0),
    }


def total_derivative(
    leader_loss: Tensor,
    follower_loss: Tensor,
    leader_params: Params,
    follower_params: Params,
    request: LeaderSolve,
    members: int | None = None,
    gauss_newton: Matvec | None = None,
) -> tuple[list[Tensor], dict[str, Any]]:
    """g_L for two arbitrary losses (graphs built from both parameter sets), the system
    solved as `request` says (its `state` is replaced by the solver's new state); the
    direct and implicit parts' norms are among the diagnostics where `request.check`.

    `members=K`: every parameter has a leading member axis and each loss is the sum of
    the members' (who share no parameters); the diagnostics are then (K,) tensors.
    None: one problem, with float diagnostics. `gauss_newton`, where given, applies the
    follower's Gauss–Newton curvature G (without λ), for the `gauss-newton` solver."""
    k = members or 1
    grad_ff = torch.autograd.grad(follower_loss, follower_params, create_graph=True)
    grad_ff_flat = flat(grad_ff, k)
    b = flat(torch.autograd.grad(leader_loss, follower_params, retain_graph=True), k).detach()
    lam = request.lam

    def hessian() -> Operator:
        def op(v: Tensor) -> tuple[Tensor, Tensor]:
            hv = torch.autograd.grad(grad_ff_flat, follower_params, v, retain_graph=True)
            return flat(hv, k).detach() + lam * v, v.clone()

        return op

    curvatures: dict[str, Callable[[], Operator]] = {"hessian": hessian}
    if gauss_newton is not None:
        gn = gauss_newton
        curvatures["gauss-newton"] = lambda: lambda v: (gn(v) + lam * v, v.clone())
    system = System(b, lam, request.iters, request.tol, curvatures)
    x, found, request.state = solve(request.solver, system, request.state, request.check)
    x = torch.zeros_like(b) if x is None else x
    direct = flat(torch.autograd.grad(leader_loss, leader_params, retain_graph=True), k)
    mixed = torch.autograd.grad(
        grad_ff_flat, leader_params, x, retain_graph=True, allow_unused=True
    )
    implicit = flat(
        [
            torch.zeros_like(p) if m is None else m
            for p, m in zip(leader_params, mixed, strict=True)
        ],
        k,
    )
    grads = (direct - implicit).detach()
    # the parts' norms where the update checks, as the fast path reports them
    norms = (
        [torch.linalg.vector_norm(t, dim=1) for t in (direct, implicit)] if request.check else []
    )
    diag = diagnostics(found, *norms)
    if members is None:
        like = [p.unsqueeze(0) for p in leader_params]
        return [g[0] for g in unflat(grads, like)], {n: float(v[0]) for n, v in diag.items()}
    return unflat(grads, leader_params), diag


@dataclass
class ActionDerivatives:
    """Per-sample derivatives of Q(s, a1, a2) with respect to the actions, per member."""

    q: tuple[Tensor, Tensor]  # ∂Q/∂a_i, (K, B, d_i)
    q_ff: Tensor  # [k, b, i, j] = ∂²Q/∂a_F,i ∂a_F,j, (K, B, d_F, d_F)
    q_lf: Tensor  # [k, b, i, j] = ∂²Q/∂a_L,i ∂a_F,j, (K, B, d_L, d_F)


def action_derivatives(
    critic: StackedCritic, state: Tensor, actions: tuple[Tensor, Tensor], leader: int
) -> ActionDerivatives:
    """First derivatives of Q in both actions, second derivatives in the follower's (from
    the critic's detached parameters: no graph is built)."""
    follower, d0 = 1 - leader, actions[0].shape[-1]
    start = state.shape[-1] + (0 if follower == 0 else d0)
    q, r_ga = _critic_input_derivatives(
        critic, state, actions, slice(start, start + actions[follower].shape[-1])
    )
    assert r_ga is not None
    r_ga = r_ga.permute(1, 2, 3, 0)  # [k, b, i, j] = ∂²Q/∂a_i ∂a_F,j, i over both actions
    own = (slice(0, d0), slice(d0, None))
    return ActionDerivatives(q=q, q_ff=r_ga[:, :, own[follower]], q_lf=r_ga[:, :, own[leader]])


def _critic_input_derivatives(
    critic: StackedCritic, state: Tensor, actions: tuple[Tensor, Tensor], axes: slice | None
) -> tuple[tuple[Tensor, Tensor], Tensor | None]:
    """∂Q/∂a_i of both players, (K, B, d_i) each, and ∂²Q/∂x_a ∂a for the critic's input
    axes a in `axes` ([a, k, b, i], i over both actions; None where `axes` is None)."""
    ds, d0 = state.shape[-1], actions[0].shape[-1]
    x = torch.cat((state, *actions), dim=-1)
    ga, r_ga = input_derivatives(
        critic.net.layers(), critic.activation, x, slice(ds, x.shape[-1]), axes, critic.bound
    )
    return (ga[..., :d0], ga[..., d0:]), r_ga


def _actor_point(actor: StackedActor, obs: Tensor) -> MLPPoint:
    return MLPPoint(actor.net.layers(), actor.activation, obs, "tanh", actor.act_limit)


@torch.no_grad()
def plain_game_gradients(
    critic: StackedCritic,
    actors: tuple[StackedActor, StackedActor],
    state: Tensor,
    obs: tuple[Tensor, Tensor],
) -> tuple[list[Tensor], list[Tensor]]:
    """Both players' plain descent gradients in the MADDPG game, −∇θ0 J and ∇θ1 J: one
    backward pass of J through the critic for both actions, then one through each actor.

    The passes of `critic_game_gradients` without the implicit term (MADDPG's update)."""
    points = (_actor_point(actors[0], obs[0]), _actor_point(actors[1], obs[1]))
    q, _ = _critic_input_derivatives(critic, state, (points[0].output, points[1].output), None)
    batch = state.shape[-2]
    g0 = points[0].backward(q[0] * (-1.0 / batch))
    g1 = points[1].backward(q[1] * (1.0 / batch))
    return g0, g1


def _batched_matvec(m: Tensor, v: Tensor) -> Tensor:
    """[..., i] = Σ_j m[..., i, j] v[..., j]."""
    return (m @ v.unsqueeze(-1)).squeeze(-1)


def check_fast_path(net: nn.Module) -> None:
    """Refuse what the hand-written passes do not model: an actor other than
    act_limit·tanh(MLP) or a critic other than Q(s, a1, a2) = MLP([s, a1, a2]) or its
    bounded R·tanh(MLP/R), or an MLP
    with anything but Linear layers and its one activation at its default parameters."""
    if not isinstance(net, (Actor, Critic, StackedActor, StackedCritic)):
        raise UnsupportedNetworkError(
            f"the fast Stackelberg path models StackArena's Actor and Critic, not "
            f"{type(net).__name__} (set stackelberg_backend=reference)"
        )
    body = getattr(net, "net", None)
    if isinstance(body, nn.Sequential):
        check_modelled(body, net.activation, type(net).__name__)
    elif not isinstance(body, StackedMLP):
        raise UnsupportedNetworkError(f"{type(net).__name__} is no MLP")


def reference_game_gradients(
    critic: nn.Module,
    actors: tuple[nn.Module, nn.Module],
    state: Tensor,
    obs: tuple[Tensor, Tensor],
    leader: int,
    request: LeaderSolve,
) -> tuple[tuple[list[Tensor], list[Tensor]], dict[str, Tensor]]:
    """`critic_game_gradients` by autograd's double backward (`total_derivative`), for
    any differentiable population of actors and critic (inputs (K, B, ·), parameters
    with a leading member axis): the readable reference of the fast path."""
    follower, members = 1 - leader, state.shape[0]
    with torch.enable_grad():
        acts = [actors[0](obs[0]), actors[1](obs[1])]
        j = critic(state, acts[0], acts[1]).mean(-1).sum()
        sign_l = -1.0 if leader == 0 else 1.0  # f_L = sign_l · J, f_F = −sign_l · J
        params = [list(a.parameters()) for a in actors]
        gauss_newton = None  # built where the solver asks for that curvature (not by name)
        if solver(request.solver).curvature == "gauss-newton":
            gauss_newton = _reference_gauss_newton(
                critic, state, acts, follower, params[follower], -sign_l, members
            )
        g_leader, diag = total_derivative(
            sign_l * j,
            -sign_l * j,
            params[leader],
            params[follower],
            request,
            members=members,
            gauss_newton=gauss_newton,
        )
        g_follower = list(torch.autograd.grad(-sign_l * j, params[follower]))
    grads: list[list[Tensor]] = [[], []]
    grads[leader], grads[follower] = [g.detach() for g in g_leader], g_follower
    return (grads[0], grads[1]), diag


def _reference_gauss_newton(
    critic: nn.Module,
    state: Tensor,
    acts: list[Tensor],
    follower: int,
    params: Params,
    sign: float,
    members: int,
) -> Matvec:
    """v ↦ J_Fᵀ C₊ J_F v by autograd, C₊ each sample's PSD part of the action Hessian of
    the follower's loss sign·mean_b Q (J_F v by the double-vjp trick)."""
    a_f = acts[follower]
    action = a_f.detach().requires_grad_(True)
    inputs = [acts[0].detach(), acts[1].detach()]
    inputs[follower] = action
    q = critic(state, inputs[0], inputs[1])
    (g,) = torch.autograd.grad(q.sum(), action, create_graph=True)
    rows = [
        torch.autograd.grad(g[..., i].sum(), action, retain_graph=True)[0]
        for i in range(g.shape[-1])
    ]
    q_aa = torch.stack(rows, dim=-2)  # [k, b, i, j]
    c_plus = psd_part(q_aa.detach() * (sign / state.shape[1]))
    dummy = torch.zeros_like(a_f, requires_grad=True)
    vjp = torch.autograd.grad(a_f, params, dummy, create_graph=True)
    vjp_flat = flat(vjp, members)

    def matvec(v: Tensor) -> Tensor:
        (jv,) = torch.autograd.grad(vjp_flat, dummy, v, retain_graph=True)
        cjv = (c_plus @ jv.unsqueeze(-1)).squeeze(-1)
        return flat(torch.autograd.grad(a_f, params, cjv, retain_graph=True), members).detach()

    return matvec


@torch.no_grad()
def critic_game_gradients(
    critic: StackedCritic,
    actors: tuple[StackedActor, StackedActor],
    state: Tensor,
    obs: tuple[Tensor, Tensor],
    leader: int,
    request: LeaderSolve,
) -> tuple[tuple[list[Tensor], list[Tensor]], dict[str, Tensor]]:
    """Both players' descent gradients in the MADDPG game with `leader` leading, per
    member of a population (inputs (K, B, ·)).

    J = mean_b Q(s, μ1(o1), μ2(o2)); player 0 (the paper's player 1) maximizes J. The
    leader's gradient is the regularized total derivative, the follower's the plain
    gradient of its own loss; the system is solved as `request` says (its `state` is
    replaced by the solver's new state). Returns ((grads of actor 0, grads of actor 1), metrics),
    each list in parameter order with the member axis first, each metric (K,).
    """
    follower = 1 - leader
    sign_l = -1.0 if leader == 0 else 1.0  # f_L = sign_l · J, f_F = −sign_l · J
    members, batch = state.shape[0], state.shape[1]
    points = (_actor_point(actors[0], obs[0]), _actor_point(actors[1], obs[1]))
    deriv = action_derivatives(critic, state, (points[0].output, points[1].output), leader)
    point_l, point_f = points[leader], points[follower]

    # ∇θF f_F = −sign_l ∇θF J, through the follower's actor with cotangent −sign_l q_F / B,
    # into one row per member; ∇θF f_L is its negative.
    ws, like_f = request.workspace, point_f.parameters_like()
    grad_f, grads_f = ws.rows("follower gradient", like_f)
    point_f.backward(deriv.q[follower] * (-sign_l / batch), out=grads_f)

    # (∇²θF f_F + λI) p by an R-pass through the follower's actor: the objective's
    # curvature in a_F is −sign_l Q_FF / B, its slope the cotangent above (module doc).
    # The solver solves for y = −x (b = ∇θF f_F, no negated copy) and builds J_F y only
    # (with y itself where this update checks the residuals).
    curvature = deriv.q_ff * (-sign_l / batch)
    width = grad_f.shape[1]

    def operator(kind: str, hessian: ParameterHessian) -> Operator:
        product, parts = ws.rows(f"{kind} product", like_f)  # straight into its rows
        directions: list[Any] = [grad_f, grads_f]  # the last direction and its views
        images: list[Any] = [None, None]  # J v (the same buffer each product) as rows

        def op(p: Tensor) -> tuple[Tensor, Tensor]:
            if directions[0] is not p:  # CG updates one direction in place: its views stay
                directions[:] = [p, unflat(p, like_f)]
            _, jv = hessian.apply(directions[1], out=parts)
            if images[0] is not jv:
                images[:] = [jv, jv.reshape(members, -1)]
            image = images[1]
            return product, torch.cat((p, image), dim=1) if request.check else image

        return op

    def gauss_newton() -> Operator:
        point = _actor_point(actors[follower], obs[follower])  # its own adjoints: zero,
        point.backward(torch.zeros_like(point.output))  # so only J_Fᵀ C₊ J_F is left
        return operator("gauss-newton", ParameterHessian(point, psd_part(curvature), request.lam))

    curvatures = {
        "hessian": lambda: operator("hessian", ParameterHessian(point_f, curvature, request.lam)),
        "gauss-newton": gauss_newton,
    }
    system = System(
        grad_f,
        request.lam,
        request.iters,
        request.tol,
        curvatures,
        scratch=lambda name: ws.rows(f"solver {name}", like_f)[0],
    )
    split = width if request.check else None
    out, found, request.state = solve(request.solver, system, request.state, request.check, split)
    u = torch.zeros_like(point_f.output)
    if out is not None:
        u = out[:, split or 0 :].view_as(u).neg()  # J_F x = −J_F y
    # g_L = sign_l (∇θL J + ∇θLθF J x): ∇θLθF J x = J_Lᵀ Q_LF (J_F x) / B, so g_L is one
    # backward pass through the leader's actor with cotangent q_L + Q_LF u. Where this
    # update checks, the two parts go separately (along a leading axis of one pass), for
    # their norms: a pass over the parameters more, taken every `residual_every` updates.
    like_l, implicit = point_l.parameters_like(), _batched_matvec(deriv.q_lf, u)
    total, grads_l = ws.rows("leader gradient", like_l)
    if request.check:
        rows, parts = ws.rows("leader gradient parts", like_l, lead=(2,))
        cotangents = torch.stack((deriv.q[leader], implicit))
        point_l.backward(cotangents.mul_(sign_l / batch), out=parts)  # (2, K, ...) each
        norms = torch.linalg.vector_norm(rows, dim=2)
        torch.add(rows[0], rows[1], out=total)
        metrics = diagnostics(found, norms[0], norms[1])
    else:
        point_l.backward(implicit.add_(deriv.q[leader]).mul_(sign_l / batch), out=grads_l)
        metrics = diagnostics(found)
    ordered = (grads_l, grads_f) if leader == 0 else (grads_f, grads_l)
    return ordered, metrics
