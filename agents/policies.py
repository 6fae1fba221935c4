"""The `Policy` interface: trained actors and scripted players, interchangeable.

A policy maps a batch of one player's observations to a batch of its actions,
deterministically unless it is a random player with its own seeded generator.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from gymnasium import spaces

from stackarena.agents.checkpoint import load_checkpoint
from stackarena.agents.networks import Actor


@runtime_checkable
class Policy(Protocol):
    name: str

    def act(self, obs: np.ndarray) -> np.ndarray:
        """(B, obs_dim) observations → (B, act_dim) actions."""
        ...


class ActorPolicy:
    """A trained deterministic actor (no exploration noise)."""

    def __init__(self, actor: Actor, name: str, device: str = "cpu") -> None:
        self.actor = actor.to(device).eval().requires_grad_(False)
        self.name = name
        self.device = torch.device(device)

    @torch.inference_mode()
    def act(self, obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        return self.actor(x).cpu().numpy()

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        player: int,
        sha256: str | None = None,
        device: str = "cpu",
        data: bytes | None = None,
    ) -> ActorPolicy:
        payload = load_checkpoint(path, sha256, data)
        players = len(payload["actor_arch"])
        if player not in range(players):
            raise ValueError(
                f"player must be 0 … {players - 1} in {Path(path).name}, got {player!r}"
            )
        arch = payload["actor_arch"][player]
        actor = Actor(
            arch["obs_dim"],
            arch["act_dim"],
            tuple(arch["hidden"]),
            arch["act_limit"],
            arch["activation"],
        )
        actor.load_state_dict(payload["learner"]["actors"][player])
        return cls(actor, name=f"{Path(path).name}:player_{player}", device=device)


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
