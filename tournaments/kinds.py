"""Tournament kinds: each the one place a kind is described — what it checks, which
agents it covers and how it schedules their games. `run.plan` looks a kind up here; a
new kind is a class below and its entry in `KINDS`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from sqlalchemy.orm import Session

from stackarena.platform.errors import GridError
from stackarena.platform.store import Sweep
from stackarena.tournaments import schedule as sched

if TYPE_CHECKING:
    from stackarena.tournaments.run import TournamentRequest

Files = dict[str, tuple[str, str]]  # agent label → (path under the root, sha256)
REQUIRED = object()  # a Param's default when the command line must give it


@dataclass(frozen=True)
class Param:
    """One option a kind takes beyond the common ones; the CLI makes it `--<name>`.
    `field` is the TournamentRequest field it sets, `parse` turns the text into it."""

    name: str
    type: type
    default: Any
    help: str
    field: str = ""
    parse: Callable[[Any], Any] | None = None


def _settings(values: list[str] | None) -> tuple[str, ...]:
    return tuple(values or ())


def _forces(text: str) -> tuple[float, ...]:
    from stackarena.platform.grid import parse_number_list

    return tuple(parse_number_list(text, "--forces"))


SETTING = Param(
    "setting", list[str], None, "Only these settings (repeatable).", "settings", _settings
)


class Kind:
    """A tournament kind. `players` picks what plays (by default the final agents of the
    chosen settings), `schedule` makes the matches; both see the checked request."""

    name: ClassVar[str]
    help: ClassVar[str]
    params: ClassVar[tuple[Param, ...]] = (
        Param("games", int, 20, "Games per pairing."),
        SETTING,
    )
    trajectories: ClassVar[str] = "1"  # the default of --trajectories
    on_cli: ClassVar[bool] = True  # `platform tournament <name>` exists

    def check(self, request: TournamentRequest, sweep: Sweep) -> None:
        """Refuse parameters or a game this kind does not take (GridError, one line)."""

    def players(
        self,
        request: TournamentRequest,
        session: Session,
        sweep: Sweep,
        agents: list[sched.TrainedAgent],
        files: Files,
    ) -> tuple[Any, Files, list[str]]:
        """What plays, their files, and the identities that name the tournament."""
        chosen = [a for a in agents if not request.settings or a.setting in request.settings]
        return chosen, files, sorted(a.identity for a in chosen)

    def schedule(self, name: str, request: TournamentRequest, players: Any) -> list[sched.Match]:
        raise NotImplementedError


class RoundRobin(Kind):
    name = "round-robin"
    help = "Within each setting, every seed's player 0 against every seed's player 1."

    def schedule(self, name, request, players):
        return sched.cross_seed_round_robin(name, players, request.games, request.settings)


class Heuristic(Kind):
    name = "heuristic"
    help = "Every trained agent of one role against a named scripted opponent."
    params = (
        Param("opponent", str, REQUIRED, "Scripted opponent (random, zero, balancer, …)."),
        Param("games", int, 100, "Games per agent."),
        Param("role", int, 0, "Player index the trained agents play (0 or 1)."),
        SETTING,
    )

    def check(self, request, sweep):
        from stackarena.agents.scripted import scripted_names

        names = scripted_names(sweep.env_id)
        if request.opponent not in names:
            raise GridError(
                f"--opponent: unknown opponent {request.opponent!r} for {sweep.env_id}; "
                f"known: {', '.join(names)}"
            )
        if request.role not in (0, 1):
            raise GridError(f"--role must be 0 or 1, got {request.role}")

    def schedule(self, name, request, players):
        return sched.heuristic_opponent(
            name, players, request.opponent, request.role, request.games
        )


class Disturbance(Kind):
    name = "disturbance"
    help = (
        "Every trained player 0 against i.i.d. uniform random forces in [−F, F]² per step, "
        "for each strength F (the hopper's robustness evaluation)."
    )
    params = (
        Param("forces", str, REQUIRED, "Disturbance strengths in N, comma-separated.",
              parse=_forces),
        Param("trials", int, 100, "Trials per agent and strength.", "games"),
        Param("max_steps", int, 3000, "Steps per trial (the paper: 3000)."),
        SETTING,
    )  # fmt: skip
    trajectories = "none"

    def check(self, request, sweep):
        from stackarena.envs import make, spec

        if spec(sweep.env_id).disturbance is None:
            raise GridError(
                f"{sweep.env_id} has no disturbance force: disturbance tournaments are for "
                "the hopper"
            )
        if not request.forces:
            raise GridError("--forces: give at least one strength, e.g. --forces 0,0.1,10")
        if request.max_steps < 1:
            raise GridError(f"--max-steps must be ≥ 1, got {request.max_steps}")
        env_options = dict(sweep.grid.get("env_options", {}))
        for force in request.forces:  # every game the schedule will make, made once here
            try:
                make(sweep.env_id, **env_options, max_force=force, max_steps=request.max_steps)
            except ValueError as error:
                raise GridError(f"--forces: {error}") from None

    def schedule(self, name, request, players):
        return sched.disturbance(name, players, request.forces, request.games, request.max_steps)


class CrossSetting(Kind):
    name = "cross-setting"
    help = "Every setting's player 0 against every other setting's player 1, seed by seed."
    params = (Param("games", int, 20, "Games per pairing."),)

    def schedule(self, name, request, players):
        return sched.cross_setting_matrix(name, players, request.games)


class AllPairs(Kind):
    name = "all-pairs"
    help = (
        "The full cross-play matrix: every player 0 of every setting and seed against every "
        "player 1 (the report draws it as a heat map)."
    )
    params = (Param("games", int, 20, "Games per pairing."),)

    def schedule(self, name, request, players):
        return sched.all_pairs(name, players, request.games)


class Ladder(Kind):
    name = "ladder"
    help = (
        "Across training time: within each run, player 0 at checkpoint i against player 1 "
        "at checkpoint j, for all i and j (does the curriculum progress or cycle?)."
    )
    params = (
        Param(
            "every", int, 0, "Checkpoints at multiples of this many steps (0: all), and the last."
        ),
        Param("games", int, 10, "Games per pair of checkpoints."),
        SETTING,
    )
    trajectories = "none"

    def check(self, request, sweep):
        if request.every < 0:
            raise GridError(f"--every must be ≥ 0, got {request.every}")

    def players(self, request, session, sweep, agents, files):
        from stackarena.tournaments.run import run_checkpoints

        ladders, files = run_checkpoints(session, sweep, request.every)
        ladders = [r for r in ladders if not request.settings or r[0].setting in request.settings]
        return ladders, files, sorted(a.identity for r in ladders for a in r)

    def schedule(self, name, request, players):
        return sched.ladder(name, players, request.games)


class SelfPlay(Kind):
    name = "self"
    help = "Each run's final pair, player 0 against player 1 (best responses: `exploit`)."
    on_cli = False  # played by `platform exploit`

    def schedule(self, name, request, players):
        return sched.self_play(name, players, request.games)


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
        raise GridError(f"unknown tournament kind {name!r}; known: {', '.join(KINDS)}") from None


__all__ = ["KINDS", "REQUIRED", "Kind", "Param", "kind"]
