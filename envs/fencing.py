"""Fencing-v0: an attacker's bat against a protector's, around a target sphere."""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces

from stackarena.envs.mujoco_base import MujocoParallelEnv, check_number, load_model, name_id

AGENTS = ["protector", "attacker"]
JOINTS = (
    "shoulder_pan",
    "shoulder_lift",
    "upper_arm_roll",
    "elbow_flex",
    "forearm_roll",
    "wrist_flex",
    "wrist_roll",
)
TARGET = "target"
REST_POSE = np.array([0.6, -0.4, 0.0, -1.5, 0.0, 0.4, 0.0])  # bat raised, aside, out of the target
OBS_DIM = 7 * 4 + 6 * 2 + 1


def segment_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from `point` to the segment from a to b."""
    return _distance_to_origin(*(np.asarray(a) - point).tolist(), *(np.asarray(b) - point).tolist())


def _distance_to_origin(ax: float, ay: float, az: float, bx: float, by: float, bz: float) -> float:
    """Distance from the origin to the segment a–b, in plain floats (a per-step hot path)."""
    dx, dy, dz = bx - ax, by - ay, bz - az
    length2 = dx * dx + dy * dy + dz * dz
    t = -(ax * dx + ay * dy + az * dz) / length2 if length2 > 0.0 else 0.0
    t = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t  # not min/max: builtin calls cost more
    px, py, pz = ax + t * dx, ay + t * dy, az + t * dz
    return math.sqrt(px * px + py * py + pz * pz)


class FencingEnv(MujocoParallelEnv):
    """
    ## Description
    The paper's fencing game (after Yang et al. 2021): two 7-DoF arms with PR2-like
    kinematics, each holding a 0.7 m bat, face each other across a spherical target
    area. The attacker scores by holding its bat in the target without touching the
    protector's bat; the protector scores by touching it there.

    ## Agents
    `protector` (player index 0) and `attacker` (index 1). LA0 = protector leads,
    LA1 = attacker leads. The game's score is the attacker's; the stored score of a
    game is player 0's return, the protector's, which is its negative.

    ## Action Space
    `Box(-1, 1, (7,), float32)` per arm: the velocities of the targets of the arm's PD
    servos, as a fraction of `max_delta` rad per step (over a step a target moves by
    action · max_delta, within the joint's range).

    ## Observation Space
    `Box(-inf, inf, (41,), float32)`: joint angles, own then the opponent's (7 + 7), joint
    velocities in the same order (7 + 7), own bat base and tip (3 + 3), the opponent's
    (3 + 3), positions relative to the target's centre, and how long the protector's bat
    has stayed in the target (consecutive steps / camp_limit). `state()` is the
    protector's observation.

    ## Rewards
    Each step (Algorithm 2 of the paper): if the attacker's bat is in the target, the
    attacker scores −10 when it touches the protector's bat, else +1; if the protector's
    bat has been in the target for more than `camp_limit` (200) consecutive steps, the
    attacker scores +10. The protector's reward is the negative. `infos` carry the terms
    and `attacks`, the number of entries of the attacker's bat into the target (the
    paper's aggressiveness).

    ## Starting State
    Both arms in the rest pose (bat raised, outside the target) with joint angles
    perturbed by U(−`reset_noise`, `reset_noise`), at rest.

    ## Episode End
    Truncated after `max_steps` (1000 steps of 0.01 s); never terminated.
    `infos[agent]["outcome"]` is "ongoing" during the game, then the winner by the
    score's sign (`protocol.outcome`; the score is player 0's, the protector's, return):
    "attacker" when its hits and camping penalties outweigh its parried attacks,
    "protector" when they fall short, "draw" when they cancel or neither happened.

    ## Arguments
    `max_delta` (0.05 rad), `target_radius` (0.25 m), `camp_limit` (200),
    `reset_noise` (0.05), `max_steps` (1000), `frame_skip` (5 physics steps of 2 ms).

    `render_mode` (None, `"rgb_array"` or `"human"`; `render()` draws the scene with
    MuJoCo's renderer), `width` and `height` of `rgb_array` frames are not arguments:
    set `env.width`/`env.height` before the first `render()`.

    ## Version History
    v0: initial version.
    """

    env_id = "Fencing-v0"
    possible_agents = AGENTS

    def __init__(
        self,
        max_delta: float = 0.05,
        target_radius: float = 0.25,
        camp_limit: int = 200,
        reset_noise: float = 0.05,
        max_steps: int = 1000,
        frame_skip: int = 5,
        render_mode: str | None = None,
    ) -> None:
        for name, value in [("max_delta", max_delta), ("target_radius", target_radius)]:
            check_number(name, value)
        check_number("camp_limit", camp_limit, strict=False)
        super().__init__(
            load_model("fencing.xml"),
            frame_skip=frame_skip,
            max_steps=max_steps,
            render_mode=render_mode,
        )
        self.max_delta, self.target_radius = max_delta, target_radius
        self.camp_limit, self.reset_noise = camp_limit, reset_noise
        self._find_parts()
        self._servos_integrate(max_delta)
        d = self.data
        self._ctrl = (d.ctrl[:7], d.ctrl[7:])
        self._joints = (d.qpos[:14], d.qvel[:14])
        p_base = self.bat_sites[AGENTS[0]][0]
        self._bat_ends = d.site_xpos.reshape(-1)[3 * p_base : 3 * p_base + 12]  # a view
        # The attacker's observation is the protector's with the two arms' parts swapped.
        swap = [(7, 14), (0, 7), (21, 28), (14, 21), (34, 40), (28, 34), (40, 41)]
        self._swap = np.concatenate([np.arange(a, b) for a, b in swap])
        obs_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self._observation_spaces = {a: obs_space for a in AGENTS}
        self._action_spaces = {a: spaces.Box(-1.0, 1.0, (7,), np.float32) for a in AGENTS}
        self.state_space = obs_space
        self._camp = 0
        self._camp_unit = 1.0 / max(camp_limit, 1)  # the camp clock's observed unit
        self._attacks = 0
        self._attacker_in = False

    def _find_parts(self) -> None:
        """The model's joints, servos, bat sites and target, by name, with the layout
        the hot path relies on checked."""
        m = self.model

        def ids(kind: mujoco.mjtObj, pattern: str, role: str) -> list[int]:
            return [name_id(m, kind, pattern.format(role=role, joint=j)) for j in JOINTS]

        joint = mujoco.mjtObj.mjOBJ_JOINT
        self.qpos_index = {r: m.jnt_qposadr[ids(joint, "{role}_{joint}", r)] for r in AGENTS}
        self.dof_index = {r: m.jnt_dofadr[ids(joint, "{role}_{joint}", r)] for r in AGENTS}
        self.servo_index = {
            r: np.array(ids(mujoco.mjtObj.mjOBJ_ACTUATOR, "{role}_{joint}_servo", r))
            for r in AGENTS
        }
        site = lambda n: name_id(m, mujoco.mjtObj.mjOBJ_SITE, n)  # noqa: E731
        self.bat_sites = {r: (site(f"{r}_bat_base"), site(f"{r}_bat_tip")) for r in AGENTS}
        self.bat_geoms = {r: name_id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{r}_bat") for r in AGENTS}
        self.target = m.site_pos[site(TARGET)].copy()
        base, tip = self.bat_sites["protector"]
        self.bat_length = float(np.linalg.norm(m.site_pos[tip] - m.site_pos[base]))
        self.ranges = {r: m.jnt_range[[m.dof_jntid[d] for d in self.dof_index[r]]] for r in AGENTS}
        # The MJCF lists the protector's joints and servos, then the attacker's: the hot
        # path reads and writes views of MjData, not gathers.
        for index in (self.qpos_index, self.dof_index, self.servo_index):
            order = np.concatenate([index[r] for r in AGENTS])
            assert np.array_equal(order, np.arange(14)), "joint and servo order in fencing.xml"
        # The world is centred on the target: site positions are relative to it.
        assert not self.target.any(), "the target sits at the origin in fencing.xml"
        ends = [end for r in AGENTS for end in self.bat_sites[r]]
        assert ends == list(range(ends[0], ends[0] + 4)), "consecutive bat ends in fencing.xml"

    def _servos_integrate(self, max_delta: float) -> None:
        """MuJoCo integrates the actions itself: each servo's activation is its target
        angle over `servo_scale` = max_delta / dt, so that act' = ctrl = the action,
        clamped to ctrlrange [-1, 1], moves the target by action · max_delta a step, and
        actrange keeps the targets inside the joint ranges."""
        self.servo_scale = max_delta / self.dt
        self.model.actuator_gainprm[:, 0] *= self.servo_scale
        self.model.actuator_actrange[:] /= self.servo_scale

    # Geometry -------------------------------------------------------------------------
    def bat(self, role: str) -> tuple[np.ndarray, np.ndarray]:
        base, tip = self.bat_sites[role]
        return self.data.site_xpos[base].copy(), self.data.site_xpos[tip].copy()

    def bat_in_target(self, role: str) -> bool:
        return segment_distance(self.target, *self.bat(role)) < self.target_radius

    def _bats_in_target(self) -> tuple[bool, bool]:
        ends, r = self._bat_ends.tolist(), self.target_radius
        return _distance_to_origin(*ends[:6]) < r, _distance_to_origin(*ends[6:]) < r

    def bats_touch(self) -> bool:
        """Whether the two bats are in contact (the only geoms that collide)."""
        if self.data.ncon == 0:
            return False
        pair = {self.bat_geoms["protector"], self.bat_geoms["attacker"]}
        return any(set(g) == pair for g in self.data.contact.geom.tolist())

    def set_arm(self, role: str, angles: np.ndarray) -> None:
        """Put an arm at `angles`, at rest, its servos holding there (for scripted scenes).

        The game sees the move at the next step: a bat put into the target is an entry."""
        self.data.qpos[self.qpos_index[role]] = angles
        self.data.qvel[self.dof_index[role]] = 0.0
        self.data.act[self.servo_index[role]] = angles / self.servo_scale
        self.data.ctrl[self.servo_index[role]] = 0.0
        mujoco.mj_forward(self.model, self.data)

    # Hooks ----------------------------------------------------------------------------
    def reset_model(self) -> None:
        rng = self.np_random
        for role in AGENTS:
            angles = REST_POSE + rng.uniform(-self.reset_noise, self.reset_noise, 7)
            self.data.qpos[self.qpos_index[role]] = angles
            self.data.act[self.servo_index[role]] = angles / self.servo_scale
        self._camp, self._attacks = 0, 0
        mujoco.mj_forward(self.model, self.data)
        self._attacker_in = self.bat_in_target("attacker")

    def servo_targets(self, role: str) -> np.ndarray:
        """The angles an arm's servos are driving its joints to."""
        return self.data.act[self.servo_index[role]] * self.servo_scale

    def _apply_actions(self, actions: list[np.ndarray]) -> None:
        # MuJoCo clamps ctrl to [-1, 1] and integrates it into the servo targets.
        self._ctrl[0][:] = actions[0]
        self._ctrl[1][:] = actions[1]

    def _setup_camera(self, camera: Any) -> None:
        camera.lookat[:] = self.target
        camera.distance *= 1.3
        camera.elevation, camera.azimuth = -25.0, 60.0

    def state(self) -> np.ndarray:
        """The protector's observation: both arms' joints, both bats, the camp clock."""
        parts = (*self._joints, self._bat_ends, (self._camp * self._camp_unit,))
        return np.concatenate(parts, dtype=np.float32)

    def _get_obs(self) -> dict[str, np.ndarray]:
        parts = (*self._joints, self._bat_ends, (self._camp * self._camp_unit,))
        s = np.concatenate(parts, dtype=np.float32)  # state(), inlined: a per-step path
        return {"protector": s, "attacker": s[self._swap]}

    def _after_step(self) -> tuple[dict[str, float], bool, dict[str, dict[str, Any]]]:
        protector_in, attacker_in = self._bats_in_target()
        if attacker_in and not self._attacker_in:
            self._attacks += 1
        self._attacker_in = attacker_in
        touch = self.data.ncon > 0 and self.bats_touch()
        hit = 1.0 if attacker_in and not touch else 0.0
        parried = -10.0 if attacker_in and touch else 0.0
        self._camp = self._camp + 1 if protector_in else 0
        camping = 10.0 if self._camp > self.camp_limit else 0.0
        score = hit + parried + camping
        infos = {
            "protector": {
                "reward_terms": {
                    "attack": 0.0 - hit,
                    "parried": 0.0 - parried,
                    "camping": 0.0 - camping,
                },
                "attacks": self._attacks,
                "touch": touch,
            },
            "attacker": {
                "reward_terms": {"attack": hit, "parried": parried, "camping": camping},
                "attacks": self._attacks,
                "touch": touch,
            },
        }
        return {"protector": -score, "attacker": score}, False, infos

    def _game_state(self) -> dict[str, Any]:
        return {"camp": self._camp, "attacks": self._attacks, "attacker_in": self._attacker_in}

    def _set_game_state(self, state: dict[str, Any]) -> None:
        self._camp = int(state["camp"])
        self._attacks = int(state["attacks"])
        self._attacker_in = bool(state["attacker_in"])
