"""The contract every StackArena game keeps, beyond PettingZoo's `ParallelEnv`.

The learners need a centralized state, the training loop snapshots and restores games
mid-episode, tournaments read the winner from the last infos, and everything assumes a
zero-sum game between two players with symmetric action boxes. Winning has one
definition, `outcome` below: the score's sign (a game's score is player 0's return),
which every game's last infos carry and every rating and report counts. `tests/test_games.py`
runs every registered game through this protocol and its rules.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces


@runtime_checkable
class TwoPlayerZeroSumGame(Protocol):
    """Two agents; player 0's reward is player 1's negative at every step; the last
    infos of a game carry `outcome` (`outcome(score, agents)`): the winner's agent name
    or "draw"; "ongoing" before the last step."""

    possible_agents: list[str]
    state_space: spaces.Box  # the centralized critic's input, `state()`
    metadata: dict[str, Any]  # includes render_modes and render_fps
    render_mode: str | None

    def observation_space(self, agent: str) -> spaces.Box: ...

    def action_space(self, agent: str) -> spaces.Box: ...  # symmetric about 0

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]: ...

    def step(self, actions: dict[str, Any]) -> tuple[Any, Any, Any, Any, Any]: ...

    def state(self) -> np.ndarray: ...

    def observe(self) -> dict[str, np.ndarray]:
        """The observations the last reset or step returned."""
        ...

    def snapshot(self) -> dict[str, Any]:
        """Everything to continue the game identically (torch.load-safe values)."""
        ...

    def restore(self, snapshot: dict[str, Any]) -> None: ...

    def render(self) -> np.ndarray | None: ...

    @property
    def dt(self) -> float:
        """Seconds of simulated time per step."""
        ...


def result(scores: Any) -> np.ndarray:
    """+1 where player 0 won, 0 for a draw, −1 where player 1 won, from scores (player
    0's returns): the one definition of winning, for one score or an array of them."""
    return np.sign(np.asarray(scores, dtype=float)).astype(int)


def outcome(score: float, agents: Sequence[str]) -> str:
    """The winner's agent name or "draw", for a finished game's score (player 0's
    return): player 0 wins a positive score, player 1 a negative one."""
    return {1: agents[0], 0: "draw", -1: agents[1]}[int(result(score))]
