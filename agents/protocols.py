"""The two parts an algorithm brings to the one training loop (`agents/train.py`).

A learner holds K members' networks (a population of one to many seeds of one setting)
and updates them all from one batch; a collector plays the members' games and gives the
learner its batches (a replay buffer for MADDPG, on-policy rollouts for PPO). The loop
only calls what these protocols declare; what a collector asks of its own learner (an
action, a value) is between the two. A registry entry (`agents.config.AlgorithmSpec`)
names both by "module:Class"; mypy checks that the shipped classes keep the protocols
(the assignments at the end of this module).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import torch

    from stackarena.agents.maddpg import GameSpec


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


if TYPE_CHECKING:  # mypy: the shipped learners and collectors keep the protocols
    from stackarena.agents.maddpg import MADDPG
    from stackarena.agents.ppo import PPO
    from stackarena.agents.train import ReplayCollector, RolloutCollector

    _MADDPG: type[Learner] = MADDPG
    _PPO: type[Learner] = PPO
    _PAIR: type[StartsFromPair] = MADDPG
    _COLLECTORS: tuple[CollectorClass, ...] = (ReplayCollector, RolloutCollector)
