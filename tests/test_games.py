"""Every registered game keeps the two-player zero-sum contract and its registry entry
says true things about it."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from stackarena.agents.scripted import SCRIPTED, make_scripted, scripted_names
from stackarena.envs import REGISTRY, arguments, make
from stackarena.envs.protocol import TwoPlayerZeroSumGame, outcome, result
from stackarena.reports.stats import summarize


@pytest.mark.parametrize("env_id", sorted(REGISTRY))
def test_every_game_passes_pettingzoos_own_parallel_api_and_seed_tests(env_id: str) -> None:
    """PettingZoo's checks of the `ParallelEnv` API and of seeding, for every registered
    game: a new game is checked by its registry entry alone."""
    parallel_api_test(make(env_id, max_steps=300), num_cycles=300)
    parallel_seed_test(lambda: make(env_id), num_cycles=100)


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
    score = 0.0
    for _ in range(2000):
        actions = {a: rng.uniform(-1, 1, env.action_space(a).shape) for a in env.possible_agents}
        _, rewards, terms, truncs, infos = env.step(actions)
        assert rewards[a0] == -rewards[a1]  # zero-sum at every step
        score += rewards[a0]
        if terms[a0] or truncs[a0]:
            # one definition of winning: the score's sign, the same in both infos
            assert infos[a0]["outcome"] == infos[a1]["outcome"] == outcome(score, (a0, a1))
            break
        assert infos[a0]["outcome"] == infos[a1]["outcome"] == "ongoing"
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


def test_winning_has_one_definition_the_scores_sign() -> None:
    assert [outcome(s, ("a", "b")) for s in (3.0, -0.5, 0.0)] == ["a", "b", "draw"]
    assert result([2.0, 0.0, -1.0]).tolist() == [1, 0, -1]
    rates = summarize(np.array([2.0, 0.0, -1.0, 5.0]))  # what reports count
    assert (rates["win"], rates["draw"], rates["loss"]) == (0.5, 0.25, 0.25)


@pytest.mark.parametrize("env_id", sorted(REGISTRY))
def test_the_demo_names_the_winner_the_score_gives(env_id: str, capsys) -> None:
    from stackarena.platform.cli.main import main

    with pytest.raises(SystemExit) as finished:
        main(["demo", env_id, "--games", "2"])
    assert finished.value.code == 0
    agents = make(env_id).possible_agents
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("game ")]
    assert len(lines) == 2
    for line in lines:
        score = float(line.split("score")[1].split()[0])
        assert line.split("winner ")[1].strip() == outcome(score, agents), line
