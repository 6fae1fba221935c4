"""HopperAdversary-v0 against PettingZoo's checks and Gymnasium's Hopper-v5."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from stackarena.envs import make


def test_the_force_lands_on_the_foot_in_fx_fz_and_is_cleared_on_reset() -> None:
    env = make("hopper", max_force=2.0)
    env.reset(seed=0)
    env.step({"hopper": np.zeros(3), "adversary": np.array([0.5, -0.25])})
    applied = env.data.xfrc_applied
    np.testing.assert_array_equal(applied[env.foot], [1.0, 0.0, -0.5, 0.0, 0.0, 0.0])
    others = np.delete(applied, env.foot, axis=0)
    assert not others.any()
    env.step({"hopper": np.zeros(3), "adversary": np.array([3.0, 0.0])})  # clipped to the bound
    assert env.data.xfrc_applied[env.foot][0] == 2.0
    env.reset(seed=1)
    assert not env.data.xfrc_applied.any()


def test_a_push_moves_the_foot_along_the_force() -> None:
    def foot_after(push: tuple[float, float]) -> np.ndarray:
        env = make("hopper", max_force=100.0)
        env.reset(seed=0)
        for _ in range(5):
            env.step({"hopper": np.zeros(3), "adversary": np.array(push)})
        return env.data.xpos[env.foot].copy()

    still = foot_after((0.0, 0.0))
    assert foot_after((1.0, 0.0))[0] > still[0] > foot_after((-1.0, 0.0))[0]
    assert foot_after((0.0, 1.0))[2] > still[2]


def test_zero_force_is_gymnasium_hopper_v5_step_for_step() -> None:
    ours = make("hopper")
    ours.reset(seed=0)
    theirs = gym.make("Hopper-v5").unwrapped
    obs_theirs, _ = theirs.reset(seed=3)
    ours.data.qpos[:] = theirs.data.qpos
    ours.data.qvel[:] = theirs.data.qvel
    ours.data.qacc_warmstart[:] = theirs.data.qacc_warmstart
    mujoco.mj_forward(ours.model, ours.data)
    rng = np.random.default_rng(0)
    for _ in range(200):
        action = rng.uniform(-1, 1, 3).astype(np.float32)
        obs, rewards, terms, _, _ = ours.step({"hopper": action, "adversary": np.zeros(2)})
        obs_theirs, reward_theirs, terminated, _, _ = theirs.step(action)
        np.testing.assert_allclose(obs["hopper"], obs_theirs.astype(np.float32), rtol=0, atol=0)
        # Gymnasium rounds the control cost to float32 (a float32 action times 1e-3)
        assert rewards["hopper"] == pytest.approx(reward_theirs, rel=1e-7, abs=1e-9)
        assert rewards["adversary"] == -rewards["hopper"]
        assert terms["hopper"] == terminated
        if terminated:
            break


def test_bad_max_force_is_refused() -> None:
    with pytest.raises(ValueError, match="max_force"):
        make("hopper", max_force=float("nan"))
