"""Every registered game keeps the two-player zero-sum contract and its registry entry
says true things about it."""

from __future__ import annotations

import numpy as np
import pytest

from stackarena.agents.scripted import SCRIPTED, make_scripted, scripted_names
from stackarena.envs import REGISTRY, arguments, make
from stackarena.envs.protocol import TwoPlayerZeroSumGame


@pytest.mark.parametrize("env_id", sorted(REGISTRY))
def test_every_game_keeps_the_contract(env_id: str) -> None:
    env = make(env_id)
    assert isinstance(env, TwoPlayerZeroSumGame)
    assert len(env.possible_agents) == 2
    for agent in env.possible_agents:
        space = env.action_space(agent)
        assert np.allclose(space.low, -space.high)
    env.reset(seed=3)
    assert env.state().shape == env.state_space.shape
    rng = np.random.default_rng(0)
    a0, a1 = env.possible_agents
    for _ in range(2000):
        actions = {a: rng.uniform(-1, 1, env.action_space(a).shape) for a in env.possible_agents}
        _, rewards, terms, truncs, infos = env.step(actions)
        assert rewards[a0] == -rewards[a1]  # zero-sum at every step
        if terms[a0] or truncs[a0]:
            assert infos[a0]["outcome"] in (*env.possible_agents, "draw")
            break
    else:
        pytest.fail("no game ended in 2000 steps")


@pytest.mark.parametrize("env_id", sorted(REGISTRY))
def test_the_registry_entry_is_true_of_the_game(env_id: str) -> None:
    entry = REGISTRY[env_id]
    takes = arguments(env_id)
    assert entry.disturbance is None or entry.disturbance in takes
    assert all(isinstance(x, float) and x >= 0 for x in entry.lambdas)
    for name in (*entry.demo_players, *entry.opponents):
        assert name in SCRIPTED and name in scripted_names(env_id)
    env = make(env_id)
    for i, agent in enumerate(env.possible_agents):
        player = make_scripted(entry.demo_players[i], env_id, env.action_space(agent), 0)
        obs, _ = env.reset(seed=0)
        assert player.act(obs[agent][None]).shape == (1, *env.action_space(agent).shape)
    if entry.episode_stats:  # the game reports them in its last infos
        obs, _ = env.reset(seed=0)
        infos: dict = {}
        while env.agents:
            obs, _, _, _, infos = env.step(
                {a: env.action_space(a).sample() * 0 for a in env.agents}
            )
        assert all(k in infos[env.possible_agents[1]] for k in entry.episode_stats)
