"""Running a tournament into the store: schedule → chunks (Ray tasks) → games rows.

The driver is the only writer. A chunk (the games of one pairing) is stored in one
transaction, whole or not at all; a rerun plays only the chunks still missing, so a
finished tournament plays none and an interrupted one ends with the same scores as an
uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from stackarena.agents.checkpoint import CorruptCheckpointError, load_checkpoint, write_atomic
from stackarena.agents.failpoints import failpoint
from stackarena.platform.core.driver import Workers, holding, run_tasks
from stackarena.platform.core.errors import ArtifactError, ConfigError, regular_file
from stackarena.platform.core.launch import check_cluster_first, check_workers, existing_store
from stackarena.platform.core.ray_session import Placement
from stackarena.platform.core.store import (
    Checkpoint,
    Game,
    Run,
    Sweep,
    Tournament,
    confined,
    open_store,
)
from stackarena.tournaments import schedule as sched
from stackarena.tournaments.entrants import trained_agents
from stackarena.tournaments.kinds import Params, kind
from stackarena.tournaments.play import play_job


@dataclass(frozen=True)
class TournamentRequest:
    """A tournament to play: the sweep, the kind and its parameters (`Kind.parameters`:
    games, settings and the kind's own), and how to play it (storage, workers, device)."""

    sweep: str
    kind: str
    root: Path
    db_url: str
    params: Params | None = None  # None: the kind's defaults
    trajectories: str = "1"  # "all", "none" or N: the first N games of each pairing
    workers: int = 2
    address: str | None = None
    device: str = "cpu"
    command: str = ""
    placement: Placement = field(default_factory=Placement)  # what each chunk asks Ray for

    @classmethod
    def of(cls, sweep: str, kind_name: str, root: Path, db_url: str, **options: Any):
        """A request from the kind's parameters and the playing options, by keyword
        (`games=2, opponent="balancer", workers=1`); unknown names are refused."""
        own = {f.name for f in dataclasses.fields(cls)}
        playing = {k: v for k, v in options.items() if k in own}
        params = kind(kind_name).make_params(**{k: v for k, v in options.items() if k not in own})
        return cls(sweep, kind_name, root, db_url, params, **playing)

    @property
    def chosen(self) -> Params:
        """The parameters, the kind's defaults where none were given."""
        return self.params if self.params is not None else kind(self.kind).make_params()

    def identity(self) -> dict[str, Any]:
        """What makes two requests the same tournament (storage choices excluded)."""
        return {"sweep": self.sweep, "kind": self.kind, **kind(self.kind).record(self.chosen)}


@dataclass
class TournamentOutcome:
    tournament_id: int
    name: str
    expected: int
    played: int
    skipped: int
    seconds: float
    problems: list[str] = field(default_factory=list)  # one line per unplayed part
    unfinished_runs: int = 0  # runs of the sweep not done: the tournament leaves them out


def parse_trajectories(text: str) -> str:
    if text in ("all", "none") or (text.isascii() and text.isdigit()):
        return text
    raise ConfigError(f"--trajectories: use all, none or a number of games, got {text!r}")


def tournament_request(
    sweep: str,
    kind_name: str,
    root: Path,
    db: str | None = None,
    *,
    params: Params | None = None,
    trajectories: str | None = None,
    workers: int = 2,
    address: str | None = None,
    device: str = "cpu",
    no_ray: bool = False,
    placement: Placement | None = None,
    command: str = "",
) -> TournamentRequest:
    """The request `run_tournament` plays, every part checked before anything is written
    (ConfigError, StoreError, RayStartError). `trajectories` None: the kind's default."""
    check_workers(workers, device, address, no_ray)
    kept = parse_trajectories(trajectories or kind(kind_name).trajectories)
    url = existing_store(root, db)
    check_cluster_first(address, device, no_ray)
    return TournamentRequest(sweep, kind_name, root, url, params, kept, workers, address,
                             device, command, placement or Placement())  # fmt: skip


def summary(outcome: TournamentOutcome, sweep: str) -> list[tuple[str, bool]]:
    """What a tournament did, line by line, each with whether it is a note or an error
    (standard error) rather than the result (standard output)."""
    lines = [(
        f"note: {outcome.unfinished_runs} runs of sweep {sweep!r} are not done; this "
        "tournament covers the finished ones (rerun it once they are for one that covers all)",
        True,
    )] if outcome.unfinished_runs else []  # fmt: skip
    lines.append((
        f"tournament {outcome.tournament_id} ({outcome.name}): {outcome.played} games "
        f"played, {outcome.skipped} already stored, {outcome.expected} in all, "
        f"{outcome.seconds:.1f}s",
        False,
    ))  # fmt: skip
    return lines + [(f"error: {problem}", True) for problem in outcome.problems]


def _record_flags(matches: list[sched.Match], trajectories: str) -> list[bool]:
    if trajectories == "all":
        return [True] * len(matches)
    if trajectories == "none":
        return [False] * len(matches)
    return [m.game_index < int(trajectories) for m in matches]


def plan(
    request: TournamentRequest, session: Session
) -> tuple[Sweep, str, list[sched.Match], dict]:
    """Check the request against the store; return the sweep, the tournament's name (its
    parameters and the agents it covers), its matches and the agents' files."""
    tournament_kind = kind(request.kind)
    params = request.chosen
    if params.games < 1:
        games = next(  # the option's own name: disturbance trials are its games
            o.name for o in tournament_kind.options() if o.field == "games"
        )
        raise ConfigError(f"--{games.replace('_', '-')} must be ≥ 1, got {params.games}")
    sweep = session.scalar(select(Sweep).where(Sweep.name == request.sweep))
    if sweep is None:
        known = ", ".join(session.scalars(select(Sweep.name))) or "none"
        raise ConfigError(f"no sweep named {request.sweep!r} (sweeps: {known})")
    agents, files = trained_agents(session, sweep)
    if not agents:
        raise ConfigError(f"sweep {request.sweep!r} has no finished runs yet")
    known_settings = sorted({a.setting for a in agents})
    for s in params.settings:
        if s not in known_settings:
            raise ConfigError(
                f"--setting: {s!r} is not a finished setting of the sweep; "
                f"known: {', '.join(known_settings)}"
            )
    tournament_kind.check(params, sweep)
    players, files, covered = tournament_kind.players(params, session, sweep, agents, files)
    name = tournament_name(request, covered)
    matches = tournament_kind.schedule(name, params, players)
    return sweep, name, matches, files


def stored_keys(session: Session, tournament_id: int) -> set[tuple[str, str, int]]:
    query = select(Game.p0, Game.p1, Game.game_index).where(Game.tournament_id == tournament_id)
    return {(p0, p1, g) for p0, p1, g in session.execute(query)}


def tournament_name(request: TournamentRequest, agents: list[str]) -> str:
    """`<sweep>/<kind>/<hash>`: the hash covers the parameters and the checkpoints that
    play, so a tournament's games are fixed once it exists (a sweep that finished more
    runs since makes a new tournament, never more games than expected in an old one)."""
    text = json.dumps({**request.identity(), "agents": agents}, sort_keys=True)
    return f"{request.sweep}/{request.kind}/{hashlib.sha256(text.encode()).hexdigest()[:10]}"


def chunks(matches: list[sched.Match], max_games: int = 320) -> list[list[sched.Match]]:
    """Whole pairings of one setting, in schedule order, up to `max_games` a chunk.

    Chunks depend on the schedule alone, so a rerun replays exactly the same batches.
    """
    pairings: dict[tuple, list[sched.Match]] = {}
    for m in matches:
        pairings.setdefault((m.setting, m.env_options, m.p0.label, m.p1_label), []).append(m)
    out: list[list[sched.Match]] = []
    last_group = None
    for (setting, options, _, _), games in pairings.items():
        group = (setting, options)
        if out and group == last_group and len(out[-1]) + len(games) <= max_games:
            out[-1] += games
        else:
            out.append(list(games))
        last_group = group
    return out


def read_files(
    root: Path, files: dict[str, tuple[str, str]]
) -> tuple[dict[str, bytes], dict[str, str]]:
    """The bytes of every actors file that loads, and {label: reason} for every one that
    is missing, does not match its sha256 or is no checkpoint that loads without
    executing code."""
    good, bad = {}, {}
    for label, (path, sha) in files.items():
        try:
            file = regular_file(confined(root, path), "actors file")
            data = file.read_bytes()
            load_checkpoint(file, sha, data)
            good[label] = data
        except FileNotFoundError:
            bad[label] = f"{path}: missing"
        except ArtifactError as error:  # a path that leaves the root
            bad[label] = str(error)
        except CorruptCheckpointError as error:
            reason = "does not match its sha256" if "sha256" in str(error) else "unreadable"
            bad[label] = f"{path}: {reason}"
    return good, bad


def run_tournament(
    request: TournamentRequest, progress: Any = None, use_ray: bool = True
) -> TournamentOutcome:
    """Play the tournament's games not stored yet, holding its lease."""

    def named(engine: Engine) -> tuple[str, str]:
        with Session(engine) as session:
            name = plan(request, session)[1]
        return f"tournament:{name}", f"tournament {name!r}"

    with holding(request.db_url, named) as engine:
        return _drive_tournament(request, engine, progress, use_ray)


def _check_identity(tournament: Tournament, request: TournamentRequest, sweep_id: int) -> None:
    """A stored tournament of this name is this one (its sweep, kind and record), or the
    request is refused in one line: games are never added to another tournament."""
    wanted = json.loads(json.dumps(request.identity()))  # as stored: lists, not tuples
    if (tournament.sweep_id, tournament.kind, tournament.config) != (sweep_id, request.kind,
                                                                     wanted):  # fmt: skip
        raise ConfigError(
            f"a stored tournament is named {tournament.name!r} but is another "
            f"({tournament.kind} of its own record); nothing was added to it (rename or "
            "remove that tournament)"
        )


def _drive_tournament(
    request: TournamentRequest, engine: Engine, progress: Any, use_ray: bool
) -> TournamentOutcome:
    start = time.perf_counter()
    with Session(engine) as session:
        sweep, name, matches, files = plan(request, session)
        tournament = session.scalar(select(Tournament).where(Tournament.name == name))
        if tournament is not None:
            _check_identity(tournament, request, sweep.id)
        # The tournament's row is written with its first games, so a tournament that
        # never got to play (Ray would not start, a file was bad) leaves nothing behind.
        tournament_id = tournament.id if tournament is not None else None
        stored = stored_keys(session, tournament_id) if tournament_id is not None else set()
        unfinished = session.scalar(
            select(func.count(Run.id)).where(Run.sweep_id == sweep.id, Run.status != "done")
        )
        env = (sweep.env_id, dict(sweep.grid.get("env_options", {})))
        writer = GameWriter(engine, request, sweep.id, sweep.env_id, name, len(matches),
                            tournament_id=tournament_id, progress=progress)  # fmt: skip
    jobs = _jobs(request, name, env, matches, files, stored, writer.problems)
    skipped = sum(m.key in stored for m in matches)
    if progress is not None:
        progress.begin(total=len(matches), done=skipped)

    def ray_task() -> Any:
        from stackarena.tournaments.ray_tasks import play_task  # Ray: only if used

        return play_task

    where = Workers(request.workers, request.address, request.placement, use_ray)
    run_tasks(jobs, play_job, ray_task, where, writer.store, writer.failed)
    if progress is not None:
        progress.end()
    return TournamentOutcome(
        writer.tournament_id if writer.tournament_id is not None else -1,  # -1: an empty plan
        name,
        len(matches),
        writer.played,
        skipped,
        time.perf_counter() - start,
        writer.problems,
        int(unfinished or 0),
    )


def _jobs(
    request: TournamentRequest,
    name: str,
    env: tuple[str, dict[str, Any]],
    matches: list[sched.Match],
    files: dict[str, tuple[str, str]],
    stored: set[tuple[str, str, int]],
    problems: list[str],
) -> list[dict[str, Any]]:
    """The chunks still to play, each a job a worker plays without seeing the root (the
    actors it needs as bytes); an agent whose file is bad is named in `problems` and its
    games left out."""
    actors, bad = read_files(request.root, files)
    for label, reason in sorted(bad.items()):
        lost = [m for m in matches if m.key not in stored and label in (m.p0.label, m.p1.label)]
        pairings = len({(m.p0.label, m.p1_label) for m in lost})
        problems.append(f"{label} ({reason}): {pairings} pairings, {len(lost)} games not played")
    # Chunks come from the whole schedule (so they are the same on every rerun); the
    # games of an agent whose file is bad are taken out of them, the rest played.
    playable = [
        [m for m in c if m.p0.label not in bad and m.p1.label not in bad] for c in chunks(matches)
    ]
    jobs = []
    for chunk in [c for c in playable if any(m.key not in stored for m in c)]:
        labels = {m.p0.label for m in chunk} | {m.p1.label for m in chunk}
        jobs.append(
            {
                "env_id": env[0],
                "env_options": env[1],
                "matches": chunk,
                "record": _record_flags(chunk, request.trajectories),
                "trajectory_dir": f"tournaments/{name.replace('/', '-')}",
                "device": request.device,
                "files": {k: v for k, v in files.items() if k in labels},
                "actors": {k: actors[k] for k in labels if k in actors},
            }
        )
    return jobs


@dataclass
class GameWriter:
    """The driver's side of a tournament: each chunk's games written in one transaction
    (the tournament's row with the first), each failed chunk named in `problems`."""

    engine: Engine
    request: TournamentRequest
    sweep_id: int
    env_id: str
    name: str
    expected: int  # games in the whole schedule
    tournament_id: int | None = None
    played: int = 0
    problems: list[str] = field(default_factory=list)
    progress: Any = None

    def store(self, job: dict[str, Any], rows: list[dict[str, Any]]) -> None:
        with Session(self.engine) as session, session.begin():
            if self.tournament_id is None:
                self.tournament_id = self._create(session)
            have = stored_keys(session, self.tournament_id)
            for row in rows:
                if (row["p0"], row["p1"], row["game_index"]) not in have:
                    session.add(self._game(row))
                    self.played += 1
        failpoint("tournament:stored")
        if self.progress is not None:
            self.progress.advance(len(rows))

    def _create(self, session: Session) -> int:
        request = self.request
        tournament = Tournament(
            sweep_id=self.sweep_id,
            name=self.name,
            kind=request.kind,
            config=request.identity(),
            env_id=self.env_id,
            games_expected=self.expected,
            command=request.command,
        )
        session.add(tournament)
        session.flush()
        return tournament.id

    def _game(self, row: dict[str, Any]) -> Game:
        """A played game's row; its trajectory, checked against its hash, written under
        the root (the driver writes every file)."""
        data = row.pop("data")
        size = 0
        if row["trajectory"]:
            if hashlib.sha256(data).hexdigest() != row["sha256"]:
                raise ArtifactError(f"trajectory {row['trajectory']} arrived damaged")
            write_atomic(confined(self.request.root, row["trajectory"]), data)
            size = len(data)
        ids = {
            f"{side}_checkpoint_id": int(label.split(":", 1)[1])
            if label.startswith("checkpoint:") and "@" not in label
            else None
            for side, label in (("p0", row["p0"]), ("p1", row["p1"]))
        }
        return Game(tournament_id=self.tournament_id, env_id=self.env_id, bytes=size, **row, **ids)

    def failed(self, job: dict[str, Any], error: BaseException) -> None:
        first = job["matches"][0]
        lines = str(error).strip().splitlines()
        self.problems.append(
            f"chunk of {first.setting} ({first.p0.label} vs {first.p1_label}, "
            f"{len(job['matches'])} games) failed: {type(error).__name__}: "
            f"{lines[0] if lines else ''}"
        )


def tournament_table(url: str) -> list[dict[str, Any]]:
    """Each tournament: kind, settings, games expected and stored, trajectory bytes."""
    engine = open_store(url, create=False)
    rows = []
    with Session(engine) as session:
        for t in session.scalars(select(Tournament).order_by(Tournament.id)):
            stored, size = session.execute(
                select(func.count(Game.id), func.coalesce(func.sum(Game.bytes), 0)).where(
                    Game.tournament_id == t.id
                )
            ).one()
            settings = list(
                session.scalars(
                    select(Game.setting)
                    .where(Game.tournament_id == t.id)
                    .distinct()
                    .order_by(Game.setting)
                )
            )
            rows.append(
                {
                    "id": t.id,
                    "name": t.name,
                    "sweep": t.sweep.name,
                    "kind": t.kind,
                    "env_id": t.env_id,
                    "config": t.config,
                    "settings": settings,
                    "games_expected": t.games_expected,
                    "games_stored": stored,
                    "trajectory_bytes": int(size),
                    "created": t.created.isoformat(),
                }
            )
    engine.dispose()
    return rows


def game_table(url: str, tournament_id: int) -> list[dict[str, Any]]:
    """The games of one tournament, in the order they were stored."""
    engine = open_store(url, create=False)
    with Session(engine) as session:
        if session.get(Tournament, tournament_id) is None:
            known = (
                ", ".join(map(str, session.scalars(select(Tournament.id).order_by(Tournament.id))))
                or "none"
            )
            raise ConfigError(f"no tournament {tournament_id} (tournaments: {known})")

        def named(label: str, checkpoint_id: int | None, role: int) -> str:
            """A trained player as setting #seed role @step; a scripted one by its label."""
            c = session.get(Checkpoint, checkpoint_id) if checkpoint_id is not None else None
            if c is None:
                return label
            run = session.get_one(Run, c.run_id)
            roles = list(c.roles or [])
            who = roles[role] if role < len(roles) else f"player_{role}"
            return f"{run.setting} #{run.seed_index} {who} @{c.step}"

        rows = [
            {
                "id": g.id,
                "p0": g.p0,
                "p1": g.p1,
                "player0": named(g.p0, g.p0_checkpoint_id, 0),
                "player1": named(g.p1, g.p1_checkpoint_id, 1),
                "setting": g.setting,
                "game_index": g.game_index,
                "seed": g.seed,
                "score": g.score,
                "length": g.length,
                "outcome": g.outcome,
                "trajectory": g.trajectory,
            }
            for g in session.scalars(
                select(Game).where(Game.tournament_id == tournament_id).order_by(Game.id)
            )
        ]
    engine.dispose()
    return rows
