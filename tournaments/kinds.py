"""Tournament kinds: each the one place a kind is described — its parameters, what it
checks, which agents it covers, how it schedules their games, and what the report makes
of them. `run.plan`, the CLI (`platform tournament <kind>`), study files and reports look
a kind up here; a new kind is a class below and its entry in `KINDS`.

A kind's parameters are a frozen dataclass (`Params` and its subclasses): each field is
an option of the command line and a key of a study file (`option` gives its flag, help
and parser), and the tournament's stored record is made from them.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from sqlalchemy.orm import Session

from stackarena.agents.scripted import scripted_names
from stackarena.envs import make, spec
from stackarena.platform.core.errors import ConfigError
from stackarena.platform.core.store import Sweep
from stackarena.platform.core.values import parse_number_list
from stackarena.tournaments import schedule as sched
from stackarena.tournaments.entrants import run_checkpoints
from stackarena.tournaments.schedule import agent_name

if TYPE_CHECKING:
    import pandas as pd

    from stackarena.tournaments.view import ReportView

Files = dict[str, tuple[str, str]]  # agent label → (path under the root, sha256)
REQUIRED: Any = dataclasses.MISSING  # an option the command line must give


@dataclass(frozen=True)
class Option:
    """One parameter as the command line and study files see it."""

    name: str  # `--<name>` (dashes for underscores) and the study file's key
    field: str  # the Params field it sets
    type: Any  # what the command line reads
    default: Any  # REQUIRED when it must be given
    help: str
    parse: Callable[[Any], Any] | None = None  # command-line text → the field's value


def option(
    default: Any = REQUIRED,
    help: str = "",
    *,
    name: str = "",
    cli_type: Any = None,
    parse: Callable[[Any], Any] | None = None,
) -> Any:
    """A Params field that is also a command-line option (named as the field unless
    `name` says otherwise; read as the field's type unless `cli_type` does)."""
    meta = {"name": name, "help": help, "cli_type": cli_type, "parse": parse}
    if default is REQUIRED:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _settings(values: list[str] | None) -> tuple[str, ...]:
    return tuple(values or ())


def _forces(text: str | list[float]) -> tuple[float, ...]:
    if isinstance(text, list | tuple):
        return tuple(float(x) for x in text)
    return tuple(parse_number_list(text, "--forces"))


@dataclass(frozen=True, kw_only=True)
class Params:
    """What every kind takes."""

    games: int = option(20, "Games per pairing.")
    settings: tuple[str, ...] = option(
        (), "Only these settings (repeatable).", name="setting", cli_type=list[str] | None,
        parse=_settings,
    )  # fmt: skip


class Kind:
    """A tournament kind. `players` picks what plays (by default the final agents of the
    chosen settings), `schedule` makes the matches; both see the checked parameters. The
    report hooks (`title` … `report`) say what the report makes of the games."""

    name: ClassVar[str]
    help: ClassVar[str]
    parameters: ClassVar[type[Params]] = Params
    trajectories: ClassVar[str] = "1"  # the default of --trajectories
    on_cli: ClassVar[bool] = True  # `platform tournament <name>` exists
    rated: ClassVar[bool] = True  # its games rate agents (Bradley–Terry); not against a force
    headline: ClassVar[bool] = True  # it compares the settings' final agents: the headline
    per_seed: ClassVar[bool] = True  # a per-seed test applies (an agent's mean score)

    # Parameters -------------------------------------------------------------------------
    def options(self) -> list[Option]:
        types = typing.get_type_hints(self.parameters)  # the fields' types, not their text
        out = []
        for f in dataclasses.fields(self.parameters):
            meta = f.metadata
            default = f.default if f.default is not dataclasses.MISSING else REQUIRED
            out.append(
                Option(meta.get("name") or f.name, f.name, meta.get("cli_type") or types[f.name],
                       default, meta.get("help", ""), meta.get("parse"))
            )  # fmt: skip
        return out

    def make_params(self, **values: Any) -> Params:
        """The kind's parameters from field values; one line naming what is wrong."""
        known = {f.name for f in dataclasses.fields(self.parameters)}
        unknown = sorted(set(values) - known)
        if unknown:
            takes = ", ".join(sorted(known))
            raise ConfigError(f"{self.name} takes no {unknown[0]!r} (it takes {takes})")
        missing = [
            o.name for o in self.options() if o.default is REQUIRED and o.field not in values
        ]
        if missing:
            raise ConfigError(f"{self.name} needs --{missing[0].replace('_', '-')}")
        return self.parameters(**values)

    def record(self, params: Params) -> dict[str, Any]:
        """The parameters as stored with the tournament (and hashed into its name)."""
        return {
            k: sorted(v) if k == "settings" else list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(params).items()
        }

    def params_of(self, record: dict[str, Any]) -> Params:
        """A stored tournament's parameters, from its record."""
        fields = {f.name: f for f in dataclasses.fields(self.parameters)}
        values: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in record.items() if k in fields
        }
        return self.parameters(**values)

    def check(self, params: Any, sweep: Sweep) -> None:
        """Refuse parameters or a game this kind does not take (ConfigError, one line)."""

    # Schedule ---------------------------------------------------------------------------
    def players(
        self,
        params: Any,
        session: Session,
        sweep: Sweep,
        agents: list[sched.TrainedAgent],
        files: Files,
    ) -> tuple[Any, Files, list[str]]:
        """What plays, their files, and the identities that name the tournament."""
        chosen = [a for a in agents if not params.settings or a.setting in params.settings]
        return chosen, files, sorted(a.identity for a in chosen)

    def schedule(self, name: str, params: Any, players: Any) -> list[sched.Match]:
        raise NotImplementedError

    # Report -----------------------------------------------------------------------------
    def title(self, params: Any) -> str:
        return self.name

    def trained_role(self, params: Any) -> int:
        """The player whose scores the report shows (the other is the opponent)."""
        return 0

    def groups(
        self, games: pd.DataFrame, params: Any, env_id: str
    ) -> tuple[pd.Series, dict[str, float]]:
        """Each game's group (the settings the report compares), and, where groups are
        compared only at the same level (a disturbance strength), each group's level;
        `env_id` is the game the tournament was played on."""
        trained = f"p{self.trained_role(params)}_setting"
        return games[trained].fillna(games["setting"]), {}

    def layout(self, view: ReportView) -> None:
        """Tables shown before the report's own (a paper's layout of the scores)."""

    def report(self, view: ReportView) -> None:
        """Notes, tables and figures after the report's own tests."""


