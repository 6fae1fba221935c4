"""Scripted players, by name: what tournaments pit trained agents against.

Each is built per game with that game's seed, so a game's actions never depend on
which other games were played beside it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from gymnasium import spaces

from stackarena.agents.policies import Policy, RandomPolicy, ZeroPolicy
from stackarena.envs import spec


class CartpoleBalancer:
    """CompetitiveCartpoles: a PD controller on the own pole, ignoring the opponent."""

    name = "balancer"

    def __init__(self, space: spaces.Box) -> None:
        self.space = space

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        force = 10.0 * obs[:, 2] + 2.0 * obs[:, 3] + 0.1 * obs[:, 1]
        return np.clip(force, -1.0, 1.0)[:, None].astype(np.float32)


Factory = Callable[[spaces.Box, int], Policy]
# name: factory(action_space, seed). Which game has which is its EnvSpec's `opponents`;
# these two play any game.
GENERIC = ("random", "zero")
SCRIPTED: dict[str, Factory] = {
    "random": lambda space, seed: RandomPolicy(space, seed),
    "zero": lambda space, seed: ZeroPolicy(space),
    "balancer": lambda space, seed: CartpoleBalancer(space),
    "heuristic-protector": lambda space, seed: _fencing().HeuristicProtector(seed),
    "straight-in-attacker": lambda space, seed: _fencing().StraightInAttacker(seed),
}


def _fencing():  # imported when first asked for: it loads a MuJoCo model per player
    from stackarena.agents import fencing_players

    return fencing_players


def scripted_names(env_id: str) -> list[str]:
    return [*GENERIC, *spec(env_id).opponents]


def make_scripted(name: str, env_id: str, space: spaces.Box, seed: int) -> Policy:
    if name not in scripted_names(env_id):
        known = ", ".join(scripted_names(env_id))
        raise ValueError(f"unknown opponent {name!r} for {env_id}; known: {known}")
    return SCRIPTED[name](space, seed)
