"""`platform sweep` and `platform runs`."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from stackarena.agents.config import PRETRAIN_RESPONSE, config_fields
from stackarena.envs import UnknownEnvError, spec
from stackarena.platform.cli.common import LOOK, MORE, START, UsageError, aligned
from stackarena.platform.core.launch import existing_store, placement_from
from stackarena.platform.core.progress import Progress
from stackarena.platform.core.queries import SCORE_EPISODES, flat_rows, run_table, sweep_table
from stackarena.platform.core.ray_session import RayStartError
from stackarena.platform.core.store import StoreError
from stackarena.platform.core.values import check_name, parse_number_list
from stackarena.platform.experiments.grid import (
    MANAGED,
    ConfigError,
    Grid,
    make_grid,
    parse_axes,
    parse_env_options,
    parse_overrides,
    runs,
)

RootOption = Annotated[
    Path, typer.Option("--root", help="Run root: checkpoints and the SQLite store.")
]
DbOption = Annotated[
    str | None,
    typer.Option("--db", help="SQLAlchemy URL of the store (default: SQLite under --root)."),
]


def register(app: typer.Typer) -> None:
    app.command("sweep", rich_help_panel=START)(sweep)
    app.command("runs", rich_help_panel=LOOK)(list_runs)
    app.command("sweeps", rich_help_panel=LOOK)(list_sweeps)
    app.command("pretrain", rich_help_panel=MORE)(pretrain)


GpusOption = Annotated[
    float | None,
    typer.Option(
        help="GPU share each task asks Ray for (fractional: 0.25 puts four on a GPU; "
        "default: 1 with --device cuda, else 0)."
    ),
]
TaskResourceOption = Annotated[
    list[str] | None,
    typer.Option(
        "--task-resource",
        help="Custom Ray resource KEY=AMOUNT each task asks for (repeatable), to keep tasks "
        "on the nodes started with it.",
    ),
]


SET_HELP = (
    "Config override KEY=VALUE (repeatable); `platform config GAME --algo A` prints every "
    f"value and its source. Keys: {', '.join(sorted(config_fields() - MANAGED))}."
)


# `platform sweep`'s options, each named once (the command's signature lists them)
EnvArgument = Annotated[
    str, typer.Argument(help="Game: a short name (cartpoles) or a versioned id.")
]
AlgoOption = Annotated[str, typer.Option(help="Algorithms, comma-separated.")]
LeaderOption = Annotated[str, typer.Option(help="ST-MADDPG leaders, comma-separated (0, 1).")]
LambdaOption = Annotated[
    str | None,
    typer.Option("--lambda", help="λ values, comma-separated (default: the paper's)."),
]
SeedsOption = Annotated[int, typer.Option(help="Seeds per setting.")]
StepsOption = Annotated[int, typer.Option(help="Env steps per run.")]
SetOption = Annotated[list[str] | None, typer.Option("--set", help=SET_HELP)]
EnvOption = Annotated[
    list[str] | None, typer.Option("--env-option", help="Game argument KEY=VALUE (repeatable).")
]
AxisOption = Annotated[
    list[str] | None,
    typer.Option(
        "--axis",
        help="A grid axis KEY=V1,V2 (repeatable): a config key, or env.OPTION for a game "
        "option; every setting is trained at each value (hidden=64,64/256,256).",
    ),
]
WorkersOption = Annotated[int, typer.Option(help="Runs trained at once (Ray workers).")]
AddressOption = Annotated[
    str | None, typer.Option(help="Address of a running Ray cluster (default: local Ray).")
]
DeviceOption = Annotated[str, typer.Option(help="Torch device: cpu or cuda.")]
NameOption = Annotated[
    str | None, typer.Option(help="Sweep name (default: the game's short name).")
]
DryRunOption = Annotated[bool, typer.Option("--dry-run", help="Print the grid; write nothing.")]
InitOption = Annotated[
    str | None, typer.Option(help="Start every run from this pre-training's final pair.")
]
NoRayOption = Annotated[
    bool, typer.Option("--no-ray", help="Train in this process, one run after another (no Ray).")
]
CheckpointMinutesOption = Annotated[
    float,
    typer.Option(
        help="Also checkpoint a run after this many minutes of wall time (0: only every "
        "checkpoint_every steps); bounds the work a crash can lose, never the results."
    ),
]
PairedSeedsOption = Annotated[
    bool,
    typer.Option(
        "--paired-seeds",
        help="Give seed index i the same seed in every setting, so that settings start "
        "from identical networks and warm-up data (an ablation; the report adds the "
        "paired Wilcoxon test).",
    ),
]
PackOption = Annotated[
    int | None,
    typer.Option(
        help="Runs of one setting trained together in one task, as one population "
        "(stacked networks, batched updates; each run keeps its own files and rows). "
        "Default: where a population is faster (a GPU; on a CPU, hidden ≤ 128 and batch "
        "≤ 256), enough to keep every worker busy, at most 8; else 1. A run keeps the "
        "pack it was first planned in when a sweep resumes (the same numbers)."
    ),
]


def sweep(
    env: EnvArgument,
    algo: AlgoOption = "maddpg,st-maddpg",
    leader: LeaderOption = "0,1",
    lambdas: LambdaOption = None,
    seeds: SeedsOption = 3,
    steps: StepsOption = 100_000,
    set_: SetOption = None,
    env_option: EnvOption = None,
    axis: AxisOption = None,
    workers: WorkersOption = 2,
    address: AddressOption = None,
    device: DeviceOption = "cpu",
    root: RootOption = Path("arena"),
    db: DbOption = None,
    name: NameOption = None,
    dry_run: DryRunOption = False,
    init: InitOption = None,
    no_ray: NoRayOption = False,
    checkpoint_minutes: CheckpointMinutesOption = 5.0,
    gpus_per_task: GpusOption = None,
    task_resource: TaskResourceOption = None,
    paired_seeds: PairedSeedsOption = False,
    pack: PackOption = None,
) -> None:
    """Train seeded agent pairs for MADDPG and each ST-MADDPG leader × λ on Ray.

    Rerunning the same command resumes: finished runs are skipped, interrupted runs
    continue from their last checkpoint, failed runs are retried. Every stored metric
    is mirrored to TensorBoard: tensorboard --logdir ROOT/tensorboard.

    Example: platform sweep cartpoles --seeds 2 --steps 2000 --no-ray --name quick

    Example: platform sweep cartpoles --seeds 8 --pack 8 --steps 2000 --name packed
    """
    # (loads PyTorch: imported here so that --help does without)
    from stackarena.platform.experiments.prepare import (
        announce,
        check_running,
        starting_pair,
        summary,
        sweep_request,
    )
    from stackarena.platform.experiments.sweep import run_sweep

    try:
        grid = grid_of(env, algo, leader, lambdas, seeds, steps, set_, env_option, axis,
                       paired_seeds)  # fmt: skip
        sweep_name = check_name(name if name is not None else spec(grid.env_id).short_name)
        placement = placement_from(gpus_per_task, task_resource, device)
        if dry_run:
            check_running(workers, pack, checkpoint_minutes, device, address, no_ray)
            grid = starting_pair(grid, init, root, db)
            print_grid(sweep_name, grid, runs(grid, sweep_name, device))
            return
        request = sweep_request(
            grid, sweep_name, root, db, init=init, workers=workers, address=address,
            device=device, no_ray=no_ray, checkpoint_minutes=checkpoint_minutes,
            placement=placement, pack=pack, command=shlex.join(["platform", *sys.argv[1:]]),
        )  # fmt: skip
        typer.echo(announce(request), err=True)
        outcome = run_sweep(request, Progress(), use_ray=not no_ray)
    except (ConfigError, StoreError, UnknownEnvError, RayStartError) as error:
        raise UsageError(str(error)) from None
    for line, to_stderr in summary(sweep_name, outcome):
        typer.echo(line, err=to_stderr)
    if outcome.failed:
        raise typer.Exit(1)


def grid_of(
    env: str,
    algo: str,
    leader: str,
    lambdas: str | None,
    seeds: int,
    steps: int,
    sets: list[str] | None,
    env_options: list[str] | None,
    axes: list[str] | None,
    paired_seeds: bool = False,
) -> Grid:
    """The grid `platform sweep`'s options describe, every value checked (ConfigError or
    UnknownEnvError, in one line naming the option)."""
    leaders = tuple(int(x) for x in parse_number_list(leader, "--leader", integer=True))
    return make_grid(
        env,
        tuple(a.strip() for a in algo.split(",")),
        leaders,
        None if lambdas is None else tuple(parse_number_list(lambdas, "--lambda")),
        seeds,
        steps,
        parse_overrides(sets or [], ()),
        parse_env_options(env_options or []),
        parse_axes(axes or [], ()),
        paired_seeds,
    )


def print_grid(name: str, grid: Grid, specs: list) -> None:
    typer.echo(f"sweep {name} on {grid.env_id}: {len(specs)} runs, {grid.steps} steps each")
    if grid.overrides.get("init"):
        typer.echo(f"  every run starts from {grid.overrides['init']}")
    for s in specs:
        c = s.config
        batch = getattr(c, "batch_size", None) or getattr(c, "rollout_steps", None)
        typer.echo(
            f"  {s.setting.name:32s} seed[{s.seed_index}]={c.seed:<11d} lr={c.lr:g} "
            f"batch={batch} key={s.key[:12]}"
        )


def list_runs(
    sweep_name: Annotated[str | None, typer.Argument(help="Sweep to list (default: all).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
    export: Annotated[
        Path | None,
        typer.Option(help="Write the runs to FILE (.csv or .parquet), one column per metric."),
    ] = None,
    root: RootOption = Path("arena"),
    db: DbOption = None,
) -> None:
    """List runs: id, setting, seed, status, steps reported, the mean score of the last
    10 training episodes, and the final actors file (done) or the failure reason."""
    try:
        if export is not None and export.suffix not in (".csv", ".parquet"):
            raise ConfigError(f"--export: use a .csv or .parquet file, got {export}")
        if export is not None and not export.resolve().parent.is_dir():
            raise ConfigError(f"--export: the folder {export.resolve().parent} does not exist")
        rows = run_table(existing_store(root, db), sweep_name)
    except (ConfigError, StoreError) as error:
        raise UsageError(str(error)) from None
    if export is not None:
        import pandas as pd

        frame = pd.DataFrame(flat_rows(rows))
        if export.suffix == ".parquet":
            frame.to_parquet(export, index=False)
        else:
            frame.to_csv(export, index=False)
        typer.echo(f"wrote {len(frame)} runs to {export}", err=True)
    if as_json:
        typer.echo(json.dumps(rows, indent=2, default=str))
        return
    _print_runs(rows)


def list_sweeps(
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
    root: RootOption = Path("arena"),
    db: DbOption = None,
) -> None:
    """Every sweep of a root: its game, settings, seeds, steps, runs by status, and its
    tournaments with their games stored; then where the reports and curves are.

    Example: platform sweeps --json
    """
    try:
        rows = sweep_table(existing_store(root, db))
    except (ConfigError, StoreError) as error:
        raise UsageError(str(error)) from None
    if as_json:
        typer.echo(json.dumps(rows, indent=2, default=str))
        return
    header = ["sweep", "game", "settings", "seeds", "steps", "runs", "tournaments (games)"]
    cells = []
    for r in rows:
        status = ", ".join(f"{n} {s}" for s, n in sorted(r["status"].items()))
        played = "; ".join(f"{t['kind']} {t['stored']}/{t['expected']}" for t in r["tournaments"])
        cells.append([r["sweep"], spec(r["env_id"]).short_name, str(len(r["settings"])),
                      str(r["seeds"]), f"{r['steps']:,}", status, played or "none"])  # fmt: skip
    for line in aligned(header, cells, right=frozenset({2, 3, 4})):
        typer.echo(line)
    typer.echo(f"reports: {root / 'reports'} (platform report SWEEP); curves: tensorboard "
               f"--logdir {root / 'tensorboard'}")  # fmt: skip


def _print_runs(rows: list[dict[str, Any]]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(show_edge=False)
    score = f"score_last{SCORE_EPISODES}"
    for col in ["id", "sweep", "setting", "seed", "status", "steps", "time", score,
                "critic_loss", "|Q| max"]:  # fmt: skip
        table.add_column(col)
    table.add_column("actors (done) / reason (failed)", overflow="fold")
    for r in rows:
        table.add_row(
            str(r["run_id"]),
            r["sweep"],
            r["setting"],
            str(r["seed_index"]),
            r["status"],
            f"{r['steps_done']}/{r['steps']}",
            _duration(r["seconds"]),
            _fmt(r[score]),
            _fmt(r["last_metrics"].get("update/critic_loss")),
            _fmt(_q_extreme(r["last_metrics"])),
            r["actors"] or r["error"] or "",
        )
    Console(width=None if sys.stdout.isatty() else 200).print(table)
    typer.echo(
        f"{score}: mean score of each run's last {SCORE_EPISODES} training episodes "
        "(player 0's return); steps: as last reported by the run; time: its training time "
        "over every attempt; |Q| max: its critic's largest |Q| in the last log interval"
    )


def _duration(seconds: float | None) -> str:
    if not seconds:
        return "-"
    minutes, s = divmod(round(seconds), 60)
    return f"{minutes // 60}h{minutes % 60:02d}m" if minutes >= 60 else f"{minutes}m{s:02d}s"


def _q_extreme(metrics: dict[str, float]) -> float | None:
    """The largest |Q| of a run's last logged batch extremes (None before any)."""
    values = [abs(metrics[k]) for k in ("update/q_min", "update/q_max") if k in metrics]
    return max(values) if values else None


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.4g}"


