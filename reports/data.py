"""What a report reads from the store: plain SQL, kept with each table it feeds."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import pandas as pd
from sqlalchemy import text
from sqlalchemy.engine import Engine

from stackarena.agents.config import baselines
from stackarena.envs import spec
from stackarena.platform.core.errors import ConfigError
from stackarena.platform.core.store import open_store
from stackarena.reports.health import metric_names
from stackarena.reports.parts import json_dict
from stackarena.reports.ratings import ratings
from stackarena.tournaments.kinds import KINDS, SelfPlay

SWEEP_SQL = (
    "SELECT id, name, env_id, grid, command, code_version, created FROM sweeps WHERE name = :sweep"
)
RUNS_SQL = (
    "SELECT id, setting, algo, leader, lam, seed_index, seed, status, steps_done, error, "
    "config FROM runs WHERE sweep_id = :sweep_id ORDER BY id"
)
METRICS_SQL = (
    "SELECT m.run_id, r.setting, r.seed_index, m.step, m.name, m.value FROM metrics m "
    "JOIN runs r ON r.id = m.run_id WHERE r.sweep_id = :sweep_id AND m.name IN "
    "(" + ", ".join(f"'{name}'" for name in metric_names()) + ")"
)
TOURNAMENTS_SQL = (
    "SELECT id, name, kind, config, env_id, games_expected, command FROM tournaments "
    "WHERE sweep_id = :sweep_id ORDER BY id"
)
GAMES_SQL = (
    "SELECT g.id, g.p0, g.p1, g.setting, r0.setting AS p0_setting, r0.seed_index AS p0_seed, "
    "c0.step AS p0_step, r1.setting AS p1_setting, r1.seed_index AS p1_seed, c1.step AS "
    "p1_step, g.game_index, g.score, g.length, g.outcome, g.stats FROM games g "
    "LEFT JOIN checkpoints c0 ON c0.id = g.p0_checkpoint_id LEFT JOIN runs r0 ON r0.id = "
    "c0.run_id LEFT JOIN checkpoints c1 ON c1.id = g.p1_checkpoint_id LEFT JOIN runs r1 ON "
    "r1.id = c1.run_id WHERE g.tournament_id = :tournament_id ORDER BY g.id"
)


@dataclass
class TournamentData:
    id: int
    name: str
    kind: str
    config: dict  # the kind's parameters as stored (`Kind.record`)
    games_expected: int
    command: str
    games: pd.DataFrame  # GAMES_SQL's rows, `stats` as dicts
    query: str = GAMES_SQL


@dataclass
class ReportData:
    sweep: dict
    runs: pd.DataFrame
    metrics: pd.DataFrame
    tournaments: list[TournamentData] = field(default_factory=list)
    queries: dict[str, str] = field(default_factory=dict)
    baseline: str = "maddpg"  # the setting every other is compared with first
    extra_provenance: list[str] = field(default_factory=list)
    rated: pd.DataFrame | None = None  # games that rate agents: first, second, score
    pools: dict[str, str] = field(default_factory=dict)  # agent → rating pool
    rated_agents: pd.DataFrame | None = None  # agent → setting, seed_index, role, step
    exploit: dict[int, pd.DataFrame] = field(default_factory=dict)  # role → exploitability
    paired_seeds: bool = False  # every sweep's seed index i has one seed in all settings


def baseline_of(settings: set[str], prefix: str = "") -> str:
    for name in baselines():
        if prefix + name in settings:
            return prefix + name
    return prefix + baselines()[0]


def _json(value):
    return json.loads(value) if isinstance(value, str) else value


def load(engine: Engine, sweep: str, tournament_ids: list[int] | None = None) -> ReportData:
    with engine.connect() as c:
        row = c.execute(text(SWEEP_SQL), {"sweep": sweep}).mappings().first()
        if row is None:
            raise ConfigError(f"no sweep named {sweep!r}")
        sweep_row = {**row, "grid": _json(row["grid"])}
        params = {"sweep_id": sweep_row["id"]}
        runs = pd.read_sql(text(RUNS_SQL), c, params=params)
        runs["config"] = runs["config"].map(_json)
        metrics = pd.read_sql(text(METRICS_SQL), c, params=params)
        tournaments = []
        for t in c.execute(text(TOURNAMENTS_SQL), params).mappings():
            if tournament_ids and t["id"] not in tournament_ids:
                continue
            games = pd.read_sql(text(GAMES_SQL), c, params={"tournament_id": t["id"]})
            games["stats"] = games["stats"].map(json_dict)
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
            raise ConfigError(f"--tournament: no tournament {sorted(missing)} of sweep {sweep!r}")
    queries = {
        "sweep": SWEEP_SQL,
        "runs": RUNS_SQL,
        "metrics": METRICS_SQL,
        "tournaments": TOURNAMENTS_SQL,
        "games": GAMES_SQL,
    }
    data = ReportData(sweep_row, runs, metrics, tournaments, queries)
    data.paired_seeds = sweep_row["grid"].get("seed_scheme") == "paired"
    data.rated, data.pools, data.rated_agents = rated_games(engine, sweep)
    for role in (0, 1):
        frame = exploitability(engine, sweep, role)
        if not frame.empty:
            data.exploit[role] = frame
    queries["ratings"] = SWEEP_GAMES_SQL
    return data


def load_many(
    engine: Engine, sweeps: list[str], tournament_ids: list[int] | None = None
) -> ReportData:
    """One sweep's data, or several sweeps' of one game merged, each setting renamed
    `<sweep>:<setting>` so that an ablation's settings stay apart."""
    if len(sweeps) == 1:
        data = load(engine, sweeps[0], tournament_ids)
        data.baseline = baseline_of(set(data.runs["setting"]))
        return data
    parts = _load_parts(engine, sweeps, tournament_ids)
    for p in parts:
        _prefix_settings(p)
    first = parts[0]
    rated, pools, rated_agents = _merged_ratings(parts)
    return ReportData(
        sweep=first.sweep,
        runs=pd.concat([p.runs for p in parts], ignore_index=True),
        metrics=pd.concat([p.metrics for p in parts], ignore_index=True),
        tournaments=_pooled_tournaments(parts, tournament_ids),
        queries=first.queries,
        baseline=baseline_of(set(first.runs["setting"]), first.sweep["name"] + ":"),
        extra_provenance=[
            f"Also sweep {p.sweep['name']}: {p.sweep['command'] or '-'}" for p in parts[1:]
        ],
        paired_seeds=all(p.paired_seeds for p in parts),
        rated=rated,
        pools=pools,
        rated_agents=rated_agents,
        exploit=_merged_exploit(parts),
    )


