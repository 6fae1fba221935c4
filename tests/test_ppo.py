"""PPO and ST-PPO: the objective and GAE by hand, update counts, a short run."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from stackarena.agents.actor_policy import ActorPolicy
from stackarena.agents.checkpoint import load_checkpoint
from stackarena.agents.ppo import PPOConfig, clipped_objective, gae
from stackarena.agents.train import train
from stackarena.envs import make

SMALL = {"rollout_steps": 200, "pi_iters": 10, "v_iters": 5, "hidden": (16, 16)}


def test_gae_and_returns_by_hand() -> None:
    r = np.array([1.0, 0.0, 2.0])
    v = np.array([0.5, 0.4, 0.3])
    gamma, lam = 0.9, 0.8
    # not terminated: bootstrap from V(o_3) = 0.2
    adv, ret = gae(r, v, 0.2, np.zeros(3), gamma, lam)
    d2 = 2.0 + 0.9 * 0.2 - 0.3
    d1 = 0.0 + 0.9 * 0.3 - 0.4
    d0 = 1.0 + 0.9 * 0.4 - 0.5
    expected = [d0 + 0.72 * (d1 + 0.72 * d2), d1 + 0.72 * d2, d2]
    np.testing.assert_allclose(adv, expected)
    np.testing.assert_allclose(ret, np.array(expected) + v)
    # terminated at the last step: no bootstrap, whatever the last value
    adv_t, _ = gae(r, v, 123.0, np.array([0.0, 0.0, 1.0]), gamma, lam)
    assert adv_t[2] == pytest.approx(2.0 - 0.3)


def test_clipped_objective_by_hand() -> None:
    logp_old = torch.log(torch.tensor([0.5, 0.5, 0.5]))
    logp = torch.log(torch.tensor([0.75, 0.25, 0.55]))  # ratios 1.5, 0.5, 1.1
    adv = torch.tensor([1.0, -1.0, 2.0])
    # min(1.5, 1.2)·1 = 1.2; min(0.5·−1, 0.8·−1) = −0.8; min(1.1·2, 1.1·2) = 2.2
    got = clipped_objective(logp, logp_old, adv, clip=0.2)
    assert float(got) == pytest.approx((1.2 - 0.8 + 2.2) / 3)


@pytest.mark.parametrize("leader", [0, 1])
def test_st_ppo_follower_takes_k_times_the_leaders_steps(leader: int) -> None:
    cfg = PPOConfig(algo="st-ppo", leader=leader, k=5, steps=400, **SMALL)
    assert cfg.policy_iters()[1 - leader] == 5 * cfg.policy_iters()[leader] == 10
    logged = []
    train(cfg, make("cartpoles"), on_metrics=lambda s, m: logged.append(m))
    steps = [m for m in logged if "update/policy_steps_0" in m]
    assert len(steps) == 2
    for m in steps:
        assert m[f"update/policy_steps_{1 - leader}"] == 5 * m[f"update/policy_steps_{leader}"]
    assert PPOConfig(**SMALL).policy_iters() == (10, 10)


def test_short_ppo_run_finite_losses_and_checkpoint_round_trip(tmp_path: Path) -> None:
    logged = []
    result = train(
        PPOConfig(steps=600, checkpoint_every=200, **SMALL),
        make("cartpoles"),
        run_dir=tmp_path,
        on_metrics=lambda s, m: logged.append(m),
    )
    losses = [v for m in logged for k, v in m.items() if "loss" in k]
    assert len(losses) == 3 * 4 and all(math.isfinite(x) for x in losses)
    assert sorted(p.name for p in tmp_path.glob("actors-*.pt"))[-1] == "actors-000000600.pt"
    policy = ActorPolicy.from_checkpoint(result.last_checkpoint, player=0)
    saved = load_checkpoint(result.last_checkpoint)["learner"]["actors"][0]
    for key, value in policy.actor.state_dict().items():
        assert torch.equal(value, saved[key])
    assert policy.act(np.zeros((2, 10), np.float32)).shape == (2, 1)


def test_interrupted_ppo_run_resumes_with_the_same_numbers(tmp_path: Path) -> None:
    cfg = PPOConfig(steps=600, checkpoint_every=200, **SMALL)
    straight = train(cfg, make("cartpoles"), run_dir=tmp_path / "a")

    class Stop(Exception):
        pass

    def stop(step: int, metrics: dict) -> None:
        if step > 450:
            raise Stop

    with pytest.raises(Stop):
        train(cfg, make("cartpoles"), run_dir=tmp_path / "b", on_metrics=stop)
    resumed = train(cfg, make("cartpoles"), run_dir=tmp_path / "b")
    a = load_checkpoint(straight.last_checkpoint)["learner"]["actors"]
    b = load_checkpoint(resumed.last_checkpoint)["learner"]["actors"]
    for sa, sb in zip(a, b, strict=True):
        assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_bad_ppo_config_is_refused() -> None:
    with pytest.raises(ValueError, match="st-ppo needs leader"):
        PPOConfig(algo="st-ppo")
    with pytest.raises(ValueError, match="rollout_steps"):
        PPOConfig(rollout_steps=0)