class RoundRobin(Kind):
    name = "round-robin"
    help = "Within each setting, every seed's player 0 against every seed's player 1."

    def schedule(self, name, params, players):
        return sched.cross_seed_round_robin(name, players, params.games, params.settings)


@dataclass(frozen=True, kw_only=True)
class HeuristicParams(Params):
    opponent: str = option(help="Scripted opponent (random, zero, balancer, …).")
    games: int = option(100, "Games per agent.")
    role: int = option(0, "Player index the trained agents play (0 or 1).")


class Heuristic(Kind):
    name = "heuristic"
    help = "Every trained agent of one role against a named scripted opponent."
    parameters = HeuristicParams

    def check(self, params, sweep):
        names = scripted_names(sweep.env_id)
        if params.opponent not in names:
            raise ConfigError(
                f"--opponent: unknown opponent {params.opponent!r} for {sweep.env_id}; "
                f"known: {', '.join(names)}"
            )
        if params.role not in (0, 1):
            raise ConfigError(f"--role must be 0 or 1, got {params.role}")

    def schedule(self, name, params, players):
        return sched.heuristic_opponent(name, players, params.opponent, params.role, params.games)

    def title(self, params):
        return f"{self.name} against {params.opponent}"

    def trained_role(self, params):
        return int(params.role)

    def report(self, view):
        """Where the game reports statistics of a game (its EnvSpec's `episode_stats`;
        fencing: attacks), each agent's score against each of them."""
        game = spec(view.env_id)
        games, agent = view.games, view.trained
        for stat in game.episode_stats:
            values = games["stats"].map(lambda s, stat=stat: s.get(stat))
            if not values.notna().all():
                continue
            label = game.stat_labels.get(stat, f"{stat} per game")
            per_agent = (
                games.assign(**{stat: values.astype(float)}, agent=games[agent])
                .groupby(["setting", "agent"], as_index=False)[["score", stat]]
                .mean()
            )
            seeds = games.drop_duplicates(agent).set_index(agent)[f"{agent}_seed"]
            per_agent["seed_index"] = per_agent["agent"].map(seeds).fillna(-1).astype(int)
            top = per_agent.nlargest(5, "score")[["setting", "seed_index", "score", stat]]
            view.table(f"The five best agents: average score and {stat} per game", top)
            view.score_against(
                f"Score against {label.split(':')[0]}, tournament {view.id}",
                per_agent, stat, label, f"{view.title}: each agent's average over its games",
            )  # fmt: skip