def _load_parts(
    engine: Engine, sweeps: list[str], tournament_ids: list[int] | None
) -> list[ReportData]:
    """Each named sweep's data, checked to be of one game and to hold the tournaments
    asked for (ConfigError, one line)."""
    if len(set(sweeps)) != len(sweeps):
        raise ConfigError(f"a sweep is named twice in {', '.join(sweeps)}")
    parts = []
    for name in sweeps:
        try:
            parts.append(load(engine, name, None))
        except ConfigError:
            raise ConfigError(f"no sweep named {name!r}") from None
    games = {p.sweep["env_id"] for p in parts}
    if len(games) > 1:
        raise ConfigError(
            f"sweeps of different games cannot share a report: {', '.join(sorted(games))}"
        )
    known = {t.id for p in parts for t in p.tournaments}
    missing = set(tournament_ids or []) - known
    if missing:
        raise ConfigError(f"--tournament: no tournament {sorted(missing)} of these sweeps")
    return parts


def _prefix_settings(part: ReportData) -> None:
    """Name every setting of one sweep's data `<sweep>:<setting>`, in place."""
    prefix = part.sweep["name"] + ":"
    part.runs["setting"] = prefix + part.runs["setting"]
    part.metrics["setting"] = prefix + part.metrics["setting"]
    for t in part.tournaments:
        for column in ("setting", "p0_setting", "p1_setting"):
            t.games[column] = prefix + t.games[column]
    for role, frame in part.exploit.items():
        part.exploit[role] = frame.assign(setting=prefix + frame["setting"])


def _pooled_tournaments(
    parts: list[ReportData], tournament_ids: list[int] | None
) -> list[TournamentData]:
    """Tournaments of the same kind and parameters in several sweeps, one each with
    their games pooled, so that the sweeps' settings are compared with each other."""
    pooled: dict[str, TournamentData] = {}
    for t in (t for p in parts for t in p.tournaments):
        if tournament_ids and t.id not in tournament_ids:
            continue
        key = json.dumps({k: v for k, v in t.config.items() if k != "sweep"}, sort_keys=True)
        if key not in pooled:
            pooled[key] = t
            continue
        into = pooled[key]
        into.name += f" + {t.name}"
        into.command += f" ; {t.command}"
        into.games_expected += t.games_expected
        into.games = pd.concat([into.games, t.games], ignore_index=True)
    return list(pooled.values())


