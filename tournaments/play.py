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

from stackarena.agents.policies import ActorPolicy, Policy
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
    envs = [make(env_id, **{**env_options, **dict(m.env_options)}) for m in matches]
    stats = spec(env_id).episode_stats  # what the game reports of a game (fencing: attacks)
    agents = envs[0].possible_agents
    # For each role: {trained agent label: (policy, game indices)}, and scripted players.
    trained: list[dict[str, tuple[Policy, list[int]]]] = [{}, {}]
    scripted: list[dict[int, Policy]] = [{}, {}]
    for g, m in enumerate(matches):
        for i, ref in enumerate((m.p0, m.p1)):
            if ref.kind == "scripted":
                space = envs[0].action_space(agents[i])
                scripted[i][g] = make_scripted(ref.name, env_id, space, m.seed * 2 + i)
            elif ref.label in trained[i]:
                trained[i][ref.label][1].append(g)
            else:
                trained[i][ref.label] = (load(ref, i), [g])

    n = len(matches)
    obs = [np.zeros((n, *envs[0].observation_space(a).shape), np.float32) for a in agents]
    for g, (env, m) in enumerate(zip(envs, matches, strict=True)):
        o, _ = env.reset(seed=m.seed)
        obs[0][g], obs[1][g] = o[agents[0]], o[agents[1]]
    acts = [np.zeros((n, *envs[0].action_space(a).shape), np.float32) for a in agents]
    returns = [[0.0, 0.0] for _ in range(n)]
    lengths = [0] * n
    outcomes = ["ongoing"] * n
    final_stats: list[dict[str, Any]] = [{} for _ in range(n)]
    traj: list[dict[str, list] | None] = [
        {"obs0": [], "obs1": [], "act0": [], "act1": [], "reward": [], "state": []} if r else None
        for r in record
    ]
    a0, a1 = agents
    active = list(range(n))
    running = np.ones(n, dtype=bool)
    while active:
        for i in range(2):
            for policy, games in trained[i].values():
                rows = [g for g in games if running[g]]
                if rows:
                    acts[i][rows] = policy.act(obs[i][rows])
            for g, player in scripted[i].items():
                if running[g]:
                    acts[i][g] = player.act(obs[i][g : g + 1])[0]
        still = []
        for g in active:
            env = envs[g]
            t = traj[g]
            act0, act1 = acts[0][g], acts[1][g]
            if t is not None:
                t["state"].append(env.state())
                t["obs0"].append(obs[0][g].copy())
                t["obs1"].append(obs[1][g].copy())
                t["act0"].append(act0.copy())
                t["act1"].append(act1.copy())
            o, rewards, terms, truncs, infos = env.step({a0: act0, a1: act1})
            total = returns[g]
            total[0] += rewards[a0]
            total[1] += rewards[a1]
            lengths[g] += 1
            if t is not None:
                t["reward"].append(rewards[a0])
            if terms[a0] or truncs[a0]:
                outcomes[g] = infos[a0].get("outcome", "draw")
                final_stats[g] = {k: infos[a1][k] for k in stats if k in infos[a1]}
                running[g] = False
            else:
                obs[0][g] = o[a0]
                obs[1][g] = o[a1]
                still.append(g)
        active = still

    results = []
    for g, m in enumerate(matches):
        result = GameResult(
            m,
            returns[g][0],
            lengths[g],
            outcomes[g],
            {a0: returns[g][0], a1: returns[g][1]},
            {**dict(m.env_options), **final_stats[g]},
        )
        t = traj[g]
        if t is not None and trajectory_dir is not None:
            arrays = {k: np.asarray(np.stack(v), dtype=np.float32) for k, v in t.items()}
            name = f"{_safe(m.p0.label)}__{_safe(m.p1_label)}__{m.game_index:05d}.npz"
            result.data = trajectory_bytes(arrays)
            result.sha256 = hashlib.sha256(result.data).hexdigest()
            result.trajectory = str(trajectory_dir / name)
        results.append(result)
    return results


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
