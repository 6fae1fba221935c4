"""What a report reads from the store: plain SQL, kept with each table it feeds."""

from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd
from sqlalchemy import text
from sqlalchemy.engine import Engine

from stackarena.platform.grid import GridError

SWEEP_SQL = (
    "SELECT id, name, env_id, grid, command, code_version, created FROM sweeps WHERE name = :sweep"
)
RUNS_SQL = (
    "SELECT id, setting, algo, leader, lam, seed_index, seed, status, steps_done "
    "FROM runs WHERE sweep_id = :sweep_id ORDER BY id"
)
METRICS_SQL = (
    "SELECT m.run_id, r.setting, r.seed_index, m.step, m.name, m.value FROM metrics m "
    "JOIN runs r ON r.id = m.run_id WHERE r.sweep_id = :sweep_id AND m.name IN "
    "('episode/score', 'update/critic_loss', 'update/cg_residual', "
    "'update/implicit_ratio')"
)
AGENTS_SQL = (
    "SELECT c.id, r.setting, r.seed_index FROM checkpoints c JOIN runs r ON r.id = c.run_id "
    "WHERE r.sweep_id = :sweep_id"
)
TOURNAMENTS_SQL = (
    "SELECT id, name, kind, config, env_id, games_expected, command FROM tournaments "
    "WHERE sweep_id = :sweep_id ORDER BY id"
)
GAMES_SQL = (
    "SELECT id, p0, p1, setting, game_index, score, length, outcome, stats FROM games "
    "WHERE tournament_id = :tournament_id ORDER BY id"
)


@dataclass
class TournamentData:
    id: int
    name: str
    kind: str
    config: dict
    games_expected: int
    command: str
    games: pd.DataFrame
    query: str = GAMES_SQL

    @property
    def trained_role(self) -> int:
        return int(self.config.get("role", 0)) if self.kind == "heuristic" else 0


@dataclass
class ReportData:
    sweep: dict
    runs: pd.DataFrame
    metrics: pd.DataFrame
    tournaments: list[TournamentData] = field(default_factory=list)
    queries: dict[str, str] = field(default_factory=dict)
    agents: dict[str, int] = field(default_factory=dict)  # checkpoint label → seed index


def _json(value):
    import json

    return json.loads(value) if isinstance(value, str) else value


def load(engine: Engine, sweep: str, tournament_ids: list[int] | None = None) -> ReportData:
    with engine.connect() as c:
        row = c.execute(text(SWEEP_SQL), {"sweep": sweep}).mappings().first()
        if row is None:
            raise GridError(f"no sweep named {sweep!r}")
        sweep_row = {**row, "grid": _json(row["grid"])}
        params = {"sweep_id": sweep_row["id"]}
        runs = pd.read_sql(text(RUNS_SQL), c, params=params)
        metrics = pd.read_sql(text(METRICS_SQL), c, params=params)
        agents = {f"checkpoint:{cid}": seed for cid, _, seed in c.execute(text(AGENTS_SQL), params)}
        tournaments = []
        for t in c.execute(text(TOURNAMENTS_SQL), params).mappings():
            if tournament_ids and t["id"] not in tournament_ids:
                continue
            games = pd.read_sql(text(GAMES_SQL), c, params={"tournament_id": t["id"]})
            tournaments.append(
                TournamentData(
                    t["id"],
                    t["name"],
                    t["kind"],
                    _json(t["config"]),
                    t["games_expected"],
                    t["command"],
                    games,
                )
            )
        missing = set(tournament_ids or []) - {t.id for t in tournaments}
        if missing:
            raise GridError(f"--tournament: no tournament {sorted(missing)} of sweep {sweep!r}")
    queries = {
        "sweep": SWEEP_SQL,
        "runs": RUNS_SQL,
        "metrics": METRICS_SQL,
        "tournaments": TOURNAMENTS_SQL,
        "games": GAMES_SQL,
        "agents": AGENTS_SQL,
    }
    return ReportData(sweep_row, runs, metrics, tournaments, queries, agents)