def _strength(games: pd.DataFrame, env_id: str) -> pd.Series:
    """Each disturbance trial's strength F, from the game arguments stored with it (the
    argument its EnvSpec names as its `disturbance`)."""
    option = spec(env_id).disturbance or ""
    return games["stats"].map(lambda s: float(s.get(option, 0.0)))


@dataclass(frozen=True)
class Disturbed:
    """What plays a disturbance tournament: the trained agents, and the game argument
    that sets the force's strength."""

    agents: list[sched.TrainedAgent]
    option: str


@dataclass(frozen=True, kw_only=True)
class DisturbanceParams(Params):
    forces: tuple[float, ...] = option(
        help="Disturbance strengths in N, comma-separated.", cli_type=str, parse=_forces
    )
    games: int = option(100, "Trials per agent and strength.", name="trials")
    max_steps: int = option(3000, "Steps per trial (the paper: 3000).")


class Disturbance(Kind):
    name = "disturbance"
    help = (
        "Every trained player 0 against i.i.d. uniform random forces in [−F, F]² per step, "
        "for each strength F (the hopper's robustness evaluation)."
    )
    parameters = DisturbanceParams
    trajectories = "none"
    rated = False  # the opponent is a force, not an agent

    def check(self, params, sweep):
        if spec(sweep.env_id).disturbance is None:
            raise ConfigError(
                f"{sweep.env_id} has no disturbance force: disturbance tournaments are for "
                "the hopper"
            )
        if not params.forces:
            raise ConfigError("--forces: give at least one strength, e.g. --forces 0,0.1,10")
        if params.max_steps < 1:
            raise ConfigError(f"--max-steps must be ≥ 1, got {params.max_steps}")
        env_options = dict(sweep.grid.get("env_options", {}))
        option = spec(sweep.env_id).disturbance or ""
        for force in params.forces:  # every game the schedule will make, made once here
            try:
                make(sweep.env_id, **{**env_options, option: force}, max_steps=params.max_steps)
            except ValueError as error:
                raise ConfigError(f"--forces: {error}") from None

    def players(self, params, session, sweep, agents, files):
        chosen, files, identities = super().players(params, session, sweep, agents, files)
        return Disturbed(chosen, spec(sweep.env_id).disturbance or ""), files, identities

    def schedule(self, name, params, players):
        return sched.disturbance(
            name, players.agents, players.option, params.forces, params.games, params.max_steps
        )

    def groups(self, games, params, env_id):
        """One group per setting and strength, compared at the same strength only."""
        setting, _ = super().groups(games, params, env_id)
        force = _strength(games, env_id)
        group = setting + force.map(lambda f: f" @ {f:g} N")
        return group, dict(zip(group, force, strict=True))

    def layout(self, view):
        """Rows: settings; columns: strengths; cells: mean ± std (the paper's table)."""
        import numpy as np
        import pandas as pd

        games = view.games
        frame = pd.DataFrame(
            {
                "setting": games["p0_setting"].fillna(""),
                "force": _strength(games, view.env_id),
                "score": games["score"],
            }
        )
        cells = frame.groupby(["setting", "force"])["score"].agg(["mean", "std"]).reset_index()
        cells["cell"] = [
            f"{m:.1f} ± {'–' if np.isnan(s) else f'{s:.1f}'}"
            for m, s in zip(cells["mean"], cells["std"], strict=True)
        ]
        table = cells.pivot(index="setting", columns="force", values="cell")
        table.columns = [f"{f:g} N" for f in table.columns]
        view.table("Score per strength, mean ± std (the paper's layout)", table.reset_index())


def _pairings(games: pd.DataFrame) -> pd.Series:
    """A game's group: its setting, or `a vs b` when two settings meet."""
    p0, p1 = games["p0_setting"], games["p1_setting"]
    return p0.where(p0 == p1, p0 + " vs " + p1).fillna(games["setting"])


class CrossSetting(Kind):
    name = "cross-setting"
    help = "Every setting's player 0 against every other setting's player 1, seed by seed."
    per_seed = False  # each agent meets one opponent per setting: its mean is one game's

    def check(self, params, sweep):
        if len(params.settings) == 1:
            raise ConfigError(
                f"--setting: cross-setting plays settings against each other; give two or "
                f"more, or none for all (got only {params.settings[0]!r})"
            )

    def schedule(self, name, params, players):
        return sched.cross_setting_matrix(name, players, params.games)

    def groups(self, games, params, env_id):
        return _pairings(games), {}


