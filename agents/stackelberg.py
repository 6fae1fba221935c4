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

Both work on populations: K independent members, each parameter with a leading member
axis, the losses summed over the members (so that the Hessian is block-diagonal, one
block per member). The conjugate gradient runs per member — its dot products, step
sizes, early stop and curvature guard are per member, masked where a member has
stopped — and so do the diagnostics. K = 1 is a single run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from stackarena.agents.mlp_calculus import MLPPoint, ParameterHessian, input_derivatives
from stackarena.agents.networks import ACTIVATIONS, StackedActor, StackedCritic

Tensor = torch.Tensor
Params = Sequence[Tensor]
Matvec = Callable[[Tensor], Tensor]  # (K, N) → (K, N): A_k applied to each member's row
OnStep = Callable[[Tensor], object]  # called with each step's (K,) step sizes


@dataclass(frozen=True)
class CGResult:
    """Solution of A x = b per member, and how each member's solve went ((K,) each)."""

    x: Tensor  # (K, N); empty where the caller did not ask for it
    iterations: Tensor  # steps taken
    residual: Tensor  # ‖b − A x‖ / ‖b‖ (recursive residual; 0 when b = 0)
    min_curvature: Tensor  # smallest pᵀAp / pᵀp seen (inf: none); ≤ 0: A is not PD


HOST_MEMBERS = 2  # up to this many members, CG keeps its scalars on the host (CPU only)


def conjugate_gradient(
    matvec: Matvec,
    b: Tensor,
    iters: int,
    tol: float = 1e-10,
    on_step: OnStep | None = None,
    solution: bool = True,
) -> CGResult:
    """Solve A_k x_k = b_k for each member k, A = blockdiag(A_k) symmetric, from x = 0;
    `b` is (K, N) and `matvec` maps (K, N) to (K, N).

    A member stops after `iters` steps, when ‖r‖ ≤ tol·‖b‖, or when pᵀAp ≤ 0 (A_k is not
    positive definite along p: the step would not be a descent step); a stopped member's
    step size is 0 from then on, so its x and r stay as they were (its p only feeds
    steps of size 0). x = Σ αₖ pₖ: `on_step(α)` ((K,) step sizes) follows each step
    along the last `matvec`'s direction, so that callers can accumulate any linear
    image of x (e.g. J x from the J p of each product) and skip x itself
    (`solution=False`: `x` is then empty).
    """
    # On a CPU with few members, CG's scalars are cheaper as Python floats than as (K,)
    # tensors (each tensor operation costs microseconds); the two give the same numbers.
    solve = _cg_on_host if b.device.type == "cpu" and b.shape[0] <= HOST_MEMBERS else _cg_on_device
    return solve(matvec, b, iters, tol, on_step, solution)


def _cg_on_host(
    matvec: Matvec, b: Tensor, iters: int, tol: float = 1e-10,
    on_step: OnStep | None = None, solution: bool = True,
) -> CGResult:  # fmt: skip
    """CG with its per-member scalars as Python floats: the same steps as `_cg_on_device`."""
    members = range(b.shape[0])
    x = torch.zeros_like(b) if solution else b.new_empty(0)
    r, p = b.clone(), b.clone()
    rs = _host_dots(b, b)
    pp = list(rs)
    b_norm = [math.sqrt(v) for v in rs]
    stop = [(tol * n) ** 2 for n in b_norm]
    active = [n > 0 and n > tol * n for n in b_norm]
    min_curvature = [math.inf for _ in members]
    done = [0 for _ in members]
    for _ in range(iters):
        if not any(active):
            break
        ap = matvec(p)
        p_ap = _host_dots(p, ap)
        alpha = [0.0 for _ in members]
        for k in members:
            if active[k]:
                min_curvature[k] = min(min_curvature[k], p_ap[k] / pp[k])
                active[k] = p_ap[k] > 0
                alpha[k] = rs[k] / p_ap[k] if active[k] else 0.0
        step = torch.tensor(alpha, dtype=b.dtype)
        if solution:
            x.addcmul_(step.unsqueeze(1), p)
        if on_step is not None:
            on_step(step)
        r.addcmul_(step.unsqueeze(1), ap, value=-1.0)
        rs_new = _host_dots(r, r)
        beta = [0.0 for _ in members]
        for k in members:
            if active[k]:
                done[k] += 1
                beta[k] = rs_new[k] / rs[k]
                pp[k] = rs_new[k] + beta[k] * beta[k] * pp[k]
                rs[k] = rs_new[k]
                active[k] = rs[k] > stop[k]
        p.mul_(torch.tensor(beta, dtype=b.dtype).unsqueeze(1)).add_(r)
    residual = [math.sqrt(rs[k]) / b_norm[k] if b_norm[k] > 0 else 0.0 for k in members]
    done_t, residual_t, curvature_t = torch.tensor([done, residual, min_curvature], dtype=b.dtype)
    return CGResult(x, done_t, residual_t, curvature_t)


