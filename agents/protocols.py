"""The two parts an algorithm brings to the one training loop (`agents/train.py`).

A learner holds K members' networks (a population of one to many seeds of one setting)
and updates them all from one batch; a collector plays the members' games and gives the
learner its batches (a replay buffer for MADDPG, on-policy rollouts for PPO). The loop
only calls what these protocols declare; what a collector asks of its own learner (an
action, a value) is between the two. A registry entry (`agents.config.AlgorithmSpec`)
names both by "module:Class"; mypy checks that the shipped classes keep the protocols
(an assignment under TYPE_CHECKING at the end of each of their modules). `GameSpec` is
what a learner sees of its game.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from stackarena.envs import UnknownEnvError, spec

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True)
class GameSpec:
    """The dimensions a learner needs from a two-player game."""

    agents: tuple[str, str]
    obs_dims: tuple[int, int]
    act_dims: tuple[int, int]
    act_limits: tuple[float, float]
    state_dim: int
    reward_bound: float | None = None  # |per-step reward| ≤ this (the game's EnvSpec)

    @classmethod
    def from_env(cls, env) -> GameSpec:
        agents = tuple(env.possible_agents)
        if len(agents) != 2:
            raise ValueError(f"a two-player game is needed, got agents {agents}")
        obs = [env.observation_space(a) for a in agents]
        act = [env.action_space(a) for a in agents]
        for a, space in zip(agents, act, strict=True):
            if not np.allclose(space.low, -space.high):
                raise ValueError(f"{a}'s action space must be symmetric about 0")
        return cls(
            agents=(agents[0], agents[1]),
            obs_dims=(obs[0].shape[0], obs[1].shape[0]),
            act_dims=(act[0].shape[0], act[1].shape[0]),
            act_limits=(float(act[0].high.max()), float(act[1].high.max())),
            state_dim=env.state_space.shape[0],
            reward_bound=_reward_bound(env),
        )


def _reward_bound(env) -> float | None:
    """The game's declared per-step reward bound (its EnvSpec's), None where unknown."""
    try:
        return spec(str(getattr(env, "metadata", {}).get("name", ""))).reward_bound
    except UnknownEnvError:
        return None


class Learner(Protocol):
    """K members' networks and optimizers, updated together."""

    device: torch.device

    @classmethod
    def for_game(cls, configs: Sequence[Any], spec: GameSpec) -> Learner:
        """The learner of these members' configs (equal but for seed and init) on a game
        of this spec; seeds each member's networks from its config."""
        ...

    def update(self, batch: Any) -> list[dict[str, float]]:
        """One update of every member from the collector's batch: each member's metrics."""
        ...

    def member_actors(self, k: int) -> list[dict[str, torch.Tensor]]:
        """Member k's actors' weights, one state dict per player (the actors file)."""
        ...

    def member_state(self, k: int) -> dict[str, Any]:
        """Everything of member k to resume it exactly (networks, optimizers, solver)."""
        ...

    def load_member_states(self, states: list[dict[str, Any]]) -> None:
        """Every member back from its `member_state`."""
        ...

    def corrupt_member(self, k: int) -> None:
        """Fault injection (tests): make member k's next update non-finite."""
        ...


@runtime_checkable
class StartsFromPair(Protocol):
    """A learner whose members can start from a stored pair of actors (a pre-training's
    `--init`; the registry's `starts_from_pair`)."""

    def load_actors(self, k: int, actors: list[dict[str, torch.Tensor]]) -> None:
        """Member k's actors from the stored pair."""
        ...


class Collector(Protocol):
    """The members' games, and the batches they give."""

    step: int  # env steps played by each member
    log_every: int | None  # env steps between averaged update metrics (None: every update)

    def start(self, saved: Sequence[dict[str, Any]] | None) -> None:
        """Begin (or continue from the members' saved states) the members' games."""
        ...

    def collect(self) -> Any:
        """Play on; the learner's next batch, or None while there is none yet."""
        ...

    def drop(self, k: int) -> None:
        """Stop playing member k's games (it failed)."""
        ...

    def state(self, k: int) -> dict[str, Any]:
        """Member k's games and buffers, to resume them exactly."""
        ...


class CollectorClass(Protocol):
    """How the loop builds a collector: (configs, envs, learner, spec, episodes, rngs)."""

    def __call__(
        self,
        configs: Sequence[Any],
        envs: Sequence[Any],
        learner: Any,
        spec: GameSpec,
        episodes: Sequence[Any],
        rngs: Sequence[Any],
    ) -> Collector: ...
