"""Playing matches: many games at once in one process.

The games of one pairing form a chunk: their envs are stepped together and each
trained actor is evaluated once per step on the batch of observations of the games
still running. Scripted players are built per game with the game's seed. A chunk is
the unit of work and of storage, so a rerun replays exactly the same batches.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stackarena.agents.actor_policy import ActorPolicy
from stackarena.agents.policies import Policy
from stackarena.agents.scripted import make_scripted
from stackarena.envs import make, spec
from stackarena.tournaments.schedule import AgentRef, Match


@dataclass
class GameResult:
    match: Match
    score: float  # player 0's return
    length: int
    outcome: str
    returns: dict[str, float]
    stats: dict[str, Any] = field(default_factory=dict)
    trajectory: str | None = None  # path relative to the root
    sha256: str | None = None
    data: bytes | None = None  # the trajectory file's bytes, for the driver to write


def trajectory_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A trajectory as a compressed .npz file's bytes (no pickles)."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, allow_pickle=False, **arrays)
    return buffer.getvalue()


PolicyLoader = Callable[[AgentRef, int], Policy]


def checkpoint_loader(
    checkpoints: dict[str, tuple[str, str]],
    device: str = "cpu",
    data: dict[str, bytes] | None = None,
) -> PolicyLoader:
    """Load stored actors by label: {label: (path, sha256)}, from `data[label]` (the
    file's bytes, sent by the driver) where given, else from the path; cached."""
    cache: dict[tuple[str, int], Policy] = {}

    def load(ref: AgentRef, player: int) -> Policy:
        key = (ref.label, player)
        if key not in cache:
            path, sha = checkpoints[ref.label]
            cache[key] = ActorPolicy.from_checkpoint(
                path, player, sha256=sha, device=device, data=(data or {}).get(ref.label)
            )
        return cache[key]

    return load


def play_chunk(
    env_id: str,
    env_options: dict[str, Any],
    matches: Sequence[Match],
    load: PolicyLoader,
    record: Sequence[bool],
    trajectory_dir: Path | None,
) -> list[GameResult]:
    """Play a chunk of games together; `record[i]` keeps game i's trajectory (as bytes
    in its result, named under `trajectory_dir`, a path relative to the root).

    Per step, each trained agent acts once, on the rows of the running games it plays
    in that role; each scripted player (one per game) acts on its own game's row.
    """
    games = _Games(env_id, env_options, matches, record)
    trained, scripted = _players(env_id, matches, games, load)
    while games.active:
        for i in range(2):
            for policy, rows in trained[i].values():
                running = [g for g in rows if games.running[g]]
                if running:
                    games.acts[i][running] = policy.act(games.obs[i][running])
            for g, player in scripted[i].items():
                if games.running[g]:
                    games.acts[i][g] = player.act(games.obs[i][g : g + 1])[0]
        games.active = [g for g in games.active if games.step(g)]
    return [games.result(g, trajectory_dir) for g in range(len(matches))]


Players = tuple[list[dict[str, tuple[Policy, list[int]]]], list[dict[int, Policy]]]


def _players(env_id: str, matches: Sequence[Match], games: _Games, load: PolicyLoader) -> Players:
    """For each role, {trained agent's label: (policy, the games it plays)} and {game:
    scripted player} (one per game, seeded by the game)."""
    trained: list[dict[str, tuple[Policy, list[int]]]] = [{}, {}]
    scripted: list[dict[int, Policy]] = [{}, {}]
    for g, m in enumerate(matches):
        for i, ref in enumerate((m.p0, m.p1)):
            if ref.kind == "scripted":
                space = games.envs[0].action_space(games.agents[i])
                scripted[i][g] = make_scripted(ref.name, env_id, space, m.seed * 2 + i)
            elif ref.label in trained[i]:
                trained[i][ref.label][1].append(g)
            else:
                trained[i][ref.label] = (load(ref, i), [g])
    return trained, scripted


class _Games:
    """A chunk's envs, reset by their matches' seeds, and each game's running state:
    both players' observation and action rows, returns, length, outcome, the game's
    statistics at its end and, where recorded, its trajectory."""

    def __init__(
        self,
        env_id: str,
        env_options: dict[str, Any],
        matches: Sequence[Match],
        record: Sequence[bool],
    ) -> None:
        self.matches = matches
        self.envs = [make(env_id, **{**env_options, **dict(m.env_options)}) for m in matches]
        self.stats = spec(env_id).episode_stats  # what the game reports of a game
        self.agents = self.envs[0].possible_agents
        n, first = len(matches), self.envs[0]
        self.obs = [
            np.zeros((n, *first.observation_space(a).shape), np.float32) for a in self.agents
        ]
        for g, (env, m) in enumerate(zip(self.envs, matches, strict=True)):
            o, _ = env.reset(seed=m.seed)
            self.obs[0][g], self.obs[1][g] = o[self.agents[0]], o[self.agents[1]]
        self.acts = [np.zeros((n, *first.action_space(a).shape), np.float32) for a in self.agents]
        self.returns = [[0.0, 0.0] for _ in range(n)]
        self.lengths = [0] * n
        self.outcomes = ["ongoing"] * n
        self.final_stats: list[dict[str, Any]] = [{} for _ in range(n)]
        self.traj: list[dict[str, list] | None] = [
            {"obs0": [], "obs1": [], "act0": [], "act1": [], "reward": [], "state": []}
            if r else None
            for r in record
        ]  # fmt: skip
        self.active = list(range(n))
        self.running = np.ones(n, dtype=bool)

    def step(self, g: int) -> bool:
        """Step game g on its action rows; whether it still runs."""
        env, t, (a0, a1) = self.envs[g], self.traj[g], self.agents
        act0, act1 = self.acts[0][g], self.acts[1][g]
        if t is not None:
            t["state"].append(env.state())
            t["obs0"].append(self.obs[0][g].copy())
            t["obs1"].append(self.obs[1][g].copy())
            t["act0"].append(act0.copy())
            t["act1"].append(act1.copy())
        o, rewards, terms, truncs, infos = env.step({a0: act0, a1: act1})
        total = self.returns[g]
        total[0] += rewards[a0]
        total[1] += rewards[a1]
        self.lengths[g] += 1
        if t is not None:
            t["reward"].append(rewards[a0])
        if terms[a0] or truncs[a0]:
            self.outcomes[g] = infos[a0].get("outcome", "draw")
            self.final_stats[g] = {k: infos[a1][k] for k in self.stats if k in infos[a1]}
            self.running[g] = False
            return False
        self.obs[0][g] = o[a0]
        self.obs[1][g] = o[a1]
        return True

    def result(self, g: int, trajectory_dir: Path | None) -> GameResult:
        m, (a0, a1) = self.matches[g], self.agents
        result = GameResult(
            m,
            self.returns[g][0],
            self.lengths[g],
            self.outcomes[g],
            {a0: self.returns[g][0], a1: self.returns[g][1]},
            {**dict(m.env_options), **self.final_stats[g]},
        )
        t = self.traj[g]
        if t is not None and trajectory_dir is not None:
            arrays = {k: np.asarray(np.stack(v), dtype=np.float32) for k, v in t.items()}
            name = f"{_safe(m.p0.label)}__{_safe(m.p1_label)}__{m.game_index:05d}.npz"
            result.data = trajectory_bytes(arrays)
            result.sha256 = hashlib.sha256(result.data).hexdigest()
            result.trajectory = str(trajectory_dir / name)
        return result


def _safe(label: str) -> str:
    return label.replace(":", "-").replace("/", "-")


def play_job(job: dict[str, Any]) -> list[dict[str, Any]]:
    """Play one chunk (on a worker or in-process); return its games as plain dicts.

    The actors come in the job as bytes and trajectories go back as bytes: a worker on
    any node plays without seeing the root."""
    import torch

    torch.set_num_threads(1)
    results = play_chunk(
        job["env_id"],
        job["env_options"],
        job["matches"],
        checkpoint_loader(job["files"], job["device"], job["actors"]),
        job["record"],
        Path(job["trajectory_dir"]),
    )
    return [_result_dict(r) for r in results]


def _result_dict(r: GameResult) -> dict[str, Any]:
    m = r.match
    return {
        "p0": m.p0.label,
        "p1": m.p1_label,
        "setting": m.setting,
        "game_index": m.game_index,
        "seed": m.seed,
        "score": r.score,
        "length": r.length,
        "outcome": r.outcome,
        "returns": r.returns,
        "stats": r.stats,
        "trajectory": r.trajectory,
        "sha256": r.sha256,
        "data": r.data,
    }