def _cg_on_device(
    matvec: Matvec, b: Tensor, iters: int, tol: float = 1e-10,
    on_step: OnStep | None = None, solution: bool = True,
) -> CGResult:  # fmt: skip
    """CG with its per-member scalars as (K,) tensors where its vectors are: no
    transfer per step (a GPU, or many members)."""
    x = torch.zeros_like(b) if solution else b.new_empty(0)
    r, p = b.clone(), b.clone()  # updated in place: a small working set, no temporaries
    rs = _dots(b, b)
    pp = rs
    b_norm = rs.sqrt()
    active = (b_norm > 0) & (b_norm > tol * b_norm)
    stop = (tol * b_norm).square_()  # ‖r‖² ≤ (tol‖b‖)²: done
    zero = torch.zeros_like(rs)  # (a tensor: a Python 0 in `where` is converted each time)
    min_curvature = torch.full_like(rs, torch.inf)
    done = torch.zeros_like(rs)
    for _ in range(iters):
        if not bool(active.any()):
            break
        ap = matvec(p)
        p_ap = _dots(p, ap)
        min_curvature = torch.where(active, torch.minimum(min_curvature, p_ap / pp), min_curvature)
        active = active & (p_ap > 0)
        alpha = torch.where(active, rs / p_ap, zero)  # p_ap ≤ 0 only where inactive
        step = alpha.unsqueeze(1)  # 0 for a stopped member: its x and r stay as they were
        if solution:
            x.addcmul_(step, p)
        if on_step is not None:
            on_step(alpha)
        r.addcmul_(step, ap, value=-1.0)
        rs_new = torch.where(active, _dots(r, r), rs)
        done += active
        # the next direction; rₖ₊₁ ⊥ pₖ gives its norm without a product
        beta = torch.where(active, rs_new / rs, zero)
        p.mul_(beta.unsqueeze(1)).add_(r)
        pp = torch.where(active, torch.addcmul(rs_new, beta.square(), pp), pp)
        rs = rs_new
        active = active & (rs > stop)
    residual = torch.where(b_norm > 0, rs.sqrt() / torch.where(b_norm > 0, b_norm, 1.0), 0.0)
    return CGResult(x, done, residual, min_curvature)


def _host_dots(a: Tensor, b: Tensor) -> list[float]:
    """Each member's dot product of two (K, N) matrices' rows, as Python floats."""
    return [float(torch.dot(x, y)) for x, y in zip(a, b, strict=True)]


def _dots(a: Tensor, b: Tensor) -> Tensor:
    """Each member's dot product of two (K, N) matrices' rows, (K,). On a CPU, one BLAS
    dot per row: no temporary, and 1.5× faster than a reduction at K = 8 (a batched
    product of vectors, bmm, is 6× slower there); on a GPU, one reduction."""
    if a.is_cuda:
        return torch.linalg.vecdot(a, b, dim=1)
    return torch.stack([torch.dot(x, y) for x, y in zip(a, b, strict=True)])


def flat(tensors: Sequence[Tensor], members: int = 1) -> Tensor:
    """Tensors with a leading member axis as one (K, N) matrix, a row per member."""
    return torch.cat([t.reshape(members, -1) for t in tensors], dim=1)


