"""Shared plumbing of the StackArena MuJoCo games: one model, seeding, agent bookkeeping.

Each game subclasses `MujocoParallelEnv` and fills in its hooks, as Gymnasium's MuJoCo
envs do: `reset_model()`, `_apply_actions(actions)`, `_get_obs()`,
`_after_step() -> (rewards, terminated, infos)` and `state()` (the centralized critic's
input); a game with bookkeeping beyond the physics also saves it for snapshots
(`_game_state`, `_set_game_state`). Everything else (the PettingZoo contract, seeding,
action validation, the time limit, the outcome from the score's sign) lives here once.
"""

from __future__ import annotations

import math
import os
from importlib import resources
from typing import Any, ClassVar

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from stackarena.envs.protocol import outcome


def check_number(name: str, value: Any, minimum: float = 0.0, strict: bool = True) -> None:
    """Refuse, in one line, a game argument that is not a finite number above `minimum`
    (at least `minimum` where not `strict`): a string or a bool included."""
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )
    if not number or not math.isfinite(value) or value < minimum or (strict and value == minimum):
        bound = f"> {minimum:g}" if strict else f"≥ {minimum:g}"
        raise ValueError(f"{name} must be a finite number {bound}, got {value!r}")


def load_model(asset: str) -> mujoco.MjModel:
    """Load an MJCF file shipped in `stackarena/envs/assets/`."""
    xml = resources.files("stackarena.envs").joinpath("assets", asset).read_text()
    return mujoco.MjModel.from_xml_string(xml)


def name_id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    """Id of a named MJCF element; a missing name is an error, never -1."""
    index = mujoco.mj_name2id(model, kind, name)
    if index < 0:
        raise KeyError(f"the model has no {kind.name.removeprefix('mjOBJ_').lower()} {name!r}")
    return index


