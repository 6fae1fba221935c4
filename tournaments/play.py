"""Playing matches: many games at once in one process.

The games of one pairing form a chunk: their envs are stepped together and each
trained actor is evaluated once per step on the batch of observations of the games
still running. Scripted players are built per game with the game's seed. A chunk is
the unit of work and of storage, so a rerun replays exactly the same batches.
"""

from __future__ import annotations

import hashlib
import io
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stackarena.agents.policies import ActorPolicy, Policy
from stackarena.agents.scripted import make_scripted
from stackarena.envs import make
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


def write_trajectory(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Save compressed arrays atomically; return the file's sha256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, allow_pickle=False, **arrays)
    data = buffer.getvalue()
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
    return hashlib.sha256(data).hexdigest()


PolicyLoader = Callable[[AgentRef, int], Policy]


def checkpoint_loader(checkpoints: dict[str, tuple[str, str]], device: str = "cpu") -> PolicyLoader:
    """Load stored actors by label: {label: (absolute path, sha256)}, cached."""
    cache: dict[tuple[str, int], Policy] = {}

    def load(ref: AgentRef, player: int) -> Policy:
        key = (ref.label, player)
        if key not in cache:
            path, sha = checkpoints[ref.label]
            cache[key] = ActorPolicy.from_checkpoint(path, player, sha256=sha, device=device)
        return cache[key]

    return load


def play_chunk(
    env_id: str,
    env_options: dict[str, Any],
    matches: Sequence[Match],
    load: PolicyLoader,
    record: Sequence[bool],
    trajectory_dir: Path | None,
    root: Path | None,
) -> list[GameResult]:
    """Play the games of one pairing together; `record[i]` keeps game i's trajectory."""
    p0, p1 = matches[0].p0, matches[0].p1
    assert all(m.p0 == p0 and m.p1 == p1 for m in matches), "one pairing per chunk"
    envs = [make(env_id, **env_options) for _ in matches]
    agents = envs[0].possible_agents
    refs = (p0, p1)
    per_game: list[list[Policy] | None] = [None, None]
    shared: list[Policy | None] = [None, None]
    for i, ref in enumerate(refs):
        if ref.kind == "scripted":
            space = envs[0].action_space(agents[i])
            per_game[i] = [make_scripted(ref.name, env_id, space, m.seed * 2 + i) for m in matches]
        else:
            shared[i] = load(ref, i)

    n = len(matches)
    obs = []
    for env, m in zip(envs, matches, strict=True):
        o, _ = env.reset(seed=m.seed)
        obs.append(o)
    returns = np.zeros((n, 2))
    lengths = np.zeros(n, dtype=int)
    outcomes = ["ongoing"] * n
    traj: list[dict[str, list] | None] = [
        {"obs0": [], "obs1": [], "act0": [], "act1": [], "reward": [], "state": []} if r else None
        for r in record
    ]
    active = list(range(n))
    while active:
        actions = np.empty((2, n), dtype=object)
        for i in range(2):
            batch = np.stack([obs[g][agents[i]] for g in active])
            policy = shared[i]
            if policy is not None:
                acts = policy.act(batch)
                for row, g in enumerate(active):
                    actions[i, g] = acts[row]
            else:
                scripted = per_game[i]
                assert scripted is not None
                for row, g in enumerate(active):
                    actions[i, g] = scripted[g].act(batch[row : row + 1])[0]
        still = []
        for g in active:
            env = envs[g]
            t = traj[g]
            if t is not None:
                t["state"].append(env.state())
                t["obs0"].append(obs[g][agents[0]])
                t["obs1"].append(obs[g][agents[1]])
                t["act0"].append(actions[0, g])
                t["act1"].append(actions[1, g])
            o, rewards, terms, truncs, infos = env.step(
                {agents[0]: actions[0, g], agents[1]: actions[1, g]}
            )
            returns[g] += (rewards[agents[0]], rewards[agents[1]])
            lengths[g] += 1
            if t is not None:
                t["reward"].append(rewards[agents[0]])
            obs[g] = o
            if terms[agents[0]] or truncs[agents[0]]:
                outcomes[g] = infos[agents[0]].get("outcome", "draw")
            else:
                still.append(g)
        active = still

    results = []
    for g, m in enumerate(matches):
        result = GameResult(
            m,
            float(returns[g, 0]),
            int(lengths[g]),
            outcomes[g],
            {agents[0]: float(returns[g, 0]), agents[1]: float(returns[g, 1])},
        )
        t = traj[g]
        if t is not None and trajectory_dir is not None and root is not None:
            arrays = {k: np.asarray(np.stack(v), dtype=np.float32) for k, v in t.items()}
            name = f"{_safe(p0.label)}__{_safe(p1.label)}__{m.game_index:05d}.npz"
            path = trajectory_dir / name
            result.sha256 = write_trajectory(path, arrays)
            result.trajectory = str(path.relative_to(root))
        results.append(result)
    return results


def _safe(label: str) -> str:
    return label.replace(":", "-").replace("/", "-")
