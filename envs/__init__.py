"""StackArena's games: MuJoCo physics behind PettingZoo's `ParallelEnv` API.

    from stackarena.envs import make
    env = make("CompetitiveCartpoles-v0", force_ratio=0.3)   # or make("cartpoles", ...)

Env ids are versioned; the id with its version is stored with every run and game.
Nothing is registered or imported at import time beyond this table.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from pettingzoo import ParallelEnv


@dataclass(frozen=True)
class EnvSpec:
    """One registered game."""

    id: str  # versioned id, stored with every result
    short_name: str  # the CLI's name
    entry_point: str  # "module:Class"
    description: str


REGISTRY: dict[str, EnvSpec] = {
    spec.id: spec
    for spec in [
        EnvSpec(
            "CompetitiveCartpoles-v0",
            "cartpoles",
            "stackarena.envs.cartpoles:CompetitiveCartpolesEnv",
            "two cartpoles joined by a spring",
        ),
        EnvSpec(
            "HopperAdversary-v0",
            "hopper",
            "stackarena.envs.hopper:HopperAdversaryEnv",
            "Gymnasium's hopper against an adversarial force on its foot",
        ),
        EnvSpec(
            "Fencing-v0",
            "fencing",
            "stackarena.envs.fencing:FencingEnv",
            "two 7-DoF arms with bats around a target sphere",
        ),
    ]
}


class UnknownEnvError(ValueError):
    pass


def spec(name: str) -> EnvSpec:
    """The spec of a versioned id or a short name."""
    if name in REGISTRY:
        return REGISTRY[name]
    for env_spec in REGISTRY.values():
        if env_spec.short_name == name:
            return env_spec
    known = ", ".join(f"{s.short_name} ({s.id})" for s in REGISTRY.values())
    raise UnknownEnvError(f"unknown env {name!r}; known: {known}")


def make(name: str, **kwargs: Any) -> ParallelEnv:
    """Build the game `name` (a versioned id or a short name) with its arguments."""
    env_spec = spec(name)
    module, cls = env_spec.entry_point.split(":")
    return getattr(importlib.import_module(module), cls)(**kwargs)


__all__ = ["REGISTRY", "EnvSpec", "UnknownEnvError", "make", "spec"]
