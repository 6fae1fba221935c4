"""StackArena's games: MuJoCo physics behind PettingZoo's `ParallelEnv` API.

    from stackarena.envs import make
    env = make("CompetitiveCartpoles-v0", force_ratio=0.3)   # or make("cartpoles", ...)

Env ids are versioned; the id with its version is stored with every run and game.
Nothing is registered or imported at import time beyond this table.
"""

from __future__ import annotations

import importlib
import inspect
import os
from dataclasses import dataclass, field
from typing import Any

# `render_mode="rgb_array"` draws with MuJoCo's own renderer; with no display, through
# EGL (Mesa's software EGL where there is no GPU). MuJoCo reads this when it is imported.
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

from pettingzoo import ParallelEnv


@dataclass(frozen=True)
class EnvSpec:
    """One registered game."""

    id: str  # versioned id, stored with every result
    short_name: str  # the CLI's name
    entry_point: str  # "module:Class"
    description: str
    demo_players: tuple[str, str]  # scripted players of `platform demo` (agents.scripted)
    disturbance: str | None = None  # the argument bounding a random disturbance, if any
    symmetric_roles: bool = False  # whether both players play the same part (one rating pool)
    lambdas: tuple[float, ...] = (1.0,)  # the paper's λ grid: `platform sweep`'s default
    opponents: tuple[str, ...] = ()  # scripted players of this game (beside random, zero)
    episode_stats: tuple[str, ...] = ()  # per-game numbers its last infos report
    # what each of them measures, for reports (default: "<name> per game")
    stat_labels: dict[str, str] = field(default_factory=dict)
    # |r| ≤ reward_bound for every per-step reward of either player (None: unbounded), so
    # that every discounted return lies in ±reward_bound/(1−γ): a critic's sanity bound
    reward_bound: float | None = None


REGISTRY: dict[str, EnvSpec] = {
    spec.id: spec
    for spec in [
        EnvSpec(
            "CompetitiveCartpoles-v0",
            "cartpoles",
            "stackarena.envs.cartpoles:CompetitiveCartpolesEnv",
            "two cartpoles joined by a spring",
            ("random", "balancer"),
            symmetric_roles=True,
            lambdas=(1.0,),
            opponents=("balancer",),
            reward_bound=1.0,  # ±1 a step while exactly one cartpole is down
        ),
        EnvSpec(
            "HopperAdversary-v0",
            "hopper",
            "stackarena.envs.hopper:HopperAdversaryEnv",
            "Gymnasium's hopper against an adversarial force on its foot",
            ("zero", "random"),
            disturbance="max_force",
            lambdas=(5000.0,),
        ),
        EnvSpec(
            "Fencing-v0",
            "fencing",
            "stackarena.envs.fencing:FencingEnv",
            "two 7-DoF arms with bats around a target sphere",
            ("heuristic-protector", "straight-in-attacker"),
            lambdas=(50.0, 500.0, 1000.0),
            opponents=("heuristic-protector", "straight-in-attacker"),
            episode_stats=("attacks",),
            stat_labels={"attacks": "aggressiveness: attacks per game"},  # the paper's word
            # a hit (+1) or a parry (−10), plus 10 while the protector camps: |r| ≤ 11
            reward_bound=11.0,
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


def env_class(name: str) -> type:
    module, cls = spec(name).entry_point.split(":")
    return getattr(importlib.import_module(module), cls)


def arguments(name: str) -> list[str]:
    """The game arguments `make(name, ...)` takes."""
    return [p for p in inspect.signature(env_class(name)).parameters if p != "self"]


def make(name: str, **kwargs: Any) -> ParallelEnv:
    """Build the game `name` (a versioned id or a short name) with its arguments.

    An argument the game does not take is a ValueError that names the ones it does."""
    unknown = sorted(set(kwargs) - set(arguments(name)))
    if unknown:
        raise ValueError(
            f"{spec(name).id} takes no argument {unknown[0]!r}; it takes: "
            f"{', '.join(arguments(name))}"
        )
    return env_class(name)(**kwargs)


__all__ = ["REGISTRY", "EnvSpec", "UnknownEnvError", "arguments", "make", "spec"]
