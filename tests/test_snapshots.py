"""Env snapshots (training checkpoints hold them): a restored game goes on identically."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stackarena.envs import REGISTRY, make


def play(env, actions) -> list:
    """(observations, rewards) of each step, up to the end of the game."""
    trace = []
    for step in actions:
        if not env.agents:
            break
        obs, rewards, _, _, _ = env.step(step)
        trace.append((obs, rewards))
    return trace


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_a_restored_game_continues_step_for_step(name: str, tmp_path) -> None:
    env = make(name)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    spaces = {a: env.action_space(a) for a in env.possible_agents}

    def actions(n: int) -> list[dict]:
        return [
            {a: rng.uniform(s.low, s.high).astype(np.float32) for a, s in spaces.items()}
            for _ in range(n)
        ]

    assert len(play(env, actions(5))) == 5
    path = tmp_path / "snapshot.pt"
    torch.save(env.snapshot(), path)  # through a file, as a checkpoint stores it
    ahead = actions(60)
    first = play(env, ahead)
    assert len(first) > 1

    other = make(name)
    other.reset(seed=99)  # a different game, then overwritten by the snapshot
    other.restore(torch.load(path, weights_only=True))
    second = play(other, ahead)
    for (obs_a, rew_a), (obs_b, rew_b) in zip(first, second, strict=True):
        assert rew_a == rew_b
        for agent in obs_a:
            np.testing.assert_array_equal(obs_a[agent], obs_b[agent])