class AllPairs(Kind):
    name = "all-pairs"
    help = (
        "The full cross-play matrix: every player 0 of every setting and seed against every "
        "player 1 (the report draws it as a heat map)."
    )

    def schedule(self, name, params, players):
        return sched.all_pairs(name, players, params.games)

    def groups(self, games, params, env_id):
        return _pairings(games), {}

    def report(self, view):
        """The cross-play matrix: player 0's mean score for every pair of agents."""
        g = view.games
        g = g.assign(
            row=[agent_name(*x) for x in zip(g["p0_setting"], g["p0_seed"], g["p0"], strict=True)],
            col=[agent_name(*x) for x in zip(g["p1_setting"], g["p1_seed"], g["p1"], strict=True)],
        )
        table = g.pivot_table(index="row", columns="col", values="score", aggfunc="mean")
        view.matrix(
            f"Cross-play matrix, tournament {view.id}",
            table,
            f"Tournament {view.id}, all pairs: player 0's mean score",
            "player 1 (setting #seed)",
            "player 0 (setting #seed)",
            "player 0's mean score per game",
        )


@dataclass(frozen=True, kw_only=True)
class LadderParams(Params):
    every: int = option(0, "Checkpoints at multiples of this many steps (0: all), and the last.")
    games: int = option(10, "Games per pair of checkpoints.")


class Ladder(Kind):
    name = "ladder"
    help = (
        "Across training time: within each run, player 0 at checkpoint i against player 1 "
        "at checkpoint j, for all i and j (does the curriculum progress or cycle?)."
    )
    parameters = LadderParams
    trajectories = "none"
    headline = False  # it spans training time, not the settings' final agents

    def check(self, params, sweep):
        if params.every < 0:
            raise ConfigError(f"--every must be ≥ 0, got {params.every}")

    def players(self, params, session, sweep, agents, files):
        ladders, files = run_checkpoints(session, sweep, params.every)
        ladders = [r for r in ladders if not params.settings or r[0].setting in params.settings]
        return ladders, files, sorted(a.identity for r in ladders for a in r)

    def schedule(self, name, params, players):
        return sched.ladder(name, players, params.games)

    def report(self, view):
        """Per setting: the mean i × j matrix over its runs, and whether later checkpoints
        of player 0 beat earlier ones of player 1 (Spearman ρ of score against i − j)."""
        from scipy import stats

        g = view.games.dropna(subset=["p0_step", "p1_step"])
        g = g.assign(i=g["p0_step"].astype(int), j=g["p1_step"].astype(int))
        for setting, part in g.groupby("setting"):
            cells = part.groupby(["i", "j"], as_index=False)["score"].mean()
            table = cells.pivot(index="i", columns="j", values="score")
            view.matrix(
                f"Ladder matrix, tournament {view.id}",
                table,
                f"Tournament {view.id}, ladder of {setting}\n(mean over its runs)",
                "player 1's checkpoint (env steps)",
                "player 0's checkpoint (env steps)",
                "player 0's mean score per game",
            )
            gap = cells["i"] - cells["j"]
            if gap.nunique() < 3:
                view.note(f"Ladder, {setting}: too few checkpoints to judge progress.")
                continue
            rho, p = stats.spearmanr(gap, cells["score"])
            if p < 0.05 and rho > 0:
                verdict = "later checkpoints of player 0 beat earlier ones of player 1: progress"
            elif p < 0.05 and rho < 0:
                verdict = "earlier checkpoints of player 0 do better against later ones: regress"
            else:
                verdict = "no trend with training time (the curriculum cycles or stalls)"
            view.note(
                f"Ladder, {setting}: Spearman ρ = {rho:.2f} (p = {view.num(float(p))}) between "
                f"player 0's score and its lead in training steps (i − j): {verdict}."
            )


class SelfPlay(Kind):
    name = "self"
    help = "Each run's final pair, player 0 against player 1 (best responses: `exploit`)."
    on_cli = False  # played by `platform exploit`
    rated = False  # a best response against the agent it was trained on
    headline = False

    def schedule(self, name, params, players):
        return sched.self_play(name, players, params.games)


KINDS: dict[str, Kind] = {
    k.name: k
    for k in (
        RoundRobin(),
        Heuristic(),
        Disturbance(),
        CrossSetting(),
        AllPairs(),
        Ladder(),
        SelfPlay(),
    )
}


def kind(name: str) -> Kind:
    try:
        return KINDS[name]
    except KeyError:
        raise ConfigError(f"unknown tournament kind {name!r}; known: {', '.join(KINDS)}") from None


__all__ = ["KINDS", "REQUIRED", "Kind", "Option", "Params", "kind", "option"]
