"""The leader's regularized total derivative against independent computations."""

from __future__ import annotations

import warnings

import pytest
import torch
from torch.func import functional_call, grad, hessian, jacrev

from stackarena.agents.config import default_config
from stackarena.agents.maddpg import MADDPG
from stackarena.agents.mlp_calculus import MLPPoint, ParameterHessian
from stackarena.agents.networks import Actor, Critic, StackedActor, StackedCritic
from stackarena.agents.protocols import GameSpec
from stackarena.agents.stackelberg import (
    LeaderSolve,
    plain_game_gradients,
)
from stackarena.agents.stackelberg import critic_game_gradients as population_gradients
from stackarena.agents.stackelberg import total_derivative as generic_total_derivative
from stackarena.platform.core.errors import ConfigError


def vector(tensors) -> torch.Tensor:
    """One network's parameters or gradients as one vector."""
    return torch.cat([t.reshape(-1) for t in tensors])


def one(critic, actors, state, obs):
    """A single game as a population of one: stacked networks, a member axis in front."""
    return (
        StackedCritic([critic]),
        (StackedActor([actors[0]]), StackedActor([actors[1]])),
        state.unsqueeze(0),
        (obs[0].unsqueeze(0), obs[1].unsqueeze(0)),
    )


def critic_game_gradients(
    critic, actors, state, obs, leader, lam, cg_iters, cg_tol=1e-10, solver="cg", check=False
):
    """The fast path on one game: member 0's gradients and float diagnostics (with the
    measured residuals and the parts' norms where `check`)."""
    request = LeaderSolve(lam, cg_iters, cg_tol, solver, check=check)
    grads, diag = population_gradients(*one(critic, actors, state, obs), leader, request)
    return (
        tuple([g[0] for g in player] for player in grads),
        {name: float(value[0]) for name, value in diag.items()},
    )


def total_derivative(leader_loss, follower_loss, leader_params, follower_params, lam,
                     cg_iters, cg_tol=1e-10):  # fmt: skip
    """The generic total derivative with the paper's CG."""
    request = LeaderSolve(lam, cg_iters, cg_tol)
    return generic_total_derivative(
        leader_loss, follower_loss, leader_params, follower_params, request
    )


def layers_of(actor):
    """An Actor's (W, b) per layer with a member axis of one."""
    return StackedActor([actor]).net.layers()


