"""Tournament games per second: the batched runner against one game at a time.

    python benchmarks/tournament_throughput.py [--games 20] [--seeds 4]

A cartpoles cross-seed round-robin of seeds × seeds pairings × games (320 games by
default, as the paper's) between 2×256 actors, played by the batched chunk runner and,
in the same run, one game at a time through the ParallelEnv API with one actor call per
player per step. The games last the full 1000 steps: the benchmark lifts the fall
limits (`angle_limit`, `track_limit`), since untrained actors drop their poles at once.
The speed-up is printed last (goal ≥ 5×).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from stackarena.agents.actor_policy import ActorPolicy
from stackarena.agents.checkpoint import save_checkpoint
from stackarena.agents.networks import Actor
from stackarena.envs import make
from stackarena.tournaments import schedule as sched
from stackarena.tournaments.play import checkpoint_loader, play_chunk
from stackarena.tournaments.run import chunks

ENV = "CompetitiveCartpoles-v0"
OPTIONS = {"angle_limit": 1e9, "track_limit": 1e9}


def make_agents(folder: Path, seeds: int) -> dict[str, tuple[str, str]]:
    files = {}
    for i in range(seeds):
        torch.manual_seed(i)
        arch = {
            "obs_dim": 10,
            "act_dim": 1,
            "hidden": [256, 256],
            "act_limit": 1.0,
            "activation": "relu",
        }
        actors = [Actor(10, 1, (256, 256), 1.0, "relu").state_dict() for _ in range(2)]
        path = folder / f"agent-{i}.pt"
        sha = save_checkpoint(path, {"actor_arch": [arch, arch], "learner": {"actors": actors}})
        files[f"checkpoint:{i}"] = (str(path), sha)
    return files


def sequential(matches: list[sched.Match], files: dict[str, tuple[str, str]]) -> list[float]:
    policies = {
        (label, p): ActorPolicy.from_checkpoint(path, p, sha)
        for label, (path, sha) in files.items()
        for p in (0, 1)
    }
    scores = []
    for m in matches:
        env = make(ENV, **OPTIONS)
        obs, _ = env.reset(seed=m.seed)
        a0, a1 = policies[(m.p0.label, 0)], policies[(m.p1.label, 1)]
        score = 0.0
        while env.agents:
            actions = {
                "player_0": a0.act(obs["player_0"][None])[0],
                "player_1": a1.act(obs["player_1"][None])[0],
            }
            obs, rewards, _, _, _ = env.step(actions)
            score += rewards["player_0"]
        scores.append(score)
    return scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        files = make_agents(Path(tmp), args.seeds)
        agents = [sched.TrainedAgent(i, "bench", i) for i in range(args.seeds)]
        matches = sched.cross_seed_round_robin("bench", agents, args.games)
        loader = checkpoint_loader(files)
        start = time.perf_counter()
        batched = []
        for chunk in chunks(matches):
            results = play_chunk(ENV, OPTIONS, chunk, loader, [False] * len(chunk), None)
            batched += [r.score for r in results]
        t_batched = time.perf_counter() - start
        start = time.perf_counter()
        one_by_one = sequential(matches, files)
        t_seq = time.perf_counter() - start
    n = len(matches)
    agree = np.mean(np.isclose(batched, one_by_one))
    print(f"{n} games of 1000 steps; scores equal in {agree:.0%} of games")
    print(f"batched runner:      {n / t_batched:8.2f} games/s ({t_batched:.1f} s)")
    print(f"one game at a time:  {n / t_seq:8.2f} games/s ({t_seq:.1f} s)")
    print(f"speed-up batched/sequential: {t_seq / t_batched:.2f}")


if __name__ == "__main__":
    main()
