"""HopperAdversary-v0: the classic hopper against an adversarial force on its foot."""

from __future__ import annotations

from importlib import resources
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces

from stackarena.envs.mujoco_base import MujocoParallelEnv, check_number, name_id

AGENTS = ["hopper", "adversary"]
FOOT = "foot"


def gymnasium_hopper_model() -> mujoco.MjModel:
    """Gymnasium's hopper MJCF, as shipped with the installed gymnasium package."""
    xml = resources.files("gymnasium.envs.mujoco").joinpath("assets", "hopper.xml").read_text()
    return mujoco.MjModel.from_xml_string(xml)


class HopperAdversaryEnv(MujocoParallelEnv):
    """
    ## Description
    The paper's robustness game (after RARL): player 1 is Gymnasium's Hopper-v5, player
    2 an adversary that pushes the hopper's foot with a force in the sagittal plane.

    ## Agents
    `hopper` (player 1, whose return is the score) and `adversary`.

    ## Action Space
    `hopper`: `Box(-1, 1, (3,), float32)`, the three motor controls (gear 200).
    `adversary`: `Box(-1, 1, (2,), float32)`, the world-frame force (Fx, Fz) on the foot
    as a fraction of `max_force`; it is written to `data.xfrc_applied[foot]` before each
    step and cleared on reset.

    ## Observation Space
    Both players see Hopper-v5's 11-D observation: qpos[1:] (height, angles) and
    clip(qvel, −10, 10). `state()` is the same vector.

    ## Rewards
    The hopper gets Hopper-v5's reward: 1 while healthy + forward velocity −
    1e-3‖a‖²; the adversary gets its negative. `infos` carry the terms.

    ## Starting State
    Hopper-v5's: the model's initial pose and zero velocity, each perturbed by
    U(−0.005, 0.005).

    ## Episode End
    Terminated when the hopper is unhealthy (height ≤ 0.7, |torso angle| ≥ 0.2 or a
    state entry beyond ±100); truncated after `max_steps` (1000 for training, 3000 in
    the paper's evaluation). `infos[agent]["outcome"]` is "ongoing" during the game,
    then the winner by the score's sign (`protocol.outcome`): "hopper" for a positive
    return (it survived long enough to outweigh moving backwards), "adversary" for a
    negative one, "draw" for zero.

    ## Arguments
    `max_force` (0.001 N, the paper's training bound), `max_steps` (1000),
    `frame_skip` (4 physics steps of 0.002 s), `reset_noise` (0.005).

    `render_mode` (None, `"rgb_array"` or `"human"`; `render()` draws the scene with
    MuJoCo's renderer), `width` and `height` of `rgb_array` frames are not arguments:
    set `env.width`/`env.height` before the first `render()`.

    ## Version History
    v0: initial version.
    """

    env_id = "HopperAdversary-v0"
    possible_agents = AGENTS
    state_labels = (
        "torso z",
        "torso angle",
        "thigh angle",
        "leg angle",
        "foot angle",
        "x velocity",
        "z velocity",
        "torso ang. vel.",
        "thigh ang. vel.",
        "leg ang. vel.",
        "foot ang. vel.",
    )

    def __init__(
        self,
        max_force: float = 0.001,
        max_steps: int = 1000,
        frame_skip: int = 4,
        reset_noise: float = 5e-3,
        render_mode: str | None = None,
    ) -> None:
        check_number("max_force", max_force, strict=False)
        check_number("reset_noise", reset_noise, strict=False)
        super().__init__(
            gymnasium_hopper_model(),
            frame_skip=frame_skip,
            max_steps=max_steps,
            render_mode=render_mode,
        )
        self.max_force = max_force
        self.reset_noise = reset_noise
        self.foot = name_id(self.model, mujoco.mjtObj.mjOBJ_BODY, FOOT)
        obs_space = spaces.Box(-np.inf, np.inf, (11,), np.float32)
        self._observation_spaces = {agent: obs_space for agent in AGENTS}
        self._action_spaces = {
            "hopper": spaces.Box(-1.0, 1.0, (3,), np.float32),
            "adversary": spaces.Box(-1.0, 1.0, (2,), np.float32),
        }
        self.state_space = obs_space
        self._init_qpos = self.data.qpos.copy()
        self._x_before = 0.0
        self._hopper_action = np.zeros(3)

    def reset_model(self) -> None:
        rng, noise = self.np_random, self.reset_noise
        self.data.qpos[:] = self._init_qpos + rng.uniform(-noise, noise, self.model.nq)
        self.data.qvel[:] = rng.uniform(-noise, noise, self.model.nv)

    def _apply_actions(self, actions: list[np.ndarray]) -> None:
        self._hopper_action = actions[0]
        self.data.ctrl[:] = actions[0]  # clamped to ctrlrange by MuJoCo
        fx, fz = np.clip(actions[1], -1.0, 1.0) * self.max_force
        self.data.xfrc_applied[self.foot] = (fx, 0.0, fz, 0.0, 0.0, 0.0)
        self._x_before = float(self.data.qpos[0])

    def _setup_camera(self, camera: Any) -> None:
        camera.distance, camera.elevation, camera.azimuth = 3.5, -10.0, 90.0

    def _track_camera(self, camera: Any) -> None:
        camera.lookat[:] = (self.data.qpos[0], 0.0, 1.0)  # follow the hopper along x

    def state(self) -> np.ndarray:
        qvel = np.clip(self.data.qvel, -10.0, 10.0)
        return np.concatenate((self.data.qpos[1:], qvel)).astype(np.float32)

    def _get_obs(self) -> dict[str, np.ndarray]:
        s = self.state()
        return {"hopper": s, "adversary": s.copy()}

    def healthy(self) -> bool:
        qpos, qvel = self.data.qpos, self.data.qvel
        z, angle = qpos[1], qpos[2]
        rest = np.concatenate((qpos[2:], qvel))
        return bool(z > 0.7 and -0.2 < angle < 0.2 and np.all(np.abs(rest) < 100.0))

    def _after_step(self) -> tuple[dict[str, float], bool, dict[str, dict[str, Any]]]:
        x_velocity = (float(self.data.qpos[0]) - self._x_before) / self.dt
        healthy = self.healthy()
        survive = 1.0 if healthy else 0.0
        ctrl = -1e-3 * float(np.sum(np.square(self._hopper_action)))
        reward = survive + x_velocity + ctrl
        terms = {"reward_forward": x_velocity, "reward_survive": survive, "reward_ctrl": ctrl}
        infos: dict[str, dict[str, Any]] = {
            "hopper": {"reward_terms": terms, "x_velocity": x_velocity},
            "adversary": {"reward_terms": {k: -v for k, v in terms.items()}},
        }
        return {"hopper": reward, "adversary": -reward}, not healthy, infos
