"""Fencing-v0: PettingZoo's checks, each scoring rule in a scripted scene, the heuristic."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from stackarena.agents.fencing_players import BatIK, HeuristicProtector, StraightInAttacker
from stackarena.envs import make
from stackarena.envs.fencing import REST_POSE, FencingEnv

ZERO = np.zeros(7, np.float32)
IDLE = {"protector": ZERO, "attacker": ZERO}


def pose_for(role: str, center, direction) -> np.ndarray:
    """Joint angles that put `role`'s bat centre at `center` along `direction` (by IK)."""
    ik = BatIK(role)
    q = REST_POSE.copy()
    for _ in range(400):
        q = q + ik.action(q, np.asarray(center, float), np.asarray(direction, float)) * ik.max_delta
    return q


@pytest.fixture(scope="module")
def poses() -> dict[str, np.ndarray]:
    target = [0.0, 0.0, 0.0]  # the world is centred on the target
    return {
        "attacker_in": pose_for("attacker", target, [0, 1, 0]),
        "protector_in": pose_for("protector", target, [0, 0, 1]),  # crosses the attacker's
        "protector_low": pose_for("protector", [0.0, 0.0, -0.45], [0, 1, 0]),  # below the target
    }


def scene(**arms: np.ndarray) -> FencingEnv:
    env = make("fencing")
    env.reset(seed=0)
    for role, angles in arms.items():
        env.set_arm(role, angles)
    return env


def test_every_mjcf_component_is_named() -> None:
    m = make("fencing").model
    for kind, count in [
        (mujoco.mjtObj.mjOBJ_BODY, m.nbody),
        (mujoco.mjtObj.mjOBJ_JOINT, m.njnt),
        (mujoco.mjtObj.mjOBJ_GEOM, m.ngeom),
        (mujoco.mjtObj.mjOBJ_SITE, m.nsite),
        (mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu),
    ]:
        names = [mujoco.mj_id2name(m, kind, i) for i in range(1 if kind == 1 else 0, count)]
        assert all(names), (kind, names)
    assert m.nu == 14 and m.njnt == 14  # two 7-DoF arms


def test_actions_move_the_servo_targets_by_max_delta_within_the_joint_ranges() -> None:
    env = make("fencing", max_delta=0.04)
    env.reset(seed=1)
    start = {r: env.servo_targets(r) for r in env.possible_agents}
    push = np.array([1.0, -0.5, 0.25, 0.0, 3.0, -7.0, 0.5], np.float32)  # 3 and -7 act as ±1
    env.step({"protector": push, "attacker": ZERO})
    moved = env.servo_targets("protector") - start["protector"]
    np.testing.assert_allclose(moved, 0.04 * np.clip(push, -1, 1), atol=1e-12)
    np.testing.assert_allclose(env.servo_targets("attacker"), start["attacker"], atol=1e-12)
    for _ in range(200):  # far past the shoulder pan's upper limit
        env.step({"protector": np.ones(7, np.float32), "attacker": ZERO})
    low, high = env.ranges["protector"].T
    np.testing.assert_allclose(env.servo_targets("protector"), high, atol=1e-9)
    assert np.all(env.data.qpos[env.qpos_index["protector"]] <= high + 0.05)
    assert np.all(low < high)


def test_bat_in_target_without_contact_scores_plus_one_per_step(poses) -> None:
    env = scene(attacker=poses["attacker_in"], protector=poses["protector_low"])
    assert env.bat_in_target("attacker") and not env.bat_in_target("protector")
    for _ in range(20):
        _, rewards, _, _, infos = env.step(IDLE)
        assert rewards == {"protector": -1.0, "attacker": 1.0}
        assert infos["attacker"]["reward_terms"] == {"attack": 1.0, "parried": 0.0, "camping": 0.0}


def test_bat_in_target_touching_the_protectors_scores_minus_ten(poses) -> None:
    env = scene(attacker=poses["attacker_in"], protector=poses["protector_in"])
    _, rewards, _, _, infos = env.step(IDLE)
    assert infos["attacker"]["touch"]
    assert rewards["attacker"] == -10.0 and rewards["protector"] == 10.0


def test_protector_camping_in_the_target_gives_the_attacker_ten_after_200_steps(poses) -> None:
    env = scene(protector=poses["protector_in"])
    assert env.bat_in_target("protector") and not env.bat_in_target("attacker")
    camping = []
    for _ in range(205):
        _, rewards, _, _, infos = env.step(IDLE)
        camping.append(infos["attacker"]["reward_terms"]["camping"])
    assert camping[:200] == [0.0] * 200 and camping[200:] == [10.0] * 5
    assert rewards["attacker"] == 10.0


def test_attacks_are_counted_per_entry(poses) -> None:
    env = scene()
    assert not env.bat_in_target("attacker")
    entries = []
    for _ in range(3):
        env.set_arm("attacker", poses["attacker_in"])
        for _ in range(3):  # staying in is one attack
            entries.append(env.step(IDLE)[4]["attacker"]["attacks"])
        env.set_arm("attacker", REST_POSE)
        entries.append(env.step(IDLE)[4]["attacker"]["attacks"])
    assert entries == [1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3]


def play(attacker: str, games: int = 20) -> tuple[float, float]:
    scores, attacks = [], []
    for game in range(games):
        env = make("fencing")
        obs, _ = env.reset(seed=game)
        protector = HeuristicProtector(seed=game)
        straight = StraightInAttacker(seed=game)
        rng = np.random.default_rng(game)
        total = 0.0
        while env.agents:
            if attacker == "straight-in":
                a = straight.act(obs["attacker"][None])[0]
            else:
                a = rng.uniform(-1, 1, 7).astype(np.float32)
            obs, rewards, _, _, infos = env.step(
                {"protector": protector.act(obs["protector"][None])[0], "attacker": a}
            )
            total += rewards["attacker"]
        scores.append(total)
        attacks.append(infos["attacker"]["attacks"])
    return float(np.mean(scores)), float(np.mean(attacks))


@pytest.mark.slow
def test_heuristic_protector_keeps_scripted_attackers_below_zero() -> None:
    straight, straight_attacks = play("straight-in")
    assert straight_attacks > 5 and straight < 0
    random_score, _ = play("random")
    assert random_score < 0
