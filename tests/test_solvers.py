"""The registered solvers of the Stackelberg system against dense linear algebra (float64)."""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call, jacrev

from stackarena.agents import solvers
from stackarena.agents.solvers import SOLVERS, solver
from stackarena.agents.solvers.base import Scalars, Solution, Solver, System
from stackarena.agents.solvers.gauss_newton import psd_part
from stackarena.agents.solvers.solve import solve
from stackarena.agents.stackelberg import LeaderSolve, critic_game_gradients
from tests.test_stackelberg import (  # noqa: F401 (double_precision: an autouse fixture)
    double_precision,
    explicit_leader_gradient,
    one,
    tiny_game,
    vector,
)


def matrix_system(a: torch.Tensor, b: torch.Tensor, lam: float, iters: int, tol=1e-14):
    """(A_k + λI) x = b_k per member, A (K, N, N); out(v) = v, so a solver returns x.
    The matrix is both the system's Hessian and its Gauss–Newton curvature."""

    def make():
        return lambda v: ((a @ v.unsqueeze(-1)).squeeze(-1) + lam * v, v.clone())

    return System(b, lam, iters, tol, {"hessian": make, "gauss-newton": make})


def spd_blocks(members: int, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(members, n, n, generator=g)
    return m @ m.transpose(1, 2) + 0.5 * torch.eye(n)


def dense(a: torch.Tensor, b: torch.Tensor, lam: float) -> torch.Tensor:
    return torch.linalg.solve(a + lam * torch.eye(a.shape[-1]), b.unsqueeze(-1)).squeeze(-1)


@pytest.mark.parametrize("name", list(SOLVERS))
@pytest.mark.parametrize("members", [1, 3])  # scalars on the host (K ≤ 2) and as tensors
def test_every_solver_equals_the_dense_solve_on_positive_definite_systems(name, members):
    a = spd_blocks(members, 7, seed=1)
    b = torch.randn(members, 7, generator=torch.Generator().manual_seed(2))
    part = solver(name)
    system = matrix_system(a, b, 0.3, iters=60)
    solution = part.solve(system, part.initial_state(members, 0.3))
    torch.testing.assert_close(solution.out, dense(a, b, 0.3), rtol=0, atol=1e-8)
    assert (solution.stats["nonpositive"] == 0).all()
    assert (solution.stats["truncated"] == 0).all()


def indefinite(n: int = 6, seed: int = 3) -> torch.Tensor:
    """A symmetric nonsingular matrix with eigenvalues of both signs."""
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(n, n, generator=g))
    values = torch.tensor([-3.0, -1.0, 0.5, 1.0, 2.0, 4.0])
    return (q * values) @ q.T


def test_minres_solves_an_indefinite_system_that_cg_truncates() -> None:
    a = indefinite().unsqueeze(0)
    b = torch.randn(1, 6, generator=torch.Generator().manual_seed(4))
    expected = dense(a, b, 0.2)
    found = solver("minres").solve(matrix_system(a, b, 0.2, iters=30), {})
    torch.testing.assert_close(found.out, expected, rtol=0, atol=1e-8)
    assert found.stats["nonpositive"][0] == 1 and found.stats["truncated"][0] == 0
    assert found.stats["min_curvature"][0] <= 0
    cg = solver("cg").solve(matrix_system(a, b, 0.2, iters=30), {})
    assert cg.stats["truncated"][0] == 1 and cg.stats["nonpositive_at"][0] >= 1
    assert torch.linalg.vector_norm(cg.out - expected) > 0.1


def coauthor_cg(a: torch.Tensor, b: torch.Tensor, steps: int) -> torch.Tensor:
    """The co-author's CG loop, written out plainly in float64: x₀ = 0, α = rᵀr / pᵀAp
    whatever its sign, stop once rᵀr < 1e-18."""
    x, r = torch.zeros_like(b), b.clone()
    p, rdotr = r.clone(), torch.dot(r, r)
    for _ in range(steps):
        ap = a @ p
        alpha = rdotr / torch.dot(p, ap)
        x = x + alpha * p
        r = r - alpha * ap
        new_rdotr = torch.dot(r, r)
        p = r + (new_rdotr / rdotr) * p
        rdotr = new_rdotr
        if rdotr < 1e-18:
            break
    return x


