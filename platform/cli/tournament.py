"""`platform tournament ...` and `platform replay`."""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from stackarena.platform.cli.common import LOOK, START, UsageError, aligned, out_file
from stackarena.platform.cli.sweep import (
    DbOption,
    GpusOption,
    RootOption,
    TaskResourceOption,
)
from stackarena.platform.core.errors import ArtifactError, ConfigError
from stackarena.platform.core.launch import existing_store, placement_from
from stackarena.platform.core.progress import CountProgress
from stackarena.platform.core.ray_session import RayStartError
from stackarena.platform.core.store import StoreError, confined
from stackarena.platform.core.values import check_name
from stackarena.tournaments.kinds import KINDS, REQUIRED, Params
from stackarena.tournaments.replay import replay as replay_game

tournament_app = typer.Typer(
    help="Play tournaments of a sweep's agents into the store.", no_args_is_help=True
)

Workers = Annotated[int, typer.Option(help="Chunks played at once (Ray workers).")]
Address = Annotated[str | None, typer.Option(help="Address of a running Ray cluster.")]
Trajectories = Annotated[
    str,
    typer.Option(help="Trajectories to keep: all, none, or N (the first N games of each pairing)."),
]
Settings = Annotated[
    list[str] | None, typer.Option("--setting", help="Only these settings (repeatable).")
]
Device = Annotated[str, typer.Option(help="Torch device of the actors: cpu or cuda.")]
NoRay = Annotated[
    bool, typer.Option("--no-ray", help="Play in this process, one chunk after another (no Ray).")
]


def register(app: typer.Typer) -> None:
    _register_kinds()
    app.add_typer(tournament_app, name="tournament", rich_help_panel=START)
    app.command("games", rich_help_panel=LOOK)(list_games)
    app.command("replay", rich_help_panel=LOOK)(replay)


def _run(kind: str, sweep: str, root: Path, db: str | None, no_ray: bool, **options) -> None:
    # (loads PyTorch, Ray: imported here so that --help does without)
    from stackarena.tournaments.run import run_tournament, summary, tournament_request

    try:
        check_name(sweep, "SWEEP")  # (a name read back from a store passes the same check)
        device = options.pop("device", "cpu")
        placement = placement_from(
            options.pop("gpus_per_task", None), options.pop("task_resource", None), device
        )
        request = tournament_request(
            sweep, kind, root, db, device=device, no_ray=no_ray, placement=placement,
            command=shlex.join(["platform", *sys.argv[1:]]), **options,
        )  # fmt: skip
        outcome = run_tournament(request, CountProgress(), use_ray=not no_ray)
    except (ConfigError, StoreError, RayStartError) as error:
        raise UsageError(str(error)) from None
    for line, to_stderr in summary(outcome, sweep):
        typer.echo(line, err=to_stderr)
    if outcome.problems:
        raise typer.Exit(1)


def kind_command(k: Any) -> Any:
    """`platform tournament <kind>`, made from the kind's registry entry: its parameters
    (`Kind.parameters`: required ones, its own, then games and settings), then the
    options every kind takes."""
    from inspect import Parameter, Signature

    arg = Parameter.POSITIONAL_OR_KEYWORD
    params = [
        Parameter(
            "sweep", arg, annotation=Annotated[str, typer.Argument(help="Sweep whose agents play.")]
        )
    ]
    common_fields = [f.name for f in dataclasses.fields(Params)]  # games, settings: last
    options = sorted(
        k.options(),
        key=lambda o: (
            o.default is not REQUIRED,
            common_fields.index(o.field) if o.field in common_fields else -1,
        ),
    )
    for o in options:
        annotation = Annotated[o.type, typer.Option(help=o.help)]  # type: ignore[name-defined]
        default = Parameter.empty if o.default is REQUIRED else o.default
        if isinstance(default, tuple):  # a repeatable option: None when not given
            default = None
        params.append(Parameter(o.name, arg, default=default, annotation=annotation))
    common = [
        ("trajectories", Trajectories, k.trajectories),
        ("workers", Workers, 2),
        ("address", Address, None),
        ("no_ray", NoRay, False),
        ("device", Device, "cpu"),
        ("gpus_per_task", GpusOption, None),
        ("task_resource", TaskResourceOption, None),
        ("root", RootOption, Path("arena")),
        ("db", DbOption, None),
    ]
    params += [Parameter(n, arg, default=d, annotation=a) for n, a, d in common]

    def command(**values: Any) -> None:
        sweep, root, db = values.pop("sweep"), values.pop("root"), values.pop("db")
        no_ray = values.pop("no_ray")
        chosen: dict[str, Any] = {}
        try:
            for o in options:
                value = values.pop(o.name)
                chosen[o.field] = o.parse(value) if o.parse else value
            kind_params = k.make_params(**chosen)
        except ConfigError as error:
            raise UsageError(str(error)) from None
        _run(k.name, sweep, root, db, no_ray, params=kind_params, **values)

    command.__signature__ = Signature(params)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in params}
    command.__doc__ = k.help
    command.__name__ = k.name.replace("-", "_")
    return command


