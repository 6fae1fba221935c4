"""Scripted players of the fencing game: the paper's heuristic protector and a
straight-in attacker, both steering their bat by damped least-squares IK.

They act from their observation alone: own joint angles and both bats' ends are in it,
and each player keeps its own copy of the model to compute its arm's Jacobian.
"""

from __future__ import annotations

import mujoco
import numpy as np

from stackarena.envs.fencing import JOINTS
from stackarena.envs.mujoco_base import load_model, name_id

# Slices of a fencing observation (see FencingEnv's docstring).
OWN_Q, OWN_BAT, OPP_BAT = slice(0, 7), slice(28, 34), slice(34, 40)


class BatIK:
    """Joint deltas that move one arm's bat centre to a point and its axis to a direction."""

    def __init__(
        self, role: str, max_delta: float = 0.05, damping: float = 0.05, gain: float = 0.5
    ) -> None:
        self.model = load_model("fencing.xml")
        self.data = mujoco.MjData(self.model)
        m = self.model
        joints = [name_id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{role}_{j}") for j in JOINTS]
        self.qpos = np.array([m.jnt_qposadr[j] for j in joints])
        self.dofs = np.array([m.jnt_dofadr[j] for j in joints])
        self.center = name_id(m, mujoco.mjtObj.mjOBJ_SITE, f"{role}_bat_center")
        self.target = m.site_pos[name_id(m, mujoco.mjtObj.mjOBJ_SITE, "target")].copy()
        self.max_delta, self.damping, self.gain = max_delta, damping, gain
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))

    def action(self, angles: np.ndarray, position: np.ndarray, direction: np.ndarray) -> np.ndarray:
        d = self.data
        d.qpos[self.qpos] = angles
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        mujoco.mj_jacSite(self.model, d, self._jacp, self._jacr, self.center)
        center = d.site_xpos[self.center]
        axis = d.site_xmat[self.center].reshape(3, 3)[:, 0]  # the bat lies along the site's x
        goal = direction / np.linalg.norm(direction)
        if axis @ goal < 0:  # a bat is symmetric: turn the shorter way
            goal = -goal
        # Rotation about the bat's own axis changes nothing: drop it from task and Jacobian.
        flat = np.eye(3) - np.outer(axis, axis)
        jac = np.vstack((self._jacp[:, self.dofs], flat @ self._jacr[:, self.dofs]))
        error = np.concatenate((position - center, flat @ np.cross(axis, goal)))
        step = jac.T @ np.linalg.solve(jac @ jac.T + self.damping**2 * np.eye(6), error)
        return np.clip(self.gain * step / self.max_delta, -1.0, 1.0).astype(np.float32)


def _rotation(angles: np.ndarray) -> np.ndarray:
    """Rotation matrix of x, y, z rotations by `angles` (radians), applied in that order."""
    cx, cy, cz = np.cos(angles)
    sx, sy, sz = np.sin(angles)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


class HeuristicProtector:
    """The paper's heuristic protector (appendix): its bat perpendicular to the attacker's
    with random offsets U(−25°, 25°) about x, y, z, its centre at
    b = tar + (h_close − tar)·U(0.5, 1); with probability 0.5 it keeps last step's goal.

    `projection=False` computes ht as printed, (tar − h_low)·(h_up − h_low) / (2 L);
    `projection=True` divides by ‖h_up − h_low‖² (the true closest point).
    """

    name = "heuristic-protector"

    def __init__(self, seed: int, projection: bool = False) -> None:
        self.ik = BatIK("protector")
        self.rng = np.random.default_rng(seed)
        self.projection = projection
        self.goal: tuple[np.ndarray, np.ndarray] | None = None

    def desired(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tar = self.ik.target
        h_low, h_up = obs[OPP_BAT][:3] + tar, obs[OPP_BAT][3:] + tar
        own = obs[OWN_BAT][3:] - obs[OWN_BAT][:3]
        h = h_up - h_low
        length = float(np.linalg.norm(h))
        scale = length**2 if self.projection else 2.0 * length
        ht = float(np.clip((tar - h_low) @ h / scale, 0.0, 1.0))
        h_close = h_low + ht * h
        center = tar + (h_close - tar) * self.rng.uniform(0.5, 1.0)
        unit = h / length
        perpendicular = own - (own @ unit) * unit
        if np.linalg.norm(perpendicular) < 1e-6:
            perpendicular = np.cross(unit, [0.0, 0.0, 1.0])
        offsets = np.deg2rad(self.rng.uniform(-25.0, 25.0, 3))
        return center, _rotation(offsets) @ perpendicular

    def act(self, obs: np.ndarray) -> np.ndarray:
        out = np.empty((len(obs), 7), np.float32)
        for i, o in enumerate(np.asarray(obs, dtype=np.float64)):
            if self.goal is None or self.rng.uniform() >= 0.5:
                self.goal = self.desired(o)
            out[i] = self.ik.action(o[OWN_Q], *self.goal)
        return out


class StraightInAttacker:
    """Thrusts its bat's centre straight into the target's centre and holds it there."""

    name = "straight-in-attacker"

    def __init__(self, seed: int) -> None:
        self.ik = BatIK("attacker")

    def act(self, obs: np.ndarray) -> np.ndarray:
        out = np.empty((len(obs), 7), np.float32)
        for i, o in enumerate(np.asarray(obs, dtype=np.float64)):
            bat = o[OWN_BAT][3:] - o[OWN_BAT][:3]
            out[i] = self.ik.action(o[OWN_Q], self.ik.target, bat)
        return out