@pytest.mark.parametrize("steps", [1, 2, 3, 5, 6])
def test_cg_reference_is_the_coauthors_loop_step_by_step_on_an_indefinite_system(steps):
    a = indefinite().unsqueeze(0)
    b = torch.randn(1, 6, generator=torch.Generator().manual_seed(4))
    found = solver("cg-reference").solve(matrix_system(a, b, 0.2, iters=steps), {})
    shifted = a[0] + 0.2 * torch.eye(6)
    torch.testing.assert_close(
        found.out[0], coauthor_cg(shifted, b[0], steps), rtol=1e-10, atol=1e-12
    )
    assert found.stats["truncated"][0] == 0 and found.stats["iterations"][0] == steps
    if steps == 6:  # n steps of CG without breakdown: the exact solve, indefinite or not
        torch.testing.assert_close(found.out, dense(a, b, 0.2), rtol=0, atol=1e-8)


def test_cg_reference_reports_the_curvature_that_cg_stops_at() -> None:
    a = indefinite().unsqueeze(0)
    b = torch.randn(1, 6, generator=torch.Generator().manual_seed(4))
    ref = solver("cg-reference").solve(matrix_system(a, b, 0.2, iters=6), {})
    cut = solver("cg").solve(matrix_system(a, b, 0.2, iters=6), {})
    assert ref.stats["nonpositive"][0] == 1 and ref.stats["truncated"][0] == 0
    assert ref.stats["nonpositive_at"][0] == cut.stats["nonpositive_at"][0] >= 1
    assert ref.stats["min_curvature"][0] <= 0
    # until the first non-positive direction the two take the same steps
    first = int(cut.stats["nonpositive_at"][0])
    if first > 1:
        early = solver("cg-reference").solve(matrix_system(a, b, 0.2, iters=first - 1), {})
        torch.testing.assert_close(early.out, cut.out, rtol=0, atol=1e-12)


def test_damped_solves_the_shifted_system_it_reports_and_keeps_its_shift() -> None:
    a = indefinite().unsqueeze(0)
    b = torch.randn(1, 6, generator=torch.Generator().manual_seed(5))
    part = solver("damped")
    found = part.solve(matrix_system(a, b, 0.2, iters=60), part.initial_state(1, 0.2))
    lam_eff = float(found.stats["lam_eff"][0])
    assert lam_eff > 3.0  # the shift made H + λ_eff I positive definite (λ_min = −3)
    torch.testing.assert_close(found.out, dense(a, b, lam_eff), rtol=0, atol=1e-8)
    assert found.stats["truncated"][0] == 0 and found.stats["restarts"][0] >= 1
    assert float(found.state["shift"][0]) == pytest.approx(lam_eff - 0.2)
    # a positive definite solve next: no restart, and the shift decays towards λ
    spd = spd_blocks(1, 6, seed=6)
    again = part.solve(matrix_system(spd, b, 0.2, iters=60), found.state)
    assert again.stats["restarts"][0] == 0
    assert float(again.state["shift"][0]) == pytest.approx(0.5 * (lam_eff - 0.2))


def test_members_solved_together_equal_each_solved_alone() -> None:
    """Members that converge, meet negative curvature, run out of products or have b = 0:
    each member's solution and stats are those of its own solve, for every solver."""
    g = torch.Generator().manual_seed(1)
    n = 6
    blocks = [spd_blocks(1, n, 7)[0], indefinite(), spd_blocks(1, n, 8)[0] * 1e-3,
              spd_blocks(1, n, 9)[0]]  # fmt: skip
    a = torch.stack(blocks)
    b = torch.randn(4, n, generator=g)
    b[3] = 0.0
    for name in SOLVERS:
        part = solver(name)
        together = part.solve(matrix_system(a, b, 0.1, 4, 1e-8), part.initial_state(4, 0.1))
        for k in range(4):
            alone = part.solve(
                matrix_system(a[k : k + 1], b[k : k + 1], 0.1, 4, 1e-8),
                part.initial_state(1, 0.1),
            )
            x_alone = torch.zeros(n) if alone.out is None else alone.out[0]  # None: x = 0
            torch.testing.assert_close(together.out[k], x_alone, rtol=0, atol=1e-10)
            for stat, value in alone.stats.items():
                assert float(together.stats[stat][k]) == pytest.approx(
                    float(value[0]), rel=1e-10, abs=1e-12
                ), (name, k, stat)
        assert together.stats["iterations"][3] == 0