def _merged_exploit(parts: list[ReportData]) -> dict[int, pd.DataFrame]:
    """Each role's exploitability rows of every sweep (settings already prefixed)."""
    exploit: dict[int, pd.DataFrame] = {}
    for role in (0, 1):
        frames = [p.exploit[role] for p in parts if role in p.exploit]
        if frames:
            exploit[role] = pd.concat(frames, ignore_index=True)
    return exploit


def _merged_ratings(
    parts: list[ReportData],
) -> tuple[pd.DataFrame | None, dict[str, str], pd.DataFrame | None]:
    """The sweeps' rated games as one pool of games: each trained agent named with its
    sweep (`<sweep>:<setting> #…`); a scripted opponent is one agent in every sweep."""
    games, agents, pools = [], [], {}
    for p in parts:
        if p.rated is None or p.rated_agents is None:
            continue
        prefix = p.sweep["name"] + ":"
        trained = set(p.rated_agents.loc[p.rated_agents["setting"].notna(), "agent"])
        rename = {a: prefix + a for a in trained}
        games.append(p.rated.replace({"first": rename, "second": rename}))
        frame = p.rated_agents.assign(agent=p.rated_agents["agent"].replace(rename))
        frame["setting"] = [None if pd.isna(x) else prefix + str(x) for x in frame["setting"]]
        agents.append(frame)
        pools.update({rename.get(a, a): pool for a, pool in p.pools.items()})
    if not games:
        return None, {}, None
    merged = pd.concat(agents, ignore_index=True).drop_duplicates("agent")
    return pd.concat(games, ignore_index=True), pools, merged


CHECKPOINTS_SQL = (
    "SELECT c.id, c.step, r.setting, r.seed_index, r.key FROM checkpoints c "
    "JOIN runs r ON r.id = c.run_id WHERE r.sweep_id = :sweep_id"
)
SWEEP_GAMES_SQL = (
    "SELECT g.p0, g.p1, g.score, t.kind, t.id AS tournament FROM games g JOIN tournaments t "
    "ON t.id = g.tournament_id WHERE t.sweep_id = :sweep_id AND t.kind NOT IN "
    f"({', '.join(repr(name) for name, k in KINDS.items() if not k.rated)})"
)


def _sweep_id(c, sweep: str) -> tuple[int, str]:
    row = c.execute(text("SELECT id, env_id FROM sweeps WHERE name = :n"), {"n": sweep}).first()
    if row is None:
        raise ConfigError(f"no sweep named {sweep!r}")
    return int(row[0]), str(row[1])


def agent_names(c, sweep_id: int) -> dict[str, tuple[str, int, int]]:
    """{checkpoint label: (setting, seed index, step)}."""
    return {
        f"checkpoint:{cid}": (setting, seed, step)
        for cid, step, setting, seed, _ in c.execute(text(CHECKPOINTS_SQL), {"sweep_id": sweep_id})
    }


def rated_games(engine: Engine, sweep: str) -> tuple[pd.DataFrame, dict[str, str], pd.DataFrame]:
    """Every game of the sweep's tournaments that rates agents (`Kind.rated`: not
    disturbance trials, whose opponent is a force, nor best responses), as `first`
    (player 0's agent), `second`, `score`; each agent's pool (its role where roles
    differ); and who each agent is (setting, seed_index, role, step, and whether it is
    its run's final agent; none if scripted)."""
    with engine.connect() as c:
        sweep_id, env_id = _sweep_id(c, sweep)
        names = agent_names(c, sweep_id)
        games = pd.read_sql(text(SWEEP_GAMES_SQL), c, params={"sweep_id": sweep_id})
    who: dict[str, dict[str, object]] = {}

    def name(label: str, role: int) -> str:
        if label in names:
            setting, seed, step = names[label]
            agent = f"{setting} #{seed} p{role} @{step}"
            who[agent] = {"setting": setting, "seed": seed, "role": role, "step": step}
        else:
            agent = f"{label.removeprefix('scripted:')} p{role}"
            who[agent] = {"setting": None, "seed": None, "role": role, "step": None}
        return agent

    first = [name(p, 0) for p in games["p0"]]
    second = [name(p, 1) for p in games["p1"]]
    frame = pd.DataFrame({"first": first, "second": second, "score": games["score"]})
    symmetric = spec(env_id).symmetric_roles
    pools = {a: ("" if symmetric else f"role {w['role']}") for a, w in who.items()}
    agents = pd.DataFrame(
        [{"agent": a, **w} for a, w in who.items()],
        columns=["agent", "setting", "seed", "role", "step"],
    )
    # a run's final agent: its last checkpoint among those rated (the others are a
    # ladder's earlier checkpoints)
    last = agents.groupby(["setting", "seed", "role"])["step"].transform("max")
    agents["final"] = agents["setting"].notna() & (agents["step"] == last)
    return frame, pools, agents


