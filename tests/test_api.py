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


class NoAct:
    name = "no act"


class WrongWidth:
    """A policy of the hopper's widths (11 observations, 3 actions)."""

    name, obs_dim, act_dim = "hopper-shaped", 11, 3

    def act(self, obs):
        return np.zeros((len(obs), 3), np.float32)


LOAD = {"sweep": "tiny", "setting": "maddpg", "seed": 0, "role": 0}
BAD_LOADS = [
    ({"step": "abc"}, 'step must be an integer ≥ 0 or "final"'),
    ({"step": -1}, "step must be an integer ≥ 0"),
    ({"step": 1.5}, "step must be an integer"),
    ({"step": True}, "step must be an integer"),
    ({"seed": "x"}, "seed must be an integer ≥ 0"),
    ({"seed": -2}, "seed must be an integer ≥ 0"),
    ({"seed": 0.5}, "seed must be an integer"),
    ({"seed": None}, "seed must be an integer"),
    ({"device": "tpu"}, "device must be cpu or cuda, got 'tpu'"),
    ({"device": 3}, "device must be cpu or cuda"),
    ({"sweep": 5}, "sweep must be a name"),
    ({"sweep": ""}, "sweep must be a name"),
    ({"setting": None}, "setting must be a name"),
    ({"setting": ["maddpg"]}, "setting must be a name"),
    ({"role": -1}, "role must be 0, 1 or one of"),
    ({"role": 1.0}, "role must be 0, 1 or one of"),
    ({"role": True}, "role must be 0, 1 or one of"),
    ({"role": None}, "role must be 0, 1 or one of"),
    ({"sweep": "nosuch"}, "no sweep named 'nosuch'"),
    ({"setting": "st-ppo"}, "no run of setting 'st-ppo'"),
    ({"seed": 9}, "seed index 9"),
    ({"step": 12345}, "no checkpoint at step 12345"),
]


@pytest.mark.parametrize(("change", "words"), BAD_LOADS)
def test_a_bad_load_policy_argument_is_one_stackarena_error(trained, change, words) -> None:
    with pytest.raises(ConfigError) as refused:
        stackarena.load_policy(trained, **{**LOAD, **change})
    assert words in str(refused.value) and "\n" not in str(refused.value)


@pytest.mark.parametrize(("root", "words"), [(3, "root must be a path"),
                                             ("no/such/root", "no store there")])  # fmt: skip
def test_a_root_without_a_store_is_refused(root, words) -> None:
    with pytest.raises(ConfigError, match=words):
        stackarena.load_policy(root, "tiny", "maddpg")


BAD_EVALUATIONS = [
    ({"player0": NoAct()}, "player0 must be a policy (an object with act)"),
    ({"player1": object()}, "player1 must be a policy (an object with act)"),
    ({"player1": 7}, "player1 must be a policy"),
    ({"player1": "nosuch"}, "player1: no scripted player 'nosuch'"),
    ({"player1": "heuristic-protector"}, "no scripted player 'heuristic-protector'"),
    ({"game": "nosuchgame"}, "unknown env 'nosuchgame'"),
    ({"game": 3}, "game must be a game's name or id"),
    ({"game": "hopper"}, "was trained on CompetitiveCartpoles-v0, not HopperAdversary-v0"),
    ({"games": 1.5}, "games must be an integer ≥ 1"),
    ({"games": "2"}, "games must be an integer ≥ 1"),
    ({"games": 0}, "games must be an integer ≥ 1"),
    ({"games": True}, "games must be an integer"),
    ({"seed": "x"}, "seed must be an integer ≥ 0"),
    ({"seed": -1}, "seed must be an integer ≥ 0"),
    ({"player0": WrongWidth(), "player1": "zero"}, "player0 (hopper-shaped) observes 11 and"),
    ({"player0": "zero", "player1": "zero", "game": None}, "game: give the game"),
    ({"force_ratio": "strong"}, "cartpoles options"),
    ({"no_such_option": 1}, "cartpoles options"),
]


@pytest.mark.parametrize(("change", "words"), BAD_EVALUATIONS)
def test_a_bad_evaluate_argument_is_one_stackarena_error(trained, change, words) -> None:
    leader = stackarena.load_policy(trained, "tiny", "st-maddpg-leader0-lam1", seed=0, role=0)
    args = {"player0": leader, "player1": "balancer", "game": "cartpoles", "games": 1, **change}
    with pytest.raises(ConfigError) as refused:
        stackarena.evaluate(**args)
    assert words in str(refused.value) and "\n" not in str(refused.value)