class MujocoParallelEnv(ParallelEnv):
    """A two-player MuJoCo game behind PettingZoo's `ParallelEnv` API."""

    env_id: str = ""
    possible_agents: ClassVar[list[str]] = []

    RENDER_MODES: ClassVar[list[str]] = ["rgb_array", "human"]

    def __init__(
        self,
        model: mujoco.MjModel,
        frame_skip: int,
        max_steps: int,
        render_mode: str | None = None,
        width: int = 640,
        height: int = 480,
    ) -> None:
        if render_mode is not None and render_mode not in self.RENDER_MODES:
            raise ValueError(
                f"render_mode must be one of {', '.join(self.RENDER_MODES)} or None, "
                f"got {render_mode!r}"
            )
        if frame_skip < 1:
            raise ValueError(f"frame_skip must be ≥ 1, got {frame_skip}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be ≥ 1, got {max_steps}")
        self.model = model
        self.data = mujoco.MjData(model)
        self.frame_skip = frame_skip
        self.max_steps = max_steps
        self.agents: list[str] = []
        self.steps = 0
        self.score = 0.0
        self._np_random, self._np_random_seed = seeding.np_random(None)
        self._observation_spaces: dict[str, spaces.Box] = {}
        self._action_spaces: dict[str, spaces.Box] = {}
        self._action_shapes: list[tuple[str, tuple[int, ...]]] = []  # on first use
        self.render_mode = render_mode
        self.width, self.height = width, height
        self.metadata = {
            "name": self.env_id,
            "render_modes": list(self.RENDER_MODES),
            "render_fps": round(1.0 / self.dt),
            "is_parallelizable": True,
        }
        self._renderer: Any = None  # made on the first render()
        self._viewer: Any = None
        self._camera: Any = None

    # PettingZoo contract ------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._action_spaces[agent]

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step."""
        return float(self.model.opt.timestep) * self.frame_skip

    @property
    def np_random(self) -> np.random.Generator:
        return self._np_random

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._np_random, self._np_random_seed = seeding.np_random(seed)
        mujoco.mj_resetData(self.model, self.data)
        self.steps = 0
        self.score = 0.0  # player 0's return so far: its sign decides the game
        self.agents = list(self.possible_agents)
        self.reset_model()
        mujoco.mj_forward(self.model, self.data)
        return self._get_obs(), {agent: {} for agent in self.agents}

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        if not self.agents:
            raise RuntimeError("step() called on a finished game; call reset() first")
        self._apply_actions(self._check_actions(actions))
        mujoco.mj_step(self.model, self.data, self.frame_skip)  # positional: cheaper
        self.steps += 1
        rewards, terminated, infos = self._after_step()
        truncated = not terminated and self.steps >= self.max_steps
        observations = self._get_obs()
        agents = self.agents
        self.score += rewards[agents[0]]
        result = outcome(self.score, agents) if terminated or truncated else "ongoing"
        for agent in agents:
            infos[agent]["outcome"] = result
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        if terminated or truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        """`rgb_array`: the scene as an (height, width, 3) uint8 array, drawn by MuJoCo's
        own renderer (headless through EGL where no display is set); `human`: MuJoCo's
        passive viewer window, synced to the current state."""
        if self.render_mode is None:
            raise RuntimeError(
                f"{self.env_id} was made without a render_mode; pass render_mode='rgb_array'"
            )
        if self.render_mode == "human":
            if self._viewer is None:
                from mujoco import viewer

                self._viewer = viewer.launch_passive(self.model, self.data)
            self._viewer.sync()
            return None
        if self._renderer is None:
            from mujoco import gl_context

            backend = gl_context.GLContext.__module__.rsplit(".", 1)[-1]
            if backend == "glfw" and not os.environ.get("DISPLAY"):
                raise RuntimeError(
                    "no display for MuJoCo's GLFW renderer: set MUJOCO_GL=egl (or osmesa) "
                    "before mujoco is first imported (stackarena.envs does so when imported "
                    "first)"
                )
            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            self._camera = mujoco.MjvCamera()
            mujoco.mjv_defaultFreeCamera(self.model, self._camera)
            self._setup_camera(self._camera)
        self._track_camera(self._camera)
        self._renderer.update_scene(self.data, camera=self._camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    # Camera hooks of `render()` (the default: MuJoCo's free camera on the whole model) -
    def _setup_camera(self, camera: Any) -> None:
        pass

    def _track_camera(self, camera: Any) -> None:
        pass

    # Validation -----------------------------------------------------------------------
    def _check_actions(self, actions: dict[str, Any]) -> list[np.ndarray]:
        """The agents' actions in `possible_agents` order, as float arrays of the right
        shape with finite entries (bounds are the game's to apply: MuJoCo clamps
        actuator controls to their ctrlrange)."""
        checked = []
        if not self._action_shapes:
            self._action_shapes = [(a, self._action_spaces[a].shape) for a in self.possible_agents]
        for agent, shape in self._action_shapes:
            try:
                action = actions[agent]
            except KeyError:
                raise ValueError(f"no action for {agent}") from None
            if not isinstance(action, np.ndarray):
                action = np.asarray(action, dtype=np.float64)
            if action.shape != shape:
                raise ValueError(f"{agent}'s action has shape {action.shape}, expected {shape}")
            # a·a is NaN or inf exactly when an entry is: one cheap reduction.
            if not math.isfinite(action.dot(action)):
                raise ValueError(f"{agent}'s action is not finite: {action}")
            checked.append(action)
        return checked

    # Snapshots: everything to continue a game identically (for training checkpoints) ---
    _STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION

    def snapshot(self) -> dict[str, Any]:
        """The game's full state as tensors and plain values (`torch.load`-safe)."""
        import torch

        physics = np.empty(mujoco.mj_stateSize(self.model, self._STATE_SPEC))
        mujoco.mj_getState(self.model, self.data, physics, self._STATE_SPEC)
        return {
            "physics": torch.from_numpy(physics),
            "steps": self.steps,
            "score": self.score,
            "agents": list(self.agents),
            "rng": self._np_random.bit_generator.state,
            "game": self._game_state(),
        }

    def restore(self, snapshot: dict[str, Any]) -> None:
        physics = snapshot["physics"].numpy()
        mujoco.mj_setState(self.model, self.data, physics, self._STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)
        self.steps = int(snapshot["steps"])
        self.score = float(snapshot.get("score", 0.0))  # absent from a training checkpoint
        # written before games kept their score: only that episode's outcome, unused
        # in training, counts from the restore
        self.agents = list(snapshot["agents"])
        self._np_random.bit_generator.state = snapshot["rng"]
        self._set_game_state(snapshot["game"])

    def observe(self) -> dict[str, np.ndarray]:
        """The current observations (as the last reset or step returned them)."""
        return self._get_obs()

    def _game_state(self) -> dict[str, Any]:
        """Game bookkeeping beyond the physics (scores, flags), as plain values."""
        return {}

    def _set_game_state(self, state: dict[str, Any]) -> None:
        pass

    # Hooks ----------------------------------------------------------------------------
    def reset_model(self) -> None:
        raise NotImplementedError

    def _apply_actions(self, actions: list[np.ndarray]) -> None:
        raise NotImplementedError

    def _get_obs(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def _after_step(self) -> tuple[dict[str, float], bool, dict[str, dict[str, Any]]]:
        raise NotImplementedError

    def state(self) -> np.ndarray:
        raise NotImplementedError
