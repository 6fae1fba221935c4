"""CompetitiveCartpoles-v0 against PettingZoo's own checks and the paper's rules."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from stackarena.agents.scripted import CartpoleBalancer
from stackarena.envs import UnknownEnvError, make
from stackarena.envs.cartpoles import CART_JOINTS, CompetitiveCartpolesEnv

ZERO = np.zeros(1, dtype=np.float32)


BALANCER = CartpoleBalancer(make("cartpoles").action_space("player_0"))


def balance(obs: np.ndarray) -> np.ndarray:
    """The scripted balancer: a PD controller on the own pole (entries 2, 3)."""
    return BALANCER.act(obs[None])[0]


def test_registry_short_name_and_versioned_id() -> None:
    assert isinstance(make("cartpoles"), CompetitiveCartpolesEnv)
    assert make("cartpoles", force_ratio=0.3).force_ratio == 0.3
    with pytest.raises(UnknownEnvError, match="unknown env 'cartpole'"):
        make("cartpole")


def test_rewards_are_zero_sum_in_random_rollouts() -> None:
    env = make("cartpoles")
    rng = np.random.default_rng(1)
    for game in range(5):
        env.reset(seed=game)
        while env.agents:
            actions = {a: rng.uniform(-1, 1, 1).astype(np.float32) for a in env.agents}
            _, rewards, _, _, infos = env.step(actions)
            assert rewards["player_0"] + rewards["player_1"] == 0.0
            assert infos["player_0"]["reward_terms"]["fall"] == rewards["player_0"]


def test_player_pushed_over_loses_a_point_per_step_until_the_end() -> None:
    env = make("cartpoles", spring_stiffness=0.0)
    obs, _ = env.reset(seed=3)
    fell_at = None
    scores = []
    while env.agents:
        # player 0 drives its cart full force one way; player 1 balances
        obs, rewards, term, trunc, infos = env.step(
            {"player_0": np.ones(1, np.float32), "player_1": balance(obs["player_1"])}
        )
        scores.append(rewards["player_0"])
        if fell_at is None and infos["player_0"]["fallen"]:
            fell_at = env.steps
    assert fell_at is not None and fell_at < 100
    assert all(s == 0.0 for s in scores[: fell_at - 1])
    assert all(s == -1.0 for s in scores[fell_at - 1 :])
    assert trunc["player_0"] and not term["player_0"]  # player 1 kept balancing to the end
    assert env.steps == 1000
    assert infos["player_1"]["outcome"] == "player_1"
    assert sum(scores) == -(1000 - fell_at + 1)


def test_nobody_falls_scores_zero_and_truncates_at_1000() -> None:
    env = make("cartpoles", spring_stiffness=0.0, reset_noise=0.01)
    obs, _ = env.reset(seed=0)
    total = 0.0
    while env.agents:
        obs, rewards, term, trunc, infos = env.step({a: balance(obs[a]) for a in env.agents})
        total += rewards["player_0"]
    assert total == 0.0 and env.steps == 1000
    assert trunc == {"player_0": True, "player_1": True}
    assert term == {"player_0": False, "player_1": False}
    assert infos["player_0"]["outcome"] == "draw"


def test_both_fallen_terminates_and_fallen_is_absorbing() -> None:
    env = make("cartpoles")
    env.reset(seed=0)
    fallen_seen = {"player_0": False, "player_1": False}
    while env.agents:
        _, _, term, trunc, infos = env.step({a: ZERO for a in env.agents})
        for agent in fallen_seen:
            if fallen_seen[agent]:
                assert infos[agent]["fallen"], "fallen must stay fallen"
            fallen_seen[agent] = infos[agent]["fallen"]
    assert term == {"player_0": True, "player_1": True} and not trunc["player_0"]
    assert env.steps < 1000


def test_spring_forces_are_equal_and_opposite_and_force_ratio_scales_player_0() -> None:
    env = make("cartpoles", force_ratio=0.3, spring_stiffness=7.0, spring_rest_length=2.0)
    env.reset(seed=0)
    m, d = env.model, env.data
    d.qpos[:] = [-1.5, 0.0, 1.5, 0.0]  # stretched by 1 m
    d.qvel[:] = 0
    mujoco.mj_forward(m, d)
    cart = [m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in CART_JOINTS]
    f0, f1 = d.qfrc_passive[cart[0]], d.qfrc_passive[cart[1]]
    assert f0 == pytest.approx(7.0) and f1 == pytest.approx(-7.0)  # pulled together
    d.ctrl[:] = [1.0, 1.0]
    mujoco.mj_forward(m, d)
    assert d.qfrc_actuator[cart[0]] == pytest.approx(3.0)
    assert d.qfrc_actuator[cart[1]] == pytest.approx(10.0)


def test_same_seed_same_trajectory_different_seed_different_start() -> None:
    def rollout(seed: int) -> np.ndarray:
        env = make("cartpoles")
        env.reset(seed=seed)
        rng = np.random.default_rng(0)
        states = [env.state()]
        while env.agents:
            env.step({a: rng.uniform(-1, 1, 1) for a in env.agents})
            states.append(env.state())
        return np.array(states)

    a, b, c = rollout(5), rollout(5), rollout(6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], c[0])


def test_observations_put_own_state_first() -> None:
    env = make("cartpoles")
    obs, _ = env.reset(seed=2)
    np.testing.assert_array_equal(obs["player_0"][:4], obs["player_1"][4:8])
    np.testing.assert_array_equal(obs["player_0"], env.state())
    assert obs["player_0"][0] < 0 < obs["player_1"][0]  # player 0 starts left


@pytest.mark.parametrize("ratio", [0.0, -1.0, float("nan")])
def test_bad_force_ratio_is_refused(ratio: float) -> None:
    with pytest.raises(ValueError, match="force_ratio must be a finite number > 0"):
        make("cartpoles", force_ratio=ratio)


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros(2), r"shape \(2,\), expected \(1,\)"),
        (np.array([np.nan]), "not finite"),
        (np.array([np.inf]), "not finite"),
    ],
)
def test_bad_actions_are_refused(action: np.ndarray, message: str) -> None:
    env = make("cartpoles")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step({"player_0": action, "player_1": ZERO})
    with pytest.raises(ValueError, match="no action for player_1"):
        env.step({"player_0": ZERO})