@pytest.fixture(autouse=True)
def double_precision():
    """The explicit solves are compared in float64; other modules keep float32."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


# A quadratic zero-sum game with a closed-form Stackelberg gradient -----------------------
# J(x, y) = ½ xᵀAx + xᵀBy + ½ yᵀCy; player 1 (x) maximizes J, player 2 (y) minimizes it.
def quadratic_game(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    n, m = 4, 3
    ma = torch.randn(n, n, generator=g)
    mc = torch.randn(m, m, generator=g)
    a = -(ma @ ma.T + n * torch.eye(n))  # concave in x
    c = mc @ mc.T + m * torch.eye(m)  # convex in y
    b = torch.randn(n, m, generator=g)
    x = torch.randn(n, generator=g, requires_grad=True)
    y = torch.randn(m, generator=g, requires_grad=True)
    j = 0.5 * x @ a @ x + x @ b @ y + 0.5 * y @ c @ y
    return a, b, c, x, y, j


@pytest.mark.parametrize("lam", [0.0, 0.5, 10.0])
def test_quadratic_game_player_1_leading_matches_closed_form(lam: float) -> None:
    a, b, c, x, y, j = quadratic_game()
    (g_leader,), diag = total_derivative(-j, j, [x], [y], lam=lam, cg_iters=50)
    # Paper: ∇^λ J = ∇x J − ∇xy J (∇²y J + λI)⁻¹ ∇y J; the leader descends on −∇^λ J.
    with torch.no_grad():
        grad_x, grad_y = a @ x + b @ y, b.T @ x + c @ y
        expected = grad_x - b @ torch.linalg.solve(c + lam * torch.eye(3), grad_y)
    torch.testing.assert_close(g_leader, -expected, rtol=1e-6, atol=1e-6)
    assert diag["residual_estimate"] < 1e-8


@pytest.mark.parametrize("lam", [0.0, 0.5, 10.0])
def test_quadratic_game_player_2_leading_matches_closed_form(lam: float) -> None:
    a, b, c, x, y, j = quadratic_game(1)
    (g_leader,), _ = total_derivative(j, -j, [y], [x], lam=lam, cg_iters=50)
    # The follower minimizes −J, whose Hessian is −A: λI regularizes −A, never A.
    with torch.no_grad():
        grad_x, grad_y = a @ x + b @ y, b.T @ x + c @ y
        expected = grad_y + b.T @ torch.linalg.solve(-a + lam * torch.eye(4), grad_x)
    torch.testing.assert_close(g_leader, expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("leader", [0, 1])
def test_small_lambda_approaches_the_exact_total_derivative(leader: int) -> None:
    _a, _b, _c, x, y, j = quadratic_game(2)
    losses = (-j, j) if leader == 0 else (j, -j)
    params = ([x], [y]) if leader == 0 else ([y], [x])
    errors = []
    exact, _ = total_derivative(*losses, *params, lam=0.0, cg_iters=50)
    for lam in [1.0, 1e-2, 1e-4, 1e-6]:
        (g,), _ = total_derivative(*losses, *params, lam=lam, cg_iters=50)
        errors.append(float((g - exact[0]).norm()))
    assert errors == sorted(errors, reverse=True) and errors[-1] < 1e-5 * errors[0]


# Tiny networks: the fast path against materialized Hessians and an explicit solve -----
def tiny_game(critic_activation: str = "silu", seed: int = 0, act_dims=(2, 3), bound=None):
    """Tiny actors and critic; `bound`: the critic's bounded head R·tanh(MLP/R) (R = 0.5 is
    on the scale of these critics' outputs, so its curvature shows)."""
    torch.manual_seed(seed)
    obs_dims, state_dim, batch = (3, 4), 5, 16
    actors = (
        Actor(obs_dims[0], act_dims[0], (6, 5), 1.5, "tanh"),
        Actor(obs_dims[1], act_dims[1], (6, 5), 0.7, "relu"),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        critic = Critic(state_dim, act_dims, (7, 6), critic_activation, bound=bound)
    state = torch.randn(batch, state_dim)
    obs = (torch.randn(batch, obs_dims[0]), torch.randn(batch, obs_dims[1]))
    return critic, actors, state, obs


def explicit_leader_gradient(critic, actors, state, obs, leader: int, lam: float, summed=False):
    """g_L = ∇θL f_L − (∂²f_F/∂θF∂θL)ᵀ (H_FF + λI)⁻¹ ∇θF f_L, the paper's total
    derivative, every matrix materialized by torch.func (J a batch mean, or its sum over
    the batch where `summed`)."""
    follower = 1 - leader
    params = [{k: v.detach() for k, v in a.named_parameters()} for a in actors]
    names = [list(p) for p in params]
    shapes = [[v.shape for v in p.values()] for p in params]

    def unflatten(vec, i):
        out, k = {}, 0
        for name, shape in zip(names[i], shapes[i], strict=True):
            n = shape.numel()
            out[name] = vec[k : k + n].view(shape)
            k += n
        return out

    def j_of(th_l, th_f):
        th = [None, None]
        th[leader], th[follower] = unflatten(th_l, leader), unflatten(th_f, follower)
        a0 = functional_call(actors[0], th[0], (obs[0],))
        a1 = functional_call(actors[1], th[1], (obs[1],))
        q = critic(state, a0, a1)
        return q.sum() if summed else q.mean()

    th_l = vector(list(params[leader].values()))
    th_f = vector(list(params[follower].values()))
    sign_l = -1.0 if leader == 0 else 1.0
    f_l = lambda tl, tf: sign_l * j_of(tl, tf)  # noqa: E731
    f_f = lambda tl, tf: -sign_l * j_of(tl, tf)  # noqa: E731
    h_ff = hessian(f_f, argnums=1)(th_l, th_f)
    mixed = jacrev(grad(f_f, argnums=1), argnums=0)(th_l, th_f)  # [j, i] = ∂²f_F/∂θF_j∂θL_i
    b = grad(f_l, argnums=1)(th_l, th_f)
    x = torch.linalg.solve(h_ff + lam * torch.eye(len(th_f)), b)
    direct = grad(f_l, argnums=0)(th_l, th_f)
    return direct - mixed.T @ x, direct, grad(f_f, argnums=1)(th_l, th_f)


@pytest.mark.parametrize("leader", [0, 1])
@pytest.mark.parametrize("lam", [0.5, 5.0])
@pytest.mark.parametrize("bound", [None, 0.5])  # the paper's linear critic head; a bounded one
def test_cg_leader_gradient_equals_explicit_solve(leader: int, lam: float, bound) -> None:
    critic, actors, state, obs = tiny_game(bound=bound)
    expected_l, _, expected_f = explicit_leader_gradient(critic, actors, state, obs, leader, lam)
    for check in (False, True):  # one backward pass of the summed parts, or the two apart
        grads, diag = critic_game_gradients(critic, actors, state, obs, leader=leader, lam=lam,
                                            cg_iters=200, cg_tol=1e-14, check=check)  # fmt: skip
        got_l, got_f = vector(grads[leader]), vector(grads[1 - leader])
        assert diag["nonpositive"] == 0.0
        torch.testing.assert_close(got_l, expected_l, rtol=1e-4, atol=1e-10)
        torch.testing.assert_close(got_f, expected_f, rtol=1e-8, atol=1e-12)
        assert ("implicit_norm" in diag) == check
    assert diag["implicit_norm"] > 0.0


@pytest.mark.parametrize("leader", [0, 1])
def test_lambda_on_the_summed_loss_is_lambda_over_b_on_the_mean(leader: int) -> None:
    """The paper's λ read on a batch-summed J: its total derivative, divided by B, is the
    learner's (mean J) at λ/B, and a learner with lam_unit = "sum" makes that update."""
    critic, actors, state, obs = tiny_game()
    batch = state.shape[0]
    lam = 0.3 * batch  # 0.3 on the mean: the implicit term is large
    summed, _, _ = explicit_leader_gradient(critic, actors, state, obs, leader, lam, summed=True)
    grads, diag = critic_game_gradients(critic, actors, state, obs, leader, lam / batch, 200,
                                        1e-14, check=True)  # fmt: skip
    torch.testing.assert_close(vector(grads[leader]), summed / batch, rtol=1e-7, atol=1e-12)
    assert diag["lam_eff"] == pytest.approx(lam / batch)
    mean, _, _ = explicit_leader_gradient(critic, actors, state, obs, leader, lam)
    apart = torch.linalg.vector_norm(mean - summed / batch) / torch.linalg.vector_norm(mean)
    assert apart > 1e-3  # the two readings differ


def test_a_learner_reading_lambda_on_the_summed_loss_solves_at_lambda_over_b() -> None:
    spec = GameSpec(("a", "b"), (3, 4), (2, 3), (1.5, 0.7), 5)
    config = default_config("cartpoles", "st-maddpg", hidden=(8, 8), batch_size=32)
    mean = MADDPG([config.replace(lam=0.25)], spec)
    summed = MADDPG([config.replace(lam=8.0, lam_unit="sum")], spec)
    assert summed.config.lam_mean == 0.25 and mean.config.lam_mean == 0.25
    summed.load_member_states([mean.member_state(0)])
    g = torch.Generator().manual_seed(1)
    shapes = {"state": 5, "obs0": 3, "obs1": 4, "act0": 2, "act1": 3, "next_state": 5,
              "next_obs0": 3, "next_obs1": 4}  # fmt: skip
    batch = {k: torch.randn(1, 32, n, generator=g) for k, n in shapes.items()}
    batch |= {"reward": torch.randn(1, 32, generator=g), "done": torch.zeros(1, 32)}
    got = [learner.update(batch)[0] for learner in (mean, summed)]
    assert got[0]["lam_eff"] == got[1]["lam_eff"] == pytest.approx(0.25)
    for a, b in zip(mean.actors, summed.actors, strict=True):
        for p, q in zip(a.parameters(), b.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=0, atol=0)
    with pytest.raises(ConfigError, match="lam_unit must be one of mean, sum"):
        config.replace(lam_unit="batch")


@pytest.mark.parametrize("leader", [0, 1])
@pytest.mark.parametrize("bound", [None, 0.5])
def test_one_dimensional_actions_take_the_same_solution(leader: int, bound) -> None:
    """Cartpoles' 1-D actions go a path of their own through the critic's derivatives."""
    critic, actors, state, obs = tiny_game(seed=4, act_dims=(1, 1), bound=bound)
    grads, _ = critic_game_gradients(critic, actors, state, obs, leader, 0.5, 200, 1e-14)
    expected_l, _, expected_f = explicit_leader_gradient(critic, actors, state, obs, leader, 0.5)
    torch.testing.assert_close(vector(grads[leader]), expected_l, rtol=1e-4, atol=1e-10)
    torch.testing.assert_close(vector(grads[1 - leader]), expected_f, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("act_dims", [(2, 3), (1, 1)])
@pytest.mark.parametrize("bound", [None, 0.5])
def test_plain_gradients_are_autograds_of_j(act_dims, bound) -> None:
    """MADDPG's update: −∇θ0 J and ∇θ1 J by the hand-written passes, against autograd."""
    critic, actors, state, obs = tiny_game(seed=6, act_dims=act_dims, bound=bound)
    j = critic(state, actors[0](obs[0]), actors[1](obs[1])).mean()
    got = plain_game_gradients(*one(critic, actors, state, obs))
    for sign, actor, grads in zip((-1.0, 1.0), actors, got, strict=True):
        expected = torch.autograd.grad(sign * j, list(actor.parameters()), retain_graph=True)
        torch.testing.assert_close(
            vector(g[0] for g in grads), vector(expected), rtol=1e-10, atol=1e-12
        )


def test_fast_path_agrees_with_generic_double_backward() -> None:
    critic, actors, state, obs = tiny_game(seed=3)
    j = critic(state, actors[0](obs[0]), actors[1](obs[1])).mean()
    p0, p1 = list(actors[0].parameters()), list(actors[1].parameters())
    generic, _ = total_derivative(-j, j, p0, p1, lam=2.0, cg_iters=300, cg_tol=1e-14)
    fast, _ = critic_game_gradients(critic, actors, state, obs, 0, 2.0, 300, 1e-14)
    torch.testing.assert_close(vector(fast[0]), vector(generic), rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("leader", [0, 1])
def test_large_lambda_gives_plain_gradient_small_lambda_exact_total_derivative(leader) -> None:
    critic, actors, state, obs = tiny_game(seed=1)
    _, direct, _ = explicit_leader_gradient(critic, actors, state, obs, leader, 1.0)
    big, _ = critic_game_gradients(critic, actors, state, obs, leader, 1e9, 50)
    torch.testing.assert_close(vector(big[leader]), direct, rtol=1e-6, atol=1e-12)


def test_relu_critic_kills_the_implicit_term_and_warns() -> None:
    with pytest.warns(UserWarning, match="Stackelberg term vanishes"):
        Critic(5, (2, 3), (7, 6), "relu")
    critic, actors, state, obs = tiny_game("relu")
    _, diag = critic_game_gradients(critic, actors, state, obs, 0, 1.0, 20, check=True)
    assert diag["implicit_norm"] == 0.0
    critic, actors, state, obs = tiny_game("silu")
    _, diag = critic_game_gradients(critic, actors, state, obs, 0, 1.0, 20, check=True)
    assert diag["implicit_norm"] > 0.0


@pytest.mark.parametrize("hidden", [(6,), (6, 5)])
def test_rank_one_tail_products_match_torch_func(hidden) -> None:
    """A ReLU actor with a 1-D action factors its last layers: its gradients (one or two
    cotangents) and (H + λI) v against torch.func on ⟨g, a⟩ + ½ Σ_b c_b (a_b − a_b⁰)²."""
    torch.manual_seed(7)
    actor, batch, lam = Actor(4, 1, hidden, 1.3, "relu"), 9, 0.3
    obs, g, c = torch.randn(batch, 4), torch.randn(batch, 1), torch.randn(batch, 1, 1)
    point = MLPPoint(layers_of(actor), "relu", obs.unsqueeze(0), "tanh", 1.3)
    names = [name for name, _ in actor.named_parameters()]
    theta = [p.detach() for p in actor.parameters()]
    a0 = point.output[0]

    def act(*params):
        return functional_call(actor, dict(zip(names, params, strict=True)), (obs,))

    def objective(*params):
        a = act(*params)
        return (g * a).sum() + 0.5 * (c[:, :, 0] * (a - a0) ** 2).sum()

    two = torch.randn(2, batch, 1)
    jac = jacrev(act, argnums=tuple(range(len(theta))))(*theta)  # [b, 0, *shape] each
    for got, j in zip(point.backward(two.unsqueeze(1)), jac, strict=True):
        torch.testing.assert_close(got[:, 0], torch.einsum("rbk,bk...->r...", two, j))
    point.backward(g.unsqueeze(0))
    hessian_of_point = ParameterHessian(point, c.unsqueeze(0), lam)
    assert hessian_of_point.tail is not None
    tanh_point = MLPPoint(layers_of(actor), "tanh", obs.unsqueeze(0), "tanh", 1.3)
    tanh_point.backward(g.unsqueeze(0))
    assert ParameterHessian(tanh_point, c.unsqueeze(0), lam).tail is None
    h = hessian(lambda th: objective(*unflat_one(th, theta)))(vector(theta))
    v = [torch.randn_like(t) for t in theta]
    out, _ = hessian_of_point.apply([t.unsqueeze(0) for t in v])
    torch.testing.assert_close(vector(out), (h + lam * torch.eye(len(h))) @ vector(v))


def unflat_one(vec, like):
    out, i = [], 0
    for t in like:
        out.append(vec[i : i + t.numel()].view_as(t))
        i += t.numel()
    return out


@pytest.mark.parametrize("activation", ["elu", "softplus", "tanh"])
@pytest.mark.parametrize("leader", [0, 1])
def test_fast_path_with_smooth_activations_equals_explicit_solve(activation, leader) -> None:
    """The fast passes' σ' and σ'' of every smooth activation, in the critic and the
    actors, against the explicit solve."""
    critic, actors, state, obs = tiny_game(critic_activation=activation, seed=8)
    for actor in actors:  # the actors' activation too
        actor.net = Actor(actor.net[0].in_features, actor.net[-1].out_features, (6, 5),
                          actor.act_limit, activation).net  # fmt: skip
        actor.activation = activation
    grads, _ = critic_game_gradients(critic, actors, state, obs, leader, 0.5, 200, 1e-14)
    expected_l, _, expected_f = explicit_leader_gradient(critic, actors, state, obs, leader, 0.5)
    torch.testing.assert_close(vector(grads[leader]), expected_l, rtol=1e-4, atol=1e-10)
    torch.testing.assert_close(vector(grads[1 - leader]), expected_f, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("leader", [0, 1])
def test_the_reference_backend_equals_explicit_solve(leader: int) -> None:
    from stackarena.agents.stackelberg import reference_game_gradients

    critic, actors, state, obs = tiny_game(seed=9)
    grads, diag = reference_game_gradients(
        *one(critic, actors, state, obs), leader, LeaderSolve(0.5, 200, 1e-14, check=True)
    )
    expected_l, _, expected_f = explicit_leader_gradient(critic, actors, state, obs, leader, 0.5)
    torch.testing.assert_close(vector(grads[leader]), expected_l, rtol=1e-4, atol=1e-10)
    torch.testing.assert_close(vector(grads[1 - leader]), expected_f, rtol=1e-8, atol=1e-12)
    assert set(diag) >= {"solver_iterations", "residual_estimate", "implicit_ratio"}


def test_the_fast_path_refuses_networks_it_does_not_model() -> None:
    from torch import nn

    from stackarena.agents.stackelberg import UnsupportedNetworkError, check_fast_path

    _, actors, _, _ = tiny_game()
    check_fast_path(actors[0])  # Linear + tanh: supported
    actors[0].net.insert(1, nn.LayerNorm(6))
    with pytest.raises(UnsupportedNetworkError, match="stackelberg_backend=reference"):
        check_fast_path(actors[0])
    from stackarena.agents.networks import Actor, StackedMLP

    with pytest.raises(UnsupportedNetworkError, match="LayerNorm"):
        StackedMLP([actors[0].net], "tanh")  # stacking would drop it (it used to, silently)
    elu = Actor(3, 2, (6, 5), 1.0, "elu")
    check_fast_path(elu)  # α = 1: modelled
    elu.net[1] = nn.ELU(alpha=2.0)
    with pytest.raises(UnsupportedNetworkError, match=r"ELU\(alpha=2.0\)"):
        check_fast_path(elu)
    with pytest.raises(UnsupportedNetworkError, match="models StackArena's Actor"):
        check_fast_path(nn.Sequential(nn.Linear(3, 2)))
    # a learner on the reference backend takes any network; its update equals the fast one
    spec = GameSpec(("a", "b"), (3, 4), (2, 3), (1.5, 0.7), 5)
    fast = MADDPG([default_config("CompetitiveCartpoles-v0", "st-maddpg", hidden=(8, 8))], spec)
    ref = MADDPG(
        [
            default_config(
                "CompetitiveCartpoles-v0",
                "st-maddpg",
                hidden=(8, 8),
                stackelberg_backend="reference",
            )
        ],
        spec,
    )
    ref.load_member_states([fast.member_state(0)])
    g = torch.Generator().manual_seed(0)
    batch = {
        "state": torch.randn(32, 5, generator=g),
        "obs0": torch.randn(32, 3, generator=g),
        "obs1": torch.randn(32, 4, generator=g),
        "act0": torch.rand(32, 2, generator=g),
        "act1": torch.rand(32, 3, generator=g),
        "reward": torch.randn(32, generator=g),
        "next_state": torch.randn(32, 5, generator=g),
        "next_obs0": torch.randn(32, 3, generator=g),
        "next_obs1": torch.randn(32, 4, generator=g),
        "done": torch.zeros(32),
    }
    batch = {k: v.unsqueeze(0) for k, v in batch.items()}
    fast.update(batch), ref.update(batch)
    for a, b in zip(fast.actors, ref.actors, strict=True):
        for p, q in zip(a.parameters(), b.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