def sweep_ratings(url: str, sweep: str, resamples: int = 200) -> pd.DataFrame:
    """Bradley–Terry ratings of every agent in the sweep's stored games."""
    engine = open_store(url, create=False)
    try:
        games, pools, agents = rated_games(engine, sweep)
    finally:
        engine.dispose()
    if games.empty:
        raise ConfigError(f"sweep {sweep!r} has no rated games yet (play a tournament first)")
    return with_agents(ratings(games, pools, resamples=resamples), agents)


def with_agents(table: pd.DataFrame, agents: pd.DataFrame) -> pd.DataFrame:
    """A ratings table with each agent's setting, seed, role and step (as text; None for
    a scripted player's setting, seed and step)."""
    out = table.merge(agents, on="agent", how="left")
    for column in ("seed", "role", "step"):
        out[column] = out[column].map(lambda v: None if pd.isna(v) else str(int(v)))
    out["setting"] = out["setting"].where(out["setting"].notna(), None)
    return out


EXPLOIT_COLUMNS = ["setting", "seed_index", "exploitability", "games", "partner", "undertrained"]


def exploitability(engine: Engine, sweep: str, role: int) -> pd.DataFrame:
    """Per agent of `sweep` in `role`: its best response's mean score against it, and
    its co-trained partner's (the other role of its own final pair, from the sweep's
    `self` games, where played; NaN otherwise). A best response that does not beat the
    partner is `undertrained`: its score bounds the agent's exploitability from below."""
    sign = 1.0 if role == 1 else -1.0  # the best response plays role 1 − role
    with engine.connect() as c:
        exploit_id = _best_responses(c, sweep, role)
        if exploit_id is None:
            return pd.DataFrame(columns=EXPLOIT_COLUMNS)
        out = _self_scores(c, exploit_id, sign, "exploitability")
        partner = _self_scores(c, _sweep_id(c, sweep)[0], sign, "partner")
    out = out.merge(partner[["setting", "seed_index", "partner"]], how="left")
    out["undertrained"] = out["exploitability"] <= out["partner"]
    return out[EXPLOIT_COLUMNS]


def _best_responses(c, sweep: str, role: int) -> int | None:
    """The id of the best-response sweep against `sweep`'s role-`role` agents with the
    largest budget (steps; the newest among equals), or None."""
    found = [
        (grid.get("steps", 0), sweep_id)
        for sweep_id, raw in c.execute(text("SELECT id, grid FROM sweeps"))
        if (grid := _json(raw)).get("exploit_of") == sweep and grid.get("role") == role
    ]
    return max(found)[1] if found else None


def _self_scores(c, sweep_id: int, sign: float, column: str) -> pd.DataFrame:
    """Per pair of a sweep, the mean score of role 1 − role in its `self` games."""
    names = agent_names(c, sweep_id)
    games = pd.read_sql(
        text(
            "SELECT g.p0, g.score FROM games g JOIN tournaments t ON t.id = "
            f"g.tournament_id WHERE t.sweep_id = :s AND t.kind = '{SelfPlay.name}'"
        ),
        c,
        params={"s": sweep_id},
    )
    games = games[games["p0"].isin(names)].copy()
    if games.empty:
        return pd.DataFrame(columns=["setting", "seed_index", column, "games"])
    games["score"] = sign * games["score"]
    games["setting"] = games["p0"].map(lambda p: names[p][0])
    games["seed_index"] = games["p0"].map(lambda p: names[p][1])
    out = games.groupby(["setting", "seed_index"], as_index=False)["score"].agg(["mean", "count"])
    return out.rename(columns={"mean": column, "count": "games"})