def test_host_and_device_scalars_take_the_same_steps(monkeypatch) -> None:
    a = torch.stack([indefinite(), spd_blocks(1, 6, 3)[0]])
    b = torch.randn(2, 6, generator=torch.Generator().manual_seed(3))
    runs = []
    for host_members in (2, 0):  # K = 2 on the host, then as (K,) tensors
        monkeypatch.setattr("stackarena.agents.solvers.base.HOST_MEMBERS", host_members)
        assert Scalars(b).host == (host_members == 2)
        runs.append(
            {
                n: solver(n).solve(matrix_system(a, b, 0.1, 5), solver(n).initial_state(2, 0.1))
                for n in SOLVERS
            }
        )
    for name in SOLVERS:
        torch.testing.assert_close(runs[0][name].out, runs[1][name].out, rtol=0, atol=1e-10)
        for stat in runs[0][name].stats:
            torch.testing.assert_close(runs[0][name].stats[stat], runs[1][name].stats[stat])


@pytest.mark.parametrize("name", list(SOLVERS))
def test_the_measured_residuals_are_those_of_the_solution(name) -> None:
    a = indefinite().unsqueeze(0)
    b = torch.randn(1, 6, generator=torch.Generator().manual_seed(8))
    part = solver(name)
    out, found, _ = solve(name, matrix_system(a, b, 0.5, 3), part.initial_state(1, 0.5), True)
    x = out[0]
    h = a[0] + 0.5 * torch.eye(6)
    true = torch.linalg.vector_norm(h @ x - b[0]) / torch.linalg.vector_norm(b[0])
    own = h + (float(found["lam_eff"][0]) - 0.5) * torch.eye(6)
    own_residual = torch.linalg.vector_norm(own @ x - b[0]) / torch.linalg.vector_norm(b[0])
    assert float(found["residual_true"][0]) == pytest.approx(float(true), rel=1e-10)
    assert float(found["residual_own"][0]) == pytest.approx(float(own_residual), rel=1e-10)
    rayleigh = b[0] @ a[0] @ b[0] / (b[0] @ b[0])
    assert float(found["rayleigh"][0]) == pytest.approx(float(rayleigh), rel=1e-10)


def test_psd_part_projects_onto_the_cone() -> None:
    c = indefinite().unsqueeze(0)
    p = psd_part(c)[0]
    values = torch.linalg.eigvalsh(p)
    assert values.min() > -1e-12
    torch.testing.assert_close(torch.sort(values).values, torch.tensor([0, 0, 0.5, 1, 2, 4.0]))
    torch.testing.assert_close(
        psd_part(torch.tensor([[[-2.0]], [[3.0]]])), torch.tensor([[[0.0]], [[3.0]]])
    )


def dense_gauss_newton_solution(critic, actors, state, obs, leader, lam):
    """x = (G + λI)⁻¹ ∇θF f_L with the dense GGN G = Σ_b J_bᵀ [∂²f_F/∂a²]₊,b J_b in
    place of the follower's Hessian (every matrix materialized)."""
    follower = 1 - leader
    sign_l = -1.0 if leader == 0 else 1.0
    actor_f = actors[follower]
    params = {k: v.detach() for k, v in actor_f.named_parameters()}
    names, shapes = list(params), [v.shape for v in params.values()]

    def actions(theta):
        out, i = {}, 0
        for name, shape in zip(names, shapes, strict=True):
            out[name] = theta[i : i + shape.numel()].view(shape)
            i += shape.numel()
        return functional_call(actor_f, out, (obs[follower],))

    theta = vector(list(params.values()))
    jac = jacrev(actions)(theta)  # (B, d, N)
    a_f = actor_f(obs[follower]).detach().requires_grad_(True)
    others = [actors[0](obs[0]).detach(), actors[1](obs[1]).detach()]
    others[follower] = a_f
    q = critic(state, *others)
    (g,) = torch.autograd.grad(q.sum(), a_f, create_graph=True)
    q_aa = torch.stack(
        [torch.autograd.grad(g[:, i].sum(), a_f, retain_graph=True)[0] for i in range(g.shape[1])],
        dim=1,
    )
    c_plus = psd_part(q_aa * (-sign_l / state.shape[0]))
    ggn = torch.einsum("bin,bij,bjm->nm", jac, c_plus, jac)
    _, _, grad_f = explicit_leader_gradient(critic, actors, state, obs, leader, lam)
    # b = ∇θF f_L = −∇θF f_F
    x = torch.linalg.solve(ggn + lam * torch.eye(len(theta)), -grad_f)
    return x