def pretrain(
    env: Annotated[str, typer.Argument(help="Game: a short name (fencing) or a versioned id.")],
    rounds: Annotated[int, typer.Option(help="Best-response rounds per player.")] = 2,
    steps: Annotated[int, typer.Option(help="Env steps per best-response stage.")] = 20_000,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Config override KEY=VALUE (repeatable).")
    ] = None,
    device: DeviceOption = "cpu",
    root: RootOption = Path("arena"),
    db: DbOption = None,
    name: Annotated[str | None, typer.Option(help="Name (default: pretrain-<game>).")] = None,
) -> None:
    """Make one starting pair by alternating best responses with MADDPG (each stage trains
    one player against the other, frozen; 10⁴ random steps, lr 8e-4, batch 100).
    Resumable; feed it to a sweep with `platform sweep ENV --init NAME`."""
    # (loads PyTorch: imported here so that --help does without)
    from stackarena.platform.experiments.prepare import pretrain_request, pretrain_summary
    from stackarena.platform.experiments.pretrain import run_pretrain

    try:
        request = pretrain_request(
            env, name, root, db, rounds=rounds, steps=steps,
            overrides=parse_overrides(set_ or [], (PRETRAIN_RESPONSE.algo,)), device=device,
            command=shlex.join(["platform", *sys.argv[1:]]),
        )  # fmt: skip
        path, sha = run_pretrain(request, Progress())
    except (ConfigError, StoreError, UnknownEnvError) as error:
        raise UsageError(str(error)) from None
    typer.echo(pretrain_summary(request, path, sha))
