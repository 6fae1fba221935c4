"""`platform probe`: the dense Hessian against an independent one, the solvers against
exact solves, and the command on a stored run."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.func import functional_call, hessian

from stackarena.agents.checkpoint import load_checkpoint
from stackarena.agents.config import default_config
from stackarena.agents.critics import discounted_returns, play, q_over_return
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
    assert set(by) == {"cg", "cg-reference", "minres", "damped", "gauss-newton"}
    # (cg stops at negative curvature, damped shifts it away; cg-reference goes through)
    for name in ("minres", "gauss-newton", "cg-reference"):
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


def test_a_committed_run_keeps_its_critic_and_is_probed_without_its_state(
    copy_trained, capsys, tmp_path: Path
) -> None:
    """A committed store keeps actors and final critics, not states: the probe then draws
    its batches by playing the final actors, and its critic is what the state held."""
    root = copy_trained("committed")
    with sqlite3.connect(root / "arena.db") as c:
        run_id, path = c.execute(
            "select r.id, k.path from runs r join checkpoints k on k.run_id = r.id "
            "where r.algo = 'st-maddpg' order by r.id, k.step desc"
        ).fetchone()
    actors = root / path
    critic = actors.with_name(actors.name.replace("actors-", "critic-"))
    state = actors.with_name(actors.name.replace("actors-", "state-"))
    saved = load_checkpoint(state)["learner"]["critic"]
    kept = load_checkpoint(critic)
    assert critic.stat().st_size < actors.stat().st_size * 10 and set(kept) >= {"critic", "step"}
    for name, tensor in saved.items():
        assert torch.equal(kept["critic"][name], tensor)
    for old in actors.parent.glob("state-*.pt"):
        old.unlink()
    code, out, err = cli(capsys, "probe", "tiny", "--run", str(run_id), "--batches", "1",
                         "--root", str(root), "--out", str(tmp_path))  # fmt: skip
    assert code == 0, err
    assert "batches drawn by playing its actors" in out and "cg-reference" in out
    critic.unlink()
    code, _, err = cli(capsys, "probe", "tiny", "--run", str(run_id), "--root", str(root))
    assert code == 2 and "is not kept on disk, nor its critic" in err


def test_the_critic_check_sets_q_against_the_returns_of_the_actors_play(
    copy_trained, capsys
) -> None:
    root = copy_trained("critics")
    code, _, err = cli(capsys, "critic-check", "tiny", "--episodes", "2", "--root", str(root))
    assert code == 0, err
    with sqlite3.connect(root / "arena.db") as c:
        stored = c.execute(
            "select run_id, name, value from metrics where name like 'eval/%'"
        ).fetchall()
    runs = {r for r, _, _ in stored}
    assert len(runs) == 4  # every finished run once
    by = {(r, n): v for r, n, v in stored}
    for r in runs:
        assert by[(r, "eval/q_states")] > 0
        if (r, "eval/q_over_return") in by:  # stored only where the mean return is > 0
            ratio = by[(r, "eval/q_mean")] / by[(r, "eval/mc_return")]
            assert by[(r, "eval/q_over_return")] == pytest.approx(ratio)
    code, _, _ = cli(capsys, "critic-check", "tiny", "--episodes", "2", "--root", str(root))
    with sqlite3.connect(root / "arena.db") as c:
        count = c.execute("select count(*) from metrics where name like 'eval/%'").fetchone()[0]
    assert code == 0 and count == len(stored)  # idempotent: nothing stored twice


def test_discounted_returns_and_the_kept_states_of_the_check() -> None:
    rewards = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(discounted_returns(rewards, 0.5), [1 + 1 + 0.75, 2 + 1.5, 3])
    learner = small_learner()
    env = make("cartpoles")
    found = q_over_return(learner, env, episodes=2, seed=3)
    played = play(learner, env, 2, seed=3)
    # a terminated episode's every state is kept; a truncated one's last ⌈log 0.05/log γ⌉ not
    tail = int(np.ceil(np.log(0.05) / np.log(learner.config.gamma)))
    expected = sum(len(e.reward) if e.terminated else max(0, len(e.reward) - tail)
                   for e in played)  # fmt: skip
    assert found.states == expected