@pytest.mark.parametrize("leader", [0, 1])
@pytest.mark.parametrize("backend", ["fast", "reference"])
@pytest.mark.parametrize("bound", [None, 0.5])  # the critic's linear or bounded head
def test_gauss_newton_equals_the_dense_ggn_solve(leader, backend, bound) -> None:
    """Both backends' gauss-newton leader gradients equal the one from the dense GGN
    solve: the implicit term computed from x = (G + λI)⁻¹ b by the exact solve."""
    from stackarena.agents.stackelberg import reference_game_gradients

    critic, actors, state, obs = tiny_game(seed=11, bound=bound)
    x = dense_gauss_newton_solution(critic, actors, state, obs, leader, 0.7)
    # the leader's gradient from that x: g_L = ∇θL f_L − (∂²f_F/∂θL∂θF)ᵀ x
    follower = 1 - leader
    sign_l = -1.0 if leader == 0 else 1.0
    j = critic(state, actors[0](obs[0]), actors[1](obs[1])).mean()
    pl, pf = list(actors[leader].parameters()), list(actors[follower].parameters())
    grad_ff = torch.autograd.grad(-sign_l * j, pf, create_graph=True)
    mixed = torch.autograd.grad(vector(grad_ff), pl, x, retain_graph=True)
    direct = torch.autograd.grad(sign_l * j, pl)
    expected = vector(direct) - vector(mixed)
    request = LeaderSolve(0.7, 300, 1e-14, "gauss-newton")
    run = critic_game_gradients if backend == "fast" else reference_game_gradients
    grads, diag = run(*one(critic, actors, state, obs), leader, request)
    torch.testing.assert_close(vector(g[0] for g in grads[leader]), expected, rtol=1e-6, atol=1e-10)
    assert float(diag["truncated"][0]) == 0


@pytest.mark.parametrize("name", list(SOLVERS))
@pytest.mark.parametrize("bound", [None, 0.5])
def test_fast_and_reference_backends_agree_for_every_solver(name, bound) -> None:
    from stackarena.agents.stackelberg import reference_game_gradients

    critic, actors, state, obs = tiny_game(seed=12, bound=bound)
    results = []
    for run in (critic_game_gradients, reference_game_gradients):
        request = LeaderSolve(0.4, 6, 1e-14, name, solver(name).initial_state(1, 0.4), True)
        results.append(run(*one(critic, actors, state, obs), 0, request))
    (fast, fast_diag), (ref, ref_diag) = results
    for g_fast, g_ref in zip(fast[0], ref[0], strict=True):
        torch.testing.assert_close(g_fast, g_ref, rtol=1e-6, atol=1e-10)
    for key in ("residual_own", "residual_true", "rayleigh", "lam_eff", "truncated"):
        torch.testing.assert_close(fast_diag[key], ref_diag[key], rtol=1e-6, atol=1e-10)


def test_each_solvers_population_equals_its_members_alone() -> None:
    """Three members stacked, each solver: every member's gradient and stats are those of
    its own solve (1e-10)."""
    games = [tiny_game(seed=s) for s in (20, 21, 22)]
    from stackarena.agents.networks import StackedActor, StackedCritic

    critic = StackedCritic([g[0] for g in games])
    actors = tuple(StackedActor([g[1][i] for g in games]) for i in range(2))
    state = torch.stack([g[2] for g in games])
    obs = tuple(torch.stack([g[3][i] for g in games]) for i in range(2))
    for name in SOLVERS:
        init = solver(name).initial_state
        together, diag = critic_game_gradients(
            critic, actors, state, obs, 1, LeaderSolve(0.3, 5, 1e-14, name, init(3, 0.3), True)
        )
        for k, game in enumerate(games):
            alone, alone_diag = critic_game_gradients(
                *one(*game), 1, LeaderSolve(0.3, 5, 1e-14, name, init(1, 0.3), True)
            )
            for player in range(2):
                for g_all, g_one in zip(together[player], alone[player], strict=True):
                    torch.testing.assert_close(g_all[k], g_one[0], rtol=0, atol=1e-10)
            for key, value in alone_diag.items():
                torch.testing.assert_close(diag[key][k], value[0], rtol=1e-8, atol=1e-10)


