"""`platform probe`: the dense Hessian against an independent one, the solvers against
exact solves, and the command on a stored run."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
import torch
from torch.func import functional_call, hessian

from stackarena.agents.config import default_config
from stackarena.agents.maddpg import MADDPG
from stackarena.agents.networks import Actor
from stackarena.agents.probe import dense_system, probe
from stackarena.agents.protocols import GameSpec
from stackarena.envs import make
from tests.test_studies import cli


def small_learner(leader: int = 0) -> MADDPG:
    config = default_config("cartpoles", "st-maddpg", hidden=(6, 5), leader=leader, lam=0.5,
                            cg_iters=200, cg_tol=1e-14)  # fmt: skip
    return MADDPG([config], GameSpec.from_env(make("cartpoles")))


def a_batch(learner: MADDPG, size: int = 12) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    spec = learner.spec
    return {
        "state": torch.randn(1, size, spec.state_dim, generator=g),
        "obs0": torch.randn(1, size, spec.obs_dims[0], generator=g),
        "obs1": torch.randn(1, size, spec.obs_dims[1], generator=g),
    }


@pytest.mark.parametrize("leader", [0, 1])
def test_the_dense_hessian_is_torch_funcs(leader: int) -> None:
    learner = small_learner(leader)
    learner.critic.double()
    for a in learner.actors:
        a.double()
    batch = {k: v.double() for k, v in a_batch(learner).items()}
    h, gn, b = dense_system(learner, batch, leader)
    # an independent follower: a single Actor holding member 0's parameters
    spec, stacked = learner.spec, learner.actors[1 - leader]
    f = 1 - leader
    follower = Actor(spec.obs_dims[f], spec.act_dims[f], (6, 5), stacked.act_limit, "relu")
    follower.load_state_dict(stacked.net.member_state(0))
    follower.double()
    names = [n for n, _ in follower.named_parameters()]
    shapes = [p.shape for _, p in follower.named_parameters()]
    theta = torch.cat([p.detach().reshape(-1) for p in follower.parameters()])
    sign_l = -1.0 if leader == 0 else 1.0

    def f_follower(vec: torch.Tensor) -> torch.Tensor:
        params, i = {}, 0
        for name, shape in zip(names, shapes, strict=True):
            params[name] = vec[i : i + shape.numel()].view(shape)
            i += shape.numel()
        acts = [learner.actors[0](batch["obs0"]), learner.actors[1](batch["obs1"])]
        acts[f] = functional_call(follower, params, (batch[f"obs{f}"][0],)).unsqueeze(0)
        return -sign_l * learner.critic(batch["state"], *acts).mean()

    torch.testing.assert_close(h, hessian(f_follower)(theta), rtol=1e-8, atol=1e-12)
    assert torch.linalg.eigvalsh(gn).min() > -1e-12  # the Gauss–Newton part is PSD
    assert b.shape == theta.shape


def test_converged_solvers_match_the_exact_solves() -> None:
    learner = small_learner()
    spectra, rows = probe(learner, [a_batch(learner)], 0)
    (spectrum,) = spectra
    assert spectrum.lam_min <= spectrum.lam_max and spectrum.parameters == len(spectrum.eigenvalues)
    by = {r.solver: r for r in rows}
    assert set(by) == {"cg", "minres", "damped", "gauss-newton"}
    for name in ("minres", "gauss-newton"):  # (cg and damped may meet negative curvature)
        assert by[name].cosine_own == pytest.approx(1.0, abs=1e-6)
        assert by[name].residual_own < 1e-6
    assert by["minres"].residual_true < 1e-6


def test_the_probe_command_on_a_stored_run(copy_trained, capsys, tmp_path: Path) -> None:
    root = copy_trained("probe")
    with sqlite3.connect(root / "arena.db") as c:
        run_id = c.execute("select id from runs where algo = 'st-maddpg' order by id").fetchone()[0]
    code, out, err = cli(capsys, "probe", "tiny", "--run", str(run_id), "--batches", "1",
                         "--root", str(root), "--out", str(tmp_path))  # fmt: skip
    assert code == 0, err
    assert f"probe of tiny run {run_id}" in out and "gauss-newton" in out
    assert (tmp_path / f"probe-tiny-run{run_id}-step300.png").stat().st_size > 1000
    code, _, err = cli(capsys, "probe", "tiny", "--run", str(run_id), "--step", "7",
                       "--root", str(root))  # fmt: skip
    assert code == 2 and err.count("\n") == 1 and "no checkpoint at step 7" in err
