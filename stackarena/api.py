"""Trained agents from Python: find one in a store, play games with it.

`load_policy` reads the store (SQLite under a root, or `db=` any store URL) and checks
the actors file it names (confined to the root, its sha256, a weights-only load);
`evaluate` plays games exactly as a tournament's chunk does (`tournaments.play`), so
its scores are comparable with a tournament's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from stackarena.agents.actor_policy import ActorPolicy
from stackarena.agents.policies import Policy
from stackarena.envs import make, spec
from stackarena.platform.core.errors import ConfigError
from stackarena.platform.core.store import Checkpoint, Run, Sweep, confined, default_url, open_store
from stackarena.tournaments.play import play_chunk
from stackarena.tournaments.schedule import AgentRef, Match, match_seed


def load_policy(
    root: str | Path,
    sweep: str,
    setting: str,
    seed: int = 0,
    role: int | str = 0,
    step: int | str = "final",
    *,
    db: str | None = None,
    device: str = "cpu",
) -> ActorPolicy:
    """The stored actor of `role` (a player index, or the game's agent name) of the run
    of `setting` with seed index `seed` in `sweep`, at checkpoint `step` ("final": the
    last checkpoint of a finished run). Raises ConfigError, in one line, for anything not
    stored."""
    root = Path(root)
    engine = open_store(db or default_url(root), create=False)
    try:
        with Session(engine) as session:
            found = session.scalar(select(Sweep).where(Sweep.name == sweep))
            if found is None:
                names = ", ".join(session.scalars(select(Sweep.name)).all()) or "none"
                raise ConfigError(f"no sweep named {sweep!r} (stored: {names})")
            run = session.scalar(
                select(Run).where(
                    Run.sweep_id == found.id, Run.setting == setting, Run.seed_index == seed
                )
            )
            if run is None:
                settings = sorted({r.setting for r in found.runs})
                raise ConfigError(
                    f"no run of setting {setting!r} with seed index {seed} in {sweep!r} "
                    f"(settings: {', '.join(settings)})"
                )
            agents = make(found.env_id).possible_agents
            player = _player(role, agents)
            query = select(Checkpoint).where(Checkpoint.run_id == run.id)
            if step == "final":
                if run.status != "done":
                    raise ConfigError(
                        f"run {run.id} ({setting}, seed {seed}) is {run.status}: give a step"
                    )
                checkpoint = session.scalar(query.order_by(Checkpoint.step.desc()).limit(1))
            else:
                checkpoint = session.scalar(query.where(Checkpoint.step == int(step)))
            if checkpoint is None:
                steps = [c.step for c in run.checkpoints]
                raise ConfigError(
                    f"run {run.id} has no checkpoint at step {step} (stored: {steps})"
                )
            path, sha256 = confined(root, checkpoint.path), checkpoint.sha256
            name = f"{sweep}/{setting}/seed{seed}@{checkpoint.step}:{agents[player]}"
    finally:
        engine.dispose()
    policy = ActorPolicy.from_checkpoint(path, player, sha256=sha256, device=device)
    policy.name = name
    return policy


def _player(role: int | str, agents: list[str]) -> int:
    if isinstance(role, str) and role in agents:
        return agents.index(role)
    if isinstance(role, int) and not isinstance(role, bool) and 0 <= role < len(agents):
        return role
    raise ConfigError(f"role must be 0, 1 or one of {', '.join(agents)}, got {role!r}")


@dataclass(frozen=True)
class Evaluation:
    """The games of one pairing: player 0's score in each, the game lengths and the
    outcomes as the game names them."""

    game: str
    players: tuple[str, str]
    scores: np.ndarray
    lengths: np.ndarray
    outcomes: tuple[str, ...]

    @property
    def mean(self) -> float:
        return float(self.scores.mean())

    @property
    def stderr(self) -> float:
        n = len(self.scores)
        return float(self.scores.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")

    def __str__(self) -> str:
        counts = {o: self.outcomes.count(o) for o in sorted(set(self.outcomes))}
        tally = ", ".join(f"{k} {v}" for k, v in counts.items())
        return (
            f"{self.players[0]} vs {self.players[1]} on {self.game}: player 0 scores "
            f"{self.mean:+.2f} ± {self.stderr:.2f} over {len(self.scores)} games ({tally})"
        )


def evaluate(
    player0: Policy | str,
    player1: Policy | str,
    game: str,
    games: int = 10,
    seed: int = 0,
    **env_options: Any,
) -> Evaluation:
    """Play `games` games of `game` (a short name or a versioned id, with its options)
    between two players, each a policy (`load_policy`, or any object with `act`) or a
    scripted player's name; game i's seed derives from `seed` and i, as a tournament's."""
    env_id = spec(game).id
    if games < 1:
        raise ConfigError(f"games must be ≥ 1, got {games}")
    refs, policies = [], {}
    for i, player in enumerate((player0, player1)):
        if isinstance(player, str):
            refs.append(AgentRef("scripted", player))
        else:
            refs.append(AgentRef("policy", str(i), identity=getattr(player, "name", str(i))))
            policies[str(i)] = player
    matches = [
        Match(refs[0], refs[1], g, match_seed(f"evaluate/{seed}", refs[0], refs[1], g), "evaluate")
        for g in range(games)
    ]
    results = play_chunk(
        env_id,
        dict(env_options),
        matches,
        lambda ref, _player: policies[ref.name],
        [False] * games,
        None,
    )
    names = tuple(
        p if isinstance(p, str) else getattr(p, "name", type(p).__name__)
        for p in (player0, player1)
    )
    return Evaluation(
        env_id,
        (names[0], names[1]),
        np.array([r.score for r in results]),
        np.array([r.length for r in results]),
        tuple(r.outcome for r in results),
    )