def test_a_new_solver_is_one_class_and_one_entry(monkeypatch) -> None:
    """A solver defined here (steepest descent with an exact line search), registered in
    `SOLVERS`, is a config value, trains, and reports its stats like the others."""
    from stackarena.agents.config import default_config
    from stackarena.agents.train import train
    from stackarena.envs import make

    class Steepest(Solver):
        name = "steepest"
        summary = "steepest descent on H + λI"

        def solve(self, system: System, state) -> Solution:
            op, b = system.operator("hessian"), system.b
            s = Scalars(b)
            r, x = b.clone(), None
            for _ in range(system.iters):
                ar, out_r = op(r)
                alpha = s.column(s.dots(r, r) / s.safe(s.dots(r, ar)))
                x = out_r * alpha if x is None else x.addcmul_(out_r, alpha)
                r = r - ar * alpha
            zero = s.full(0.0)
            norm = s.sqrt(s.dots(r, r)) / s.safe(s.sqrt(s.dots(b, b)))
            found = solvers.base.stats(
                s, s.full(system.iters), zero, zero > 0, norm, s.full(float("inf")),
                s.full(system.lam),
            )  # fmt: skip
            return Solution(x, found)

    monkeypatch.setitem(SOLVERS, "steepest", f"{__name__}:Steepest")
    globals()["Steepest"] = Steepest
    torch.set_default_dtype(torch.float32)
    config = default_config(
        "cartpoles", "st-maddpg", steps=300, warmup_steps=100, update_after=50,
        batch_size=16, hidden=(8, 8), log_every=150, checkpoint_every=0, solver="steepest",
        residual_every=2,
    )  # fmt: skip
    result = train(config, make("cartpoles"))
    assert result.final_metrics["update/solver_iterations"] == 5
    assert 0 <= result.final_metrics["update/residual_true"] < 10


@pytest.mark.parametrize("name", list(SOLVERS))
@pytest.mark.parametrize("backend", ["fast", "reference"])
def test_a_renamed_solver_trains_as_itself_on_both_backends(name, backend, monkeypatch):
    """Every registered solver, registered again under another name: the learner asks a
    solver what it solves (its curvature), never its name, so the copy trains on either
    backend and takes the original's steps."""
    from stackarena.agents.config import default_config
    from stackarena.agents.maddpg import MADDPG
    from stackarena.agents.protocols import GameSpec

    monkeypatch.setitem(SOLVERS, f"renamed-{name}", SOLVERS[name])
    spec = GameSpec(("a", "b"), (3, 4), (2, 3), (1.5, 0.7), 5)
    g = torch.Generator().manual_seed(2)
    widths = {"state": 5, "obs0": 3, "obs1": 4, "act0": 2, "act1": 3, "next_state": 5,
              "next_obs0": 3, "next_obs1": 4}  # fmt: skip
    batch = {k: torch.randn(1, 16, n, generator=g) for k, n in widths.items()}
    batch |= {"reward": torch.randn(1, 16, generator=g), "done": torch.zeros(1, 16)}
    learners = []
    for solver_name in (name, f"renamed-{name}"):
        config = default_config("cartpoles", "st-maddpg", hidden=(6, 6), batch_size=16,
                                solver=solver_name, stackelberg_backend=backend)  # fmt: skip
        learners.append(MADDPG([config], spec))
    learners[1].load_member_states([learners[0].member_state(0)])
    metrics = [learner.update(batch)[0] for learner in learners]
    assert metrics[0]["solver_iterations"] == metrics[1]["solver_iterations"] > 0
    for a, b in zip(learners[0].actors, learners[1].actors, strict=True):
        for p, q in zip(a.parameters(), b.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=0, atol=0)


@pytest.mark.parametrize("name", list(SOLVERS))
def test_a_kept_workspace_carries_nothing_from_one_update_to_the_next(name) -> None:
    """The blocks a learner keeps between leader updates (its `Workspace`: the solver's
    scratch vectors, the gradients' rows) hold nothing a later update reads: after an
    update of another game and a checked one, an update equals the same update on a
    fresh workspace, gradients and stats alike."""
    games = [one(*tiny_game(seed=s)) for s in (30, 31)]
    init = solver(name).initial_state
    kept = LeaderSolve(0.3, 4, 1e-14, name, init(1, 0.3))
    for game, check in ((games[0], False), (games[0], True), (games[1], False)):
        kept.state, kept.check = init(1, 0.3), check
        grads, diag = critic_game_gradients(*game, 0, kept)
    fresh_grads, fresh_diag = critic_game_gradients(
        *games[1], 0, LeaderSolve(0.3, 4, 1e-14, name, init(1, 0.3))
    )
    assert diag.keys() == fresh_diag.keys()
    for player in range(2):
        for got, expected in zip(grads[player], fresh_grads[player], strict=True):
            torch.testing.assert_close(got, expected, rtol=0, atol=0)
    for key, value in fresh_diag.items():
        torch.testing.assert_close(diag[key], value, rtol=0, atol=0)