def _register_kinds() -> None:
    for k in KINDS.values():
        if k.on_cli:
            tournament_app.command(k.name)(kind_command(k))


@tournament_app.command("list")
def list_tournaments(
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
    root: RootOption = Path("arena"),
    db: DbOption = None,
) -> None:
    """Tournaments with their kind, settings, games expected and stored, space used."""
    # (loads PyTorch, Ray: imported here so that --help does without)
    from stackarena.tournaments.run import tournament_table

    try:
        rows = tournament_table(existing_store(root, db))
    except (ConfigError, StoreError) as error:
        raise UsageError(str(error)) from None
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    if not rows:
        typer.echo("no tournaments yet (platform tournament round-robin SWEEP)")
        return

    header = ["id", "kind", "sweep", "games", "trajectories", "settings"]
    cells = [
        [str(r["id"]), r["kind"], r["sweep"], f"{r['games_stored']}/{r['games_expected']}",
         f"{r['trajectory_bytes'] / 1e6:.2f} MB", ", ".join(r["settings"])]
        for r in rows
    ]  # fmt: skip
    for line in aligned(header, cells, right=frozenset({0, 3, 4})):
        typer.echo(line)


def list_games(
    tournament: Annotated[
        int, typer.Argument(help="Tournament id (see `platform tournament list`).")
    ],
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
    limit: Annotated[int, typer.Option(help="Show at most this many games (0: all).")] = 50,
    root: RootOption = Path("arena"),
    db: DbOption = None,
) -> None:
    """A tournament's games: id, pairing, setting, score, length, outcome, and whether a
    trajectory is stored (those can be replayed: platform replay GAME --out game.mp4)."""
    # (loads PyTorch, Ray: imported here so that --help does without)
    from stackarena.tournaments.run import game_table

    try:
        if limit < 0:
            raise ConfigError(f"--limit must be ≥ 0, got {limit}")
        rows = game_table(existing_store(root, db), tournament)
    except (ConfigError, StoreError) as error:
        raise UsageError(str(error)) from None
    shown = rows[:limit] if limit else rows
    if as_json:
        typer.echo(json.dumps(shown, indent=2))
        return

    header = ["game", "player 0", "player 1", "#", "score", "length", "outcome", "trajectory"]
    cells = [
        [str(r["id"]), r["player0"], r["player1"], str(r["game_index"]),
         f"{r['score']:+.1f}", str(r["length"]), r["outcome"], _trajectory(root, r["trajectory"])]
        for r in shown
    ]  # fmt: skip
    for line in aligned(header, cells, right=frozenset({0, 3, 4, 5})):
        typer.echo(line)
    if len(shown) < len(rows):
        typer.echo(f"… {len(rows) - len(shown)} more (--limit 0 shows all)")
    typer.echo("players: setting #seed role @step (trained) or scripted:NAME; score: player 0's")


def _trajectory(root: Path, stored: str | None) -> str:
    """Whether a game can be replayed: its trajectory is stored and its file is there."""
    if not stored:
        return "-"
    try:
        return "yes" if confined(root, stored).is_file() else "not kept"
    except ArtifactError:
        return "outside the root"


def replay(
    game: Annotated[int, typer.Argument(help="Game id (see `platform games TOURNAMENT`).")],
    out: Annotated[
        Path,
        typer.Option(help="File to write: a video (.mp4, .gif) or a picture (.png, .pdf, .svg)."),
    ],
    fps: Annotated[
        float | None,
        typer.Option(
            help="About this many video frames per second (default: up to 30); the video "
            "always plays at real time, every k-th step at step rate / k."
        ),
    ] = None,
    root: RootOption = Path("arena"),
    db: DbOption = None,
) -> None:
    """Replay one stored game: a video of the scene, re-played in MuJoCo from the game's
    seed and stored actions, or a picture of its state over time and player 0's score."""
    try:
        if fps is not None and not fps > 0:
            raise ConfigError(f"--fps must be > 0, got {fps}")
        out_file(out)
        path = replay_game(existing_store(root, db), root, game, out, fps)
    except (ConfigError, StoreError) as error:
        raise UsageError(str(error)) from None
    typer.echo(f"wrote {path}")