def unflat(rows: Tensor, like: Params) -> list[Tensor]:
    """Views of `rows`, (K, N), shaped as `like` (whose first axis is the member axis)."""
    out, i = [], 0
    for t in like:
        n = t[0].numel()
        out.append(rows[:, i : i + n].view(rows.shape[0], *t.shape[1:]))
        i += n
    return out


def diagnostics(cg: CGResult, direct_norm: Tensor, implicit_norm: Tensor) -> dict[str, Tensor]:
    """Per-member diagnostics of the leader's update, (K,) each."""
    positive = direct_norm > 0
    return {
        "cg_iterations": cg.iterations,
        "cg_residual": cg.residual,
        "cg_min_curvature": torch.where(torch.isfinite(cg.min_curvature), cg.min_curvature, 0.0),
        "cg_nonpositive": (cg.min_curvature <= 0.0).to(direct_norm.dtype),
        "direct_grad_norm": direct_norm,
        "implicit_norm": implicit_norm,
        "implicit_ratio": torch.where(
            positive, implicit_norm / torch.where(positive, direct_norm, 1.0), 0.0
        ),
    }


def total_derivative(
    leader_loss: Tensor,
    follower_loss: Tensor,
    leader_params: Params,
    follower_params: Params,
    lam: float,
    cg_iters: int,
    cg_tol: float = 1e-10,
    members: int | None = None,
) -> tuple[list[Tensor], dict[str, Any]]:
    """g_L for two arbitrary losses (graphs built from both parameter sets).

    `members=K`: every parameter has a leading member axis and each loss is the sum of
    the members' (who share no parameters); the diagnostics are then (K,) tensors.
    None: one problem, with float diagnostics."""
    k = members or 1
    grad_ff = torch.autograd.grad(follower_loss, follower_params, create_graph=True)
    grad_ff_flat = flat(grad_ff, k)
    b = flat(torch.autograd.grad(leader_loss, follower_params, retain_graph=True), k).detach()

    def matvec(v: Tensor) -> Tensor:
        hv = torch.autograd.grad(grad_ff_flat, follower_params, v, retain_graph=True)
        return flat(hv, k).detach() + lam * v

    cg = conjugate_gradient(matvec, b, cg_iters, cg_tol)
    direct = flat(torch.autograd.grad(leader_loss, leader_params, retain_graph=True), k)
    mixed = torch.autograd.grad(
        grad_ff_flat, leader_params, cg.x, retain_graph=True, allow_unused=True
    )
    implicit = flat(
        [
            torch.zeros_like(p) if m is None else m
            for p, m in zip(leader_params, mixed, strict=True)
        ],
        k,
    )
    grads = (direct - implicit).detach()
    diag = diagnostics(
        cg, torch.linalg.vector_norm(direct, dim=1), torch.linalg.vector_norm(implicit, dim=1)
    )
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
        critic.net.layers(), critic.activation, x, slice(ds, x.shape[-1]), axes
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
    critic: nn.Module,
    actors: tuple[nn.Module, nn.Module],
    state: Tensor,
    obs: tuple[Tensor, Tensor],
    leader: int,
    lam: float,
    cg_iters: int,
    cg_tol: float = 1e-10,
) -> tuple[tuple[list[Tensor], list[Tensor]], dict[str, Tensor]]:
    """`critic_game_gradients` by autograd's double backward (`total_derivative`), for
    any differentiable population of actors and critic (inputs (K, B, ·), parameters
    with a leading member axis): the readable reference of the fast path."""
    follower, members = 1 - leader, state.shape[0]
    with torch.enable_grad():
        j = critic(state, actors[0](obs[0]), actors[1](obs[1])).mean(-1).sum()
        sign_l = -1.0 if leader == 0 else 1.0  # f_L = sign_l · J, f_F = −sign_l · J
        params = [list(a.parameters()) for a in actors]
        g_leader, diag = total_derivative(
            sign_l * j,
            -sign_l * j,
            params[leader],
            params[follower],
            lam,
            cg_iters,
            cg_tol,
            members=members,
        )
        g_follower = list(torch.autograd.grad(-sign_l * j, params[follower]))
    grads: list[list[Tensor]] = [[], []]
    grads[leader], grads[follower] = [g.detach() for g in g_leader], g_follower
    return (grads[0], grads[1]), diag