def test_evaluate_plays_the_game_and_options_the_policy_was_trained_in(tmp_path) -> None:
    """A force-30 agent with no game arguments plays the 30%-force game, and so it does
    where the game is named without options; options given are the caller's."""
    from stackarena.platform.core.store import default_url
    from stackarena.platform.experiments.grid import Grid
    from stackarena.platform.experiments.sweep import SweepRequest, run_sweep
    from tests.conftest import tiny_runs

    grid = Grid("CompetitiveCartpoles-v0", ("maddpg",), (), (), 1, 200, tiny_runs(), {},
                {}, "setting")  # fmt: skip
    grid = Grid(**{**grid.__dict__, "env_options": {"force_ratio": 0.3}})
    root = tmp_path / "f30"
    run_sweep(SweepRequest(grid, "f30", root, default_url(root)), use_ray=False)
    agent = stackarena.load_policy(root, "f30", "maddpg", role=0)
    assert (agent.env_id, agent.env_options) == ("CompetitiveCartpoles-v0", {"force_ratio": 0.3})
    inferred = stackarena.evaluate(agent, "balancer", games=2)
    named = stackarena.evaluate(agent, "balancer", "cartpoles", games=2)
    explicit = stackarena.evaluate(agent, "balancer", "cartpoles", games=2, force_ratio=0.3)
    symmetric = stackarena.evaluate(agent, "balancer", "cartpoles", games=2, force_ratio=1.0)
    assert inferred.game == named.game == "CompetitiveCartpoles-v0 (force_ratio=0.3)"
    np.testing.assert_array_equal(inferred.scores, explicit.scores)
    np.testing.assert_array_equal(named.scores, explicit.scores)
    assert symmetric.game == "CompetitiveCartpoles-v0 (force_ratio=1.0)"


def test_a_sweeps_results_read_as_dataframes(copy_trained) -> None:
    """runs, metrics and games: one row a run, a stored value, a game, with setting and
    seed (and role) columns, equal to what the store holds."""
    import sqlite3

    from stackarena.platform.core.store import default_url
    from stackarena.tournaments.run import TournamentRequest, run_tournament

    root = copy_trained("frames")
    request = TournamentRequest.of("tiny", "round-robin", root, default_url(root), games=1)
    run_tournament(request, use_ray=False)
    runs = stackarena.runs(root, "tiny")
    assert len(runs) == 4 and set(runs["setting"]) == {"maddpg", "st-maddpg-leader0-lam1"}
    assert (runs["status"] == "done").all() and (runs["config.steps"] == 300).all()
    metrics = stackarena.metrics(root, "tiny")
    with sqlite3.connect(root / "arena.db") as c:
        stored = c.execute("select count(*) from metrics").fetchone()[0]
        played = c.execute("select count(*) from games").fetchone()[0]
    assert len(metrics) == stored and {"setting", "seed_index", "step", "name"} <= set(metrics)
    scores = stackarena.metrics(root, "tiny", ["episode/score"])
    assert set(scores["name"]) == {"episode/score"} and len(scores) < len(metrics)
    games = stackarena.games(root, "tiny")
    assert len(games) == played and (games["kind"] == "round-robin").all()
    assert (games["p0_setting"] == games["p1_setting"]).all()
    assert {"p0_seed", "p1_seed", "p0_step", "score", "outcome"} <= set(games)


@pytest.mark.parametrize(("call", "words"), [
    (lambda root: stackarena.runs(root, "nosuch"), "no sweep named 'nosuch'"),
    (lambda root: stackarena.metrics(root, "tiny", "episode/score"), "names must be a list"),
    (lambda root: stackarena.games(root, 3), "sweep must be a name"),
    (lambda root: stackarena.runs(root / "nowhere", "tiny"), "no store there"),
])  # fmt: skip
def test_a_bad_dataframe_reader_argument_is_one_stackarena_error(trained, call, words) -> None:
    with pytest.raises(ConfigError) as refused:
        call(trained)
    assert words in str(refused.value) and "\n" not in str(refused.value)
