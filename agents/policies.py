"""The `Policy` interface: trained actors (`actor_policy.ActorPolicy`) and scripted
players, interchangeable; and the two scripted players every game has.

A policy maps a batch of one player's observations to a batch of its actions,
deterministically unless it is a random player with its own seeded generator.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces


@runtime_checkable
class Policy(Protocol):
    name: str

    def act(self, obs: np.ndarray) -> np.ndarray:
        """(B, obs_dim) observations → (B, act_dim) actions."""
        ...


class RandomPolicy:
    """Uniform random actions in the action space, from its own seeded generator."""

    def __init__(self, space: spaces.Box, seed: int, name: str = "random") -> None:
        self.space = space
        self.rng = np.random.default_rng(seed)
        self.name = name

    def act(self, obs: np.ndarray) -> np.ndarray:
        n = np.asarray(obs).shape[0]
        low, high = self.space.low, self.space.high
        return self.rng.uniform(low, high, (n, *self.space.shape)).astype(np.float32)


class ZeroPolicy:
    """Always the zero action (no force)."""

    def __init__(self, space: spaces.Box, name: str = "zero") -> None:
        self.space = space
        self.name = name

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((np.asarray(obs).shape[0], *self.space.shape), np.float32)