@torch.no_grad()
def critic_game_gradients(
    critic: StackedCritic,
    actors: tuple[StackedActor, StackedActor],
    state: Tensor,
    obs: tuple[Tensor, Tensor],
    leader: int,
    lam: float,
    cg_iters: int,
    cg_tol: float = 1e-10,
) -> tuple[tuple[list[Tensor], list[Tensor]], dict[str, Tensor]]:
    """Both players' descent gradients in the MADDPG game with `leader` leading, per
    member of a population (inputs (K, B, ·)).

    J = mean_b Q(s, μ1(o1), μ2(o2)); player 0 (the paper's player 1) maximizes J. The
    leader's gradient is the regularized total derivative, the follower's the plain
    gradient of its own loss. Returns ((grads of actor 0, grads of actor 1), metrics),
    each list in parameter order with the member axis first, each metric (K,).
    """
    follower = 1 - leader
    sign_l = -1.0 if leader == 0 else 1.0  # f_L = sign_l · J, f_F = −sign_l · J
    members, batch = state.shape[0], state.shape[1]
    points = (_actor_point(actors[0], obs[0]), _actor_point(actors[1], obs[1]))
    deriv = action_derivatives(critic, state, (points[0].output, points[1].output), leader)
    point_l, point_f = points[leader], points[follower]

    # ∇θF f_F = −sign_l ∇θF J, through the follower's actor with cotangent −sign_l q_F / B,
    # as one row per member; ∇θF f_L is its negative.
    grads_f = point_f.backward(deriv.q[follower] * (-sign_l / batch))
    like_f = point_f.parameters_like()
    grad_f = flat(grads_f, members)

    # (∇²θF f_F + λI) p by an R-pass through the follower's actor: the objective's
    # curvature in a_F is −sign_l Q_FF / B, its slope the cotangent above (module doc).
    # CG solves for y = −x (b = ∇θF f_F, no negated copy) and tracks u = J_F x only.
    hessian = ParameterHessian(point_f, deriv.q_ff * (-sign_l / batch), lam)
    jv: list[Tensor] = []
    u = torch.zeros_like(point_f.output)
    product = torch.empty_like(grad_f)  # the products go straight into its rows
    product_parts = unflat(product, like_f)

    directions: list[Any] = [None, None]  # CG's direction buffer and its per-parameter views

    def matvec(p: Tensor) -> Tensor:
        if directions[0] is not p:  # CG updates one direction in place: its views stay
            directions[:] = [p, unflat(p, like_f)]
        _, output = hessian.apply(directions[1], out=product_parts)
        jv[:] = [output]
        return product

    def on_step(alpha: Tensor) -> None:
        u.addcmul_(alpha.view(-1, 1, 1), jv[0], value=-1.0)

    cg = conjugate_gradient(matvec, grad_f, cg_iters, cg_tol, on_step, solution=False)
    # g_L = sign_l (∇θL J + ∇θLθF J x): ∇θLθF J x = J_Lᵀ Q_LF (J_F x) / B, so both parts
    # are backward passes through the leader's actor, taken together along a leading axis,
    # with cotangents q_L and Q_LF u.
    cotangents = torch.stack((deriv.q[leader], _batched_matvec(deriv.q_lf, u)))
    parts = point_l.backward(cotangents.mul_(sign_l / batch))  # (2, K, ...) each
    norms = torch.linalg.vector_norm(
        torch.cat([t.reshape(2, members, -1) for t in parts], dim=2), dim=2
    )
    grads_l = [t[0] + t[1] for t in parts]
    metrics = diagnostics(cg, norms[0], norms[1])
    ordered = (grads_l, grads_f) if leader == 0 else (grads_f, grads_l)
    return ordered, metrics
