"""The Python API: a stored agent found by sweep, setting, seed and role, and games
played from Python as a tournament plays them (checked against a plain game loop)."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest

import stackarena
from stackarena.envs import make
from stackarena.platform.core.errors import ConfigError


def test_version_and_python_dash_m() -> None:
    assert stackarena.__version__ == version("stackarena")
    done = subprocess.run(
        [sys.executable, "-m", "stackarena", "--version"], capture_output=True, text=True
    )
    assert done.returncode == 0 and done.stdout.strip() == f"stackarena {version('stackarena')}"


def test_a_stored_agent_loads_by_index_or_name_and_plays(trained: Path) -> None:
    by_index = stackarena.load_policy(trained, "tiny", "maddpg", seed=1, role=1)
    env = make("cartpoles")
    by_name = stackarena.load_policy(trained, "tiny", "maddpg", seed=1, role=env.possible_agents[1])
    width = env.observation_space(env.possible_agents[1]).shape[0]
    obs = np.random.default_rng(0).normal(size=(5, width))
    assert np.array_equal(by_index.act(obs), by_name.act(obs))
    first = stackarena.load_policy(trained, "tiny", "maddpg", seed=1, role=1, step=300)
    assert np.array_equal(first.act(obs), by_index.act(obs))  # 300 steps: the final one
    assert by_index.name == f"tiny/maddpg/seed1@300:{env.possible_agents[1]}"


def test_evaluate_plays_the_games_a_plain_loop_plays(trained: Path) -> None:
    """Each game of `evaluate` replayed by hand (reset with its seed, both players act,
    step until either player's episode ends) gives the same score and length."""
    from stackarena.agents.scripted import make_scripted
    from stackarena.tournaments.schedule import AgentRef, match_seed

    leader = stackarena.load_policy(trained, "tiny", "st-maddpg-leader0-lam1", seed=0, role=0)
    result = stackarena.evaluate(leader, "balancer", "cartpoles", games=3, seed=7)
    assert result.scores.shape == (3,) and len(result.outcomes) == 3
    assert "over 3 games" in str(result)
    refs = (AgentRef("policy", "0", identity=leader.name), AgentRef("scripted", "balancer"))
    env = make("cartpoles")
    a0, a1 = env.possible_agents
    for g in range(3):
        seed = match_seed("evaluate/7", *refs, g)
        space = env.action_space(a1)
        balancer = make_scripted("balancer", "CompetitiveCartpoles-v0", space, seed * 2 + 1)
        obs, _ = env.reset(seed=seed)
        score, length, done = 0.0, 0, False
        while not done:
            act = {a0: leader.act(obs[a0][None])[0], a1: balancer.act(obs[a1][None])[0]}
            obs, rewards, terms, truncs, _ = env.step(act)
            score, length = score + rewards[a0], length + 1
            done = terms[a0] or truncs[a0]
        assert (result.scores[g], result.lengths[g]) == (pytest.approx(score), length)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"sweep": "nosuch"}, "no sweep named 'nosuch'"),
        ({"setting": "ppo"}, "no run of setting 'ppo'"),
        ({"seed": 5}, "seed index 5"),
        ({"role": 2}, "role must be 0, 1 or one of"),
        ({"role": "hopper"}, "role must be 0, 1 or one of"),
        ({"step": 7}, "no checkpoint at step 7"),
    ],
)
def test_what_is_not_stored_is_refused_in_one_line(trained: Path, kwargs: dict, words: str):
    args = {"sweep": "tiny", "setting": "maddpg", "seed": 0, "role": 0, **kwargs}
    with pytest.raises(ConfigError) as refused:
        stackarena.load_policy(trained, **args)
    assert words in str(refused.value) and "\n" not in str(refused.value)
