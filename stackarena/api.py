"""Trained agents and results from Python: find an agent in a store, play games with it,
read a sweep's runs, metrics and games as pandas DataFrames.

`load_policy` reads the store (SQLite under a root, or `db=` any store URL) and checks
the actors file it names (confined to the root, its sha256, a weights-only load);
`evaluate` plays games exactly as a tournament's chunk does (`tournaments.play`), so
its scores are comparable with a tournament's.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import select, text
from sqlalchemy.orm import Session

from stackarena.agents.actor_policy import ActorPolicy
from stackarena.agents.policies import Policy
from stackarena.agents.scripted import scripted_names
from stackarena.envs import EnvSpec, UnknownEnvError, make, spec
from stackarena.platform.core.errors import ConfigError
from stackarena.platform.core.launch import check_device
from stackarena.platform.core.queries import reason_of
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
    last checkpoint of a finished run). Raises ConfigError, in one line naming the
    argument, for a bad value or anything not stored."""
    root = _root(root, db)
    for name, value in (("sweep", sweep), ("setting", setting)):
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{name} must be a name (a string), got {value!r}")
    _integer("seed", seed, 0)
    if step != "final":
        _integer("step", step, 0, 'or "final"')
    _device(device)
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
            env_id, options = found.env_id, dict(run.config.get("env_options") or {})
    finally:
        engine.dispose()
    policy = ActorPolicy.from_checkpoint(path, player, sha256=sha256, device=device)
    policy.name, policy.env_id, policy.env_options, policy.player = name, env_id, options, player
    return policy


def _root(root: object, db: str | None) -> Path:
    if not isinstance(root, (str, Path)):
        raise ConfigError(f"root must be a path, got {root!r}")
    root = Path(root)
    if db is None and not (root / "arena.db").is_file():
        raise ConfigError(f"root {root}: no store there (no arena.db; or give db=URL)")
    return root


def _integer(name: str, value: object, low: int, alternative: str = "") -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        more = f" {alternative}" if alternative else ""
        raise ConfigError(f"{name} must be an integer ≥ {low}{more}, got {value!r}")
    return value


def _device(device: object) -> None:
    if not isinstance(device, str):
        raise ConfigError(f"device must be cpu or cuda, got {device!r}")
    try:
        check_device(device)
    except ConfigError as error:
        raise ConfigError(str(error).replace("--device", "device")) from None


def _game(game: object) -> EnvSpec:
    if not isinstance(game, str):
        raise ConfigError(f"game must be a game's name or id, got {game!r}")
    try:
        return spec(game)
    except UnknownEnvError as error:
        raise ConfigError(str(error)) from None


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
    game: str | None = None,
    games: int = 10,
    seed: int = 0,
    **env_options: Any,
) -> Evaluation:
    """Play `games` games between two players, each a policy (`load_policy`, or any
    object with `act`) or a scripted player's name; game i's seed derives from `seed`
    and i, as a tournament's. `game` (a short name or a versioned id) and its options
    default to those a stored policy was trained on; a policy whose game, observation
    or action widths do not fit is refused in one line (ConfigError)."""
    players = (player0, player1)
    for i, player in enumerate(players):
        if not isinstance(player, str) and not callable(getattr(player, "act", None)):
            raise ConfigError(
                f"player{i} must be a policy (an object with act) or a scripted player's "
                f"name, got {type(player).__name__}"
            )
    trained: list[Any] = [p for p in players if isinstance(getattr(p, "env_id", None), str)]
    if game is None:
        if not trained:
            raise ConfigError("game: give the game (neither player says what it was trained on)")
        game = trained[0].env_id
    env_spec = _game(game)
    _integer("games", games, 1)
    _integer("seed", seed, 0)
    if not env_options:  # the options the stored policies were trained with, if they agree
        known = {repr(sorted(p.env_options.items())): p.env_options for p in trained
                 if p.env_id == env_spec.id}  # fmt: skip
        if len(known) > 1:
            raise ConfigError(
                "env_options: the players were trained with different game options "
                f"({', '.join(known)}); give them"
            )
        env_options = dict(next(iter(known.values()), {}))
    env_id = env_spec.id
    try:
        env = make(env_id, **env_options)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{env_spec.short_name} options {env_options}: {error}") from None
    _check_players(players, env, env_id)
    refs, policies = [], {}
    for i, player in enumerate(players):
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
    options = ", ".join(f"{k}={v}" for k, v in sorted(env_options.items()))
    return Evaluation(
        f"{env_id} ({options})" if options else env_id,
        (names[0], names[1]),
        np.array([r.score for r in results]),
        np.array([r.length for r in results]),
        tuple(r.outcome for r in results),
    )


