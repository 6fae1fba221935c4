"""CompetitiveCartpoles-v0: two cartpoles joined by a spring (the paper's first game)."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces

from stackarena.envs.mujoco_base import MujocoParallelEnv, check_number, load_model, name_id

AGENTS = ["player_0", "player_1"]
CART_JOINTS = ("cart_0_slide", "cart_1_slide")
POLE_JOINTS = ("pole_0_hinge", "pole_1_hinge")
MOTORS = ("player_0_motor", "player_1_motor")
SPRING = "spring"


class CompetitiveCartpolesEnv(MujocoParallelEnv):
    """
    ## Description
    Two cartpoles share one track and their carts are joined by a spring. Each player
    balances its own pole and may push or pull the other cart through the spring to
    make the opponent's pole fall first (Yang et al., "Stackelberg Games for Learning
    Emergent Behaviors During Competitive Autocurricula", competitive-cartpoles).

    ## Agents
    `player_0` (the paper's player 1, whose return is the game's score) and `player_1`.

    ## Action Space
    `Box(-1, 1, (1,), float32)` per player: the force on its cart as a fraction of that
    player's maximum force. Player 0's maximum is `force_ratio × max_force`, player 1's
    is `max_force`.

    ## Observation Space
    `Box(-inf, inf, (10,), float32)` per player: own cart position, cart velocity, pole
    angle, pole angular velocity; the same four of the opponent; own fallen flag;
    opponent's fallen flag. Positions are world x (the track's centre is 0), angles are
    0 upright. `state()` is player 0's observation, the global state for a centralized
    critic.

    ## Rewards
    0 while both poles are up. From the step a player falls, it gets −1 and the other +1
    each step, until the other falls too or the game ends. Zero-sum at every step. A
    score (player 0's return) lies in [−max_steps, max_steps].

    ## Starting State
    Carts at ∓`cart_offset`, poles upright, every position and velocity perturbed by
    U(−`reset_noise`, `reset_noise`).

    ## Episode End
    Terminated once both players have fallen ("fallen" = |pole angle| > `angle_limit`
    or |cart x| > `track_limit`; fallen is absorbing). Truncated after `max_steps`
    steps. `infos[agent]["outcome"]` is "ongoing" during the game, then the winner by
    the score's sign (`protocol.outcome`), which here is the one who fell second or
    not at all, or "draw" (both fell in the same step, or neither fell).

    ## Arguments
    `force_ratio` (1.0; 0.3 is the paper's asymmetric game), `max_force` (10 N),
    `spring_stiffness` (10 N/m), `spring_rest_length` (2 m), `cart_offset` (1 m),
    `angle_limit` (0.2 rad), `track_limit` (3 m), `reset_noise` (0.05),
    `max_steps` (1000), `frame_skip` (1 semi-implicit Euler step of 0.02 s per env step,
    as the classic CartPole).

    `render_mode` (None, `"rgb_array"` or `"human"`; `render()` draws the scene with
    MuJoCo's renderer), `width` and `height` of `rgb_array` frames are not arguments:
    set `env.width`/`env.height` before the first `render()`.

    ## Version History
    v0: initial version.
    """

    env_id = "CompetitiveCartpoles-v0"
    possible_agents = AGENTS
    state_labels = (
        "cart 0 x",
        "cart 0 v",
        "pole 0 angle",
        "pole 0 ang. vel.",
        "cart 1 x",
        "cart 1 v",
        "pole 1 angle",
        "pole 1 ang. vel.",
        "player 0 fallen",
        "player 1 fallen",
    )

    def __init__(
        self,
        force_ratio: float = 1.0,
        max_force: float = 10.0,
        spring_stiffness: float = 10.0,
        spring_rest_length: float = 2.0,
        cart_offset: float = 1.0,
        angle_limit: float = 0.2,
        track_limit: float = 3.0,
        reset_noise: float = 0.05,
        max_steps: int = 1000,
        frame_skip: int = 1,
        render_mode: str | None = None,
    ) -> None:
        for name, value in [
            ("force_ratio", force_ratio),
            ("max_force", max_force),
            ("angle_limit", angle_limit),
            ("track_limit", track_limit),
        ]:
            check_number(name, value)
        for name, value in [
            ("spring_stiffness", spring_stiffness),
            ("spring_rest_length", spring_rest_length),
            ("reset_noise", reset_noise),
        ]:
            check_number(name, value, strict=False)
        model = load_model("competitive_cartpoles.xml")
        super().__init__(model, frame_skip=frame_skip, max_steps=max_steps, render_mode=render_mode)
        self.force_ratio = force_ratio
        self.max_force = max_force
        self.cart_offset = cart_offset
        self.angle_limit = angle_limit
        self.track_limit = track_limit
        self.reset_noise = reset_noise

        motors = [name_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, m) for m in MOTORS]
        model.actuator_gear[motors[0], 0] = force_ratio * max_force
        model.actuator_gear[motors[1], 0] = max_force
        spring = name_id(model, mujoco.mjtObj.mjOBJ_TENDON, SPRING)
        model.tendon_stiffness[spring] = spring_stiffness
        model.tendon_lengthspring[spring] = spring_rest_length
        self._motors = motors
        self._carts = [
            model.jnt_qposadr[name_id(model, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in CART_JOINTS
        ]
        self._poles = [
            model.jnt_qposadr[name_id(model, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in POLE_JOINTS
        ]
        assert self._carts == [0, 2] and self._poles == [1, 3], "joint order in the MJCF"

        obs_space = spaces.Box(-np.inf, np.inf, (10,), np.float32)
        self._observation_spaces = {agent: obs_space for agent in AGENTS}
        self._action_spaces = {agent: spaces.Box(-1.0, 1.0, (1,), np.float32) for agent in AGENTS}
        self.state_space = obs_space
        self._fallen = [False, False]

    # Hooks ----------------------------------------------------------------------------
    def reset_model(self) -> None:
        noise = self.reset_noise
        rng = self.np_random
        qpos = np.array([-self.cart_offset, 0.0, self.cart_offset, 0.0])
        self.data.qpos[:] = qpos + rng.uniform(-noise, noise, 4)
        self.data.qvel[:] = rng.uniform(-noise, noise, 4)
        self._fallen = [False, False]

    def _game_state(self) -> dict[str, Any]:
        return {"fallen": list(self._fallen)}

    def _set_game_state(self, state: dict[str, Any]) -> None:
        self._fallen = [bool(f) for f in state["fallen"]]

    def _apply_actions(self, actions: list[np.ndarray]) -> None:
        ctrl = self.data.ctrl  # clamped to ctrlrange [-1, 1] by MuJoCo
        ctrl[0] = actions[0][0]
        ctrl[1] = actions[1][0]

    def _state_list(self) -> list[float]:
        x0, t0, x1, t1 = self.data.qpos.tolist()
        v0, w0, v1, w1 = self.data.qvel.tolist()
        return [x0, v0, t0, w0, x1, v1, t1, w1, float(self._fallen[0]), float(self._fallen[1])]

    def _setup_camera(self, camera: Any) -> None:
        camera.lookat[:] = (0.0, 0.0, 0.5)
        camera.distance, camera.elevation, camera.azimuth = 7.0, -8.0, 90.0

    def state(self) -> np.ndarray:
        return np.array(self._state_list(), dtype=np.float32)

    def _get_obs(self) -> dict[str, np.ndarray]:
        s = self._state_list()
        mirrored = s[4:8] + s[0:4] + [s[9], s[8]]
        return {
            "player_0": np.array(s, dtype=np.float32),
            "player_1": np.array(mirrored, dtype=np.float32),
        }

    def _after_step(self) -> tuple[dict[str, float], bool, dict[str, dict[str, Any]]]:
        x0, t0, x1, t1 = self.data.qpos.tolist()
        fallen = self._fallen
        was = (fallen[0], fallen[1])
        down = (
            was[0] or abs(t0) > self.angle_limit or abs(x0) > self.track_limit,
            was[1] or abs(t1) > self.angle_limit or abs(x1) > self.track_limit,
        )
        fallen[0], fallen[1] = down
        terminated = down[0] and down[1]
        # Exactly one player down: it loses a point per step to the other.
        fall = float(down[1]) - float(down[0])
        other = 0.0 - fall  # never −0.0
        rewards = {"player_0": fall, "player_1": other}
        infos: dict[str, dict[str, Any]] = {
            "player_0": {"fallen": down[0], "reward_terms": {"fall": fall}},
            "player_1": {"fallen": down[1], "reward_terms": {"fall": other}},
        }
        return rewards, terminated, infos