def _check_players(players: tuple[Any, Any], env: Any, env_id: str) -> None:
    """Each scripted name is one of the game's; each policy was trained on this game (where
    it says) and takes this player's observations and actions."""
    for i, player in enumerate(players):
        agent = env.possible_agents[i]
        if isinstance(player, str):
            if player not in scripted_names(env_id):
                known = ", ".join(scripted_names(env_id))
                raise ConfigError(f"player{i}: no scripted player {player!r} for {env_id}; "
                                  f"known: {known}")  # fmt: skip
            continue
        name = getattr(player, "name", type(player).__name__)
        trained_on = getattr(player, "env_id", None)
        if isinstance(trained_on, str) and trained_on != env_id:
            raise ConfigError(f"player{i} ({name}) was trained on {trained_on}, not {env_id}")
        obs = env.observation_space(agent).shape[0]
        act = env.action_space(agent).shape[0]
        widths = (getattr(player, "obs_dim", obs), getattr(player, "act_dim", act))
        if widths != (obs, act):
            raise ConfigError(
                f"player{i} ({name}) observes {widths[0]} and acts in {widths[1]} dimensions; "
                f"{env_id}'s {agent} observes {obs} and acts in {act}"
            )


# Results as DataFrames ---------------------------------------------------------------
RUN_COLUMNS = ("id", "setting", "algo", "leader", "lam", "seed_index", "seed", "status",
               "steps_done", "seconds", "error", "config")  # fmt: skip


def runs(root: str | Path, sweep: str, *, db: str | None = None) -> pd.DataFrame:
    """The runs of `sweep`, one row each: id, setting, algo, leader, λ, seed index, seed,
    status, steps done, seconds, the failure's last line (error), and every value of its
    resolved config as a column `config.<key>`."""
    with _reading(root, sweep, db) as (engine, sweep_id):
        frame = pd.read_sql(
            text(f"SELECT {', '.join(RUN_COLUMNS)} FROM runs WHERE sweep_id = :s ORDER BY id"),
            engine, params={"s": sweep_id},
        )  # fmt: skip
    configs = frame.pop("config").map(lambda c: json.loads(c) if isinstance(c, str) else c)
    frame["error"] = frame["error"].map(reason_of)
    flat = pd.json_normalize(configs.tolist(), max_level=0).add_prefix("config.")
    return pd.concat([frame, flat], axis=1)


def metrics(
    root: str | Path, sweep: str, names: list[str] | None = None, *, db: str | None = None
) -> pd.DataFrame:
    """Every stored metric of `sweep`'s runs (or those in `names`), one row a value:
    run_id, setting, seed_index, step, name, value."""
    if names is not None and (not isinstance(names, list) or not all(
            isinstance(n, str) for n in names)):  # fmt: skip
        raise ConfigError(f"names must be a list of metric names, got {names!r}")
    with _reading(root, sweep, db) as (engine, sweep_id):
        query = ("SELECT m.run_id, r.setting, r.seed_index, m.step, m.name, m.value FROM "
                 "metrics m JOIN runs r ON r.id = m.run_id WHERE r.sweep_id = :s")  # fmt: skip
        frame = pd.read_sql(text(query + " ORDER BY m.run_id, m.step, m.id"), engine,
                            params={"s": sweep_id})  # fmt: skip
    return frame if names is None else frame[frame["name"].isin(names)].reset_index(drop=True)


def games(root: str | Path, sweep: str, *, db: str | None = None) -> pd.DataFrame:
    """Every stored game of `sweep`'s tournaments, one row each: the tournament and its
    kind, each player's setting, seed index and checkpoint step (None: a scripted
    player, named in p0/p1), player 0's score, the length, the outcome, and the game's
    statistics as columns `stats.<name>`."""
    with _reading(root, sweep, db) as (engine, sweep_id):
        query = (
            "SELECT g.id, t.name AS tournament, t.kind, g.p0, g.p1, r0.setting AS "
            "p0_setting, r0.seed_index AS p0_seed, c0.step AS p0_step, r1.setting AS "
            "p1_setting, r1.seed_index AS p1_seed, c1.step AS p1_step, g.game_index, "
            "g.seed, g.score, g.length, g.outcome, g.stats FROM games g JOIN tournaments t "
            "ON t.id = g.tournament_id LEFT JOIN checkpoints c0 ON c0.id = "
            "g.p0_checkpoint_id LEFT JOIN runs r0 ON r0.id = c0.run_id LEFT JOIN "
            "checkpoints c1 ON c1.id = g.p1_checkpoint_id LEFT JOIN runs r1 ON r1.id = "
            "c1.run_id WHERE t.sweep_id = :s ORDER BY g.id"
        )
        frame = pd.read_sql(text(query), engine, params={"s": sweep_id})
    stats = frame.pop("stats").map(lambda s: json.loads(s) if isinstance(s, str) else s or {})
    flat = pd.json_normalize(stats.tolist(), max_level=0).add_prefix("stats.")
    return pd.concat([frame, flat], axis=1)


@contextmanager
def _reading(root: str | Path, sweep: str, db: str | None) -> Iterator[tuple[Any, int]]:
    """The store (read-only use) and the id of `sweep`, each argument checked."""
    path = _root(root, db)
    if not isinstance(sweep, str) or not sweep:
        raise ConfigError(f"sweep must be a name (a string), got {sweep!r}")
    engine = open_store(db or default_url(path), create=False)
    try:
        with Session(engine) as session:
            found = session.scalar(select(Sweep.id).where(Sweep.name == sweep))
            if found is None:
                names = ", ".join(session.scalars(select(Sweep.name)).all()) or "none"
                raise ConfigError(f"no sweep named {sweep!r} (stored: {names})")
        yield engine, found
    finally:
        engine.dispose()
