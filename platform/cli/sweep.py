"""`platform sweep` and `platform runs`."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shlex
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from stackarena.agents.config import algorithm, algorithms, config_fields
from stackarena.envs import UnknownEnvError, spec
from stackarena.platform.core.progress import Progress
from stackarena.platform.core.ray_session import RayStartError, reap_stale_sessions
from stackarena.platform.core.store import (
    ROOT_LAYOUT,
    StoreError,
    can_create_in,
    check_url,
    confined,
    default_url,
)
from stackarena.platform.core.values import check_name, parse_number_list
from stackarena.platform.experiments.grid import (
    MANAGED,
    ConfigError,
    Grid,
    check_game_options,
    parse_assignments,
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
    app.command("sweep")(sweep)
    app.command("runs")(list_runs)
    app.command("pretrain")(pretrain)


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


def placement_from(gpus: float | None, resources: list[str] | None, device: str) -> Any:
    """What each task asks Ray for, checked."""
    import math

    from stackarena.platform.core.ray_session import Placement

    share = (1.0 if device.startswith("cuda") else 0.0) if gpus is None else gpus
    if not math.isfinite(share) or share < 0:
        raise ConfigError(f"--gpus-per-task must be a number ≥ 0, got {gpus}")
    amounts = []
    for key, raw in parse_assignments(resources or [], "--task-resource").items():
        try:
            amount = float(raw)
        except ValueError:
            amount = float("nan")
        if not math.isfinite(amount) or amount <= 0:
            raise ConfigError(f"--task-resource {key}: {raw!r} is not a positive amount")
        amounts.append((key, amount))
    return Placement(share, tuple(amounts))


SET_HELP = (
    "Config override KEY=VALUE (repeatable); `platform config GAME --algo A` prints every "
    f"value and its source. Keys: {', '.join(sorted(config_fields() - MANAGED))}."
)


def check_cluster_first(address: str | None, device: str, no_ray: bool) -> None:
    """Before anything is written: a cluster that can be reached, runs this code on every
    node and, for --device cuda, has a GPU."""
    from stackarena.platform.core.ray_session import check_address, probe_cluster

    if no_ray:
        return
    check_address(address)
    if address is not None:
        probe_cluster(address, need_gpu=device.startswith("cuda"), stay=True)


def check_device(device: str, address: str | None = None) -> None:
    """Refuse a device that is not cpu or cuda[:N], or CUDA where torch sees none (on a
    cluster, Ray's GPUs are checked instead: the driver itself may have none)."""
    if device != "cpu" and device != "cuda" and not device.startswith("cuda:"):
        raise ConfigError(f"--device must be cpu or cuda, got {device!r}")
    if device.startswith("cuda") and address is None:
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"--device {device}: no CUDA device is visible here")


def check_root(root: Path) -> None:
    """Refuse a root that exists as a file, cannot be created or written, or whose
    layout (the store, runs, tournaments, reports, tensorboard) leads out of it."""
    if root.exists() and not root.is_dir():
        raise ConfigError(f"--root {root} is not a directory")
    if not can_create_in(root):
        raise ConfigError(f"--root {root} is not writable")
    for name in ROOT_LAYOUT:
        confined(root, name)


def _existing_store(root: Path, db: str | None) -> str:
    """The URL of a store that must exist already (for commands that only read it)."""
    if db is None and not (root / "arena.db").exists():
        raise StoreError(f"no store under {root} (run a sweep first, or pass --root/--db)")
    return resolve_store(root, db)


def resolve_store(root: Path, db: str | None) -> str:
    """The store's URL, once the root can be written and the database reached. Every
    command that opens a store first ends the local Ray processes of drivers that were
    killed (a rerun with nothing left to train never starts Ray, so would never reap)."""
    reap_stale_sessions()
    check_root(root)
    url = db or default_url(root)
    check_url(url, must_exist=db is not None)
    probe_root(root)
    return url


def probe_root(root: Path) -> None:
    """Make the root and write a file in it (then remove it): a root that cannot hold a
    run's files is refused here, in one line, before the store is touched."""
    import tempfile

    made = not root.exists()
    try:
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=root):
            pass
    except OSError as error:
        if made:
            with contextlib.suppress(OSError):
                root.rmdir()
        raise ConfigError(
            f"--root {root}: cannot write there ({error.strerror or error})"
        ) from None


def sweep(
    env: Annotated[str, typer.Argument(help="Game: a short name (cartpoles) or a versioned id.")],
    algo: Annotated[str, typer.Option(help="Algorithms, comma-separated.")] = "maddpg,st-maddpg",
    leader: Annotated[str, typer.Option(help="ST-MADDPG leaders, comma-separated (0, 1).")] = "0,1",
    lambdas: Annotated[
        str | None,
        typer.Option("--lambda", help="λ values, comma-separated (default: the paper's)."),
    ] = None,
    seeds: Annotated[int, typer.Option(help="Seeds per setting.")] = 3,
    steps: Annotated[int, typer.Option(help="Env steps per run.")] = 100_000,
    set_: Annotated[list[str] | None, typer.Option("--set", help=SET_HELP)] = None,
    env_option: Annotated[
        list[str] | None, typer.Option("--env-option", help="Game argument KEY=VALUE (repeatable).")
    ] = None,
    axis: Annotated[
        list[str] | None,
        typer.Option(
            "--axis",
            help="A grid axis KEY=V1,V2 (repeatable): a config key, or env.OPTION for a game "
            "option; every setting is trained at each value (hidden=64,64/256,256).",
        ),
    ] = None,
    workers: Annotated[int, typer.Option(help="Runs trained at once (Ray workers).")] = 2,
    address: Annotated[
        str | None, typer.Option(help="Address of a running Ray cluster (default: local Ray).")
    ] = None,
    device: Annotated[str, typer.Option(help="Torch device: cpu or cuda.")] = "cpu",
    root: RootOption = Path("arena"),
    db: DbOption = None,
    name: Annotated[
        str | None, typer.Option(help="Sweep name (default: the game's short name).")
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the grid; write nothing.")
    ] = False,
    init: Annotated[
        str | None, typer.Option(help="Start every run from this pre-training's final pair.")
    ] = None,
    no_ray: Annotated[
        bool,
        typer.Option("--no-ray", help="Train in this process, one run after another (no Ray)."),
    ] = False,
    checkpoint_minutes: Annotated[
        float,
        typer.Option(
            help="Also checkpoint a run after this many minutes of wall time (0: only every "
            "checkpoint_every steps); bounds the work a crash can lose, never the results."
        ),
    ] = 5.0,
    gpus_per_task: GpusOption = None,
    task_resource: TaskResourceOption = None,
    paired_seeds: Annotated[
        bool,
        typer.Option(
            "--paired-seeds",
            help="Give seed index i the same seed in every setting, so that settings start "
            "from identical networks and warm-up data (an ablation; the report adds the "
            "paired Wilcoxon test).",
        ),
    ] = False,
    pack: Annotated[
        int | None,
        typer.Option(
            help="Runs of one setting trained together in one task, as one population "
            "(stacked networks, batched updates; each run keeps its own files and rows). "
            "Default: where a population is faster (a GPU; on a CPU, hidden ≤ 128 and batch "
            "≤ 256), enough to keep every worker busy, at most 8; else 1. A run keeps the "
            "pack it was first planned in when a sweep resumes (the same numbers)."
        ),
    ] = None,
) -> None:
    """Train seeded agent pairs for MADDPG and each ST-MADDPG leader × λ on Ray.

    Rerunning the same command resumes: finished runs are skipped, interrupted runs
    continue from their last checkpoint, failed runs are retried. Every stored metric
    is mirrored to TensorBoard: tensorboard --logdir ROOT/tensorboard.

    Example: platform sweep cartpoles --seeds 2 --steps 2000 --no-ray --name quick

    Example: platform sweep cartpoles --seeds 8 --pack 8 --steps 2000 --name packed
    """
    from stackarena.platform.cli.common import UsageError
    from stackarena.platform.experiments.sweep import SweepRequest, run_sweep

    try:
        grid = grid_of(env, algo, leader, lambdas, seeds, steps, set_, env_option, axis,
                       paired_seeds)  # fmt: skip
        env_spec = spec(grid.env_id)
        if workers < 1:
            raise ConfigError(f"--workers must be ≥ 1, got {workers}")
        if pack is not None and pack < 1:
            raise ConfigError(f"--pack must be ≥ 1, got {pack}")
        if not checkpoint_minutes >= 0 or checkpoint_minutes == float("inf"):
            raise ConfigError(f"--checkpoint-minutes must be ≥ 0, got {checkpoint_minutes}")
        check_device(device, None if no_ray else address)
        placement = placement_from(gpus_per_task, task_resource, device)
        check_cluster_first(address, device, no_ray)
        url = None
        if init is not None and not all(algorithm(a).starts_from_pair for a in grid.algos):
            raise ConfigError("--init: pre-trained pairs start MADDPG and ST-MADDPG runs only")
        if init is not None:  # the pair every run starts from, with no random warm-up
            from stackarena.platform.experiments.pretrain import pretrained_pair

            url = _existing_store(root, db)
            path, sha = pretrained_pair(url, init, env_spec.id)
            overrides = {"warmup_steps": 0, **grid.overrides, "init": path, "init_sha256": sha}
            grid = dataclasses.replace(grid, overrides=overrides)
        sweep_name = check_name(name if name is not None else env_spec.short_name)
        specs = runs(grid, sweep_name, device)
        if dry_run:
            print_grid(sweep_name, grid, specs)
            return
        url = url or resolve_store(root, db)
    except (ConfigError, StoreError, UnknownEnvError, RayStartError) as error:
        raise UsageError(str(error)) from None

    try:
        grid = check_grid(url, sweep_name, grid)
        specs = runs(grid, sweep_name, device)
    except (ConfigError, StoreError) as error:
        raise UsageError(str(error)) from None
    command = shlex.join(["platform", *sys.argv[1:]])
    request = SweepRequest(
        grid,
        sweep_name,
        root,
        url,
        workers,
        address,
        device,
        command,
        checkpoint_seconds=checkpoint_minutes * 60 if checkpoint_minutes > 0 else None,
        placement=placement,
        pack=pack,
    )
    typer.echo(
        f"sweep {sweep_name}: {len(specs)} runs ({len(grid.settings())} settings × "
        f"{seeds} seeds) on {env_spec.id}, store {url}",
        err=True,
    )
    try:
        outcome = run_sweep(request, Progress(), use_ray=not no_ray)
    except (ConfigError, StoreError, RayStartError) as error:
        raise UsageError(str(error)) from None
    typer.echo(
        f"sweep {sweep_name}: {outcome.done} runs trained, {outcome.skipped} already done, "
        f"{outcome.failed} failed in {outcome.seconds:.1f}s"
    )
    for key, reason in outcome.failures.items():
        typer.echo(f"  run {key[:12]} failed: {reason}", err=True)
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
    env_spec = spec(env)
    algos = tuple(a.strip() for a in algo.split(","))
    for a in algos:
        if a not in algorithms():
            raise ConfigError(f"--algo: unknown algorithm {a!r}; known: {', '.join(algorithms())}")
    leaders = tuple(int(x) for x in parse_number_list(leader, "--leader", integer=True))
    if any(x not in (0, 1) for x in leaders):
        raise ConfigError(f"--leader: leaders are 0 and 1, got {leader!r}")
    default_lams = ",".join(f"{x:g}" for x in env_spec.lambdas)
    lams = tuple(parse_number_list(default_lams if lambdas is None else lambdas, "--lambda"))
    if seeds < 1:
        raise ConfigError(f"--seeds must be ≥ 1, got {seeds}")
    if steps < 1:
        raise ConfigError(f"--steps must be ≥ 1, got {steps}")
    overrides = parse_overrides(sets or [], algos)
    options = parse_env_options(env_options or [])
    spanned = parse_axes(axes or [], algos)
    for key in spanned:
        if key in overrides or key.removeprefix("env.") in options:
            raise ConfigError(f"--axis {key}: also given a single value (--set/--env-option)")
    check_game_options(env_spec.id, options, spanned)
    scheme = "paired" if paired_seeds else "setting"
    return Grid(env_spec.id, algos, leaders, lams, seeds, steps, overrides, options, spanned,
                scheme)  # fmt: skip


def check_grid(url: str, name: str, grid: Grid) -> Grid:
    """The grid to train: `grid`, with the seed scheme of the sweep the store holds under
    `name`. Refuse a change to what that sweep's runs share, or a sweep another driver is
    running (reading only)."""
    from sqlalchemy import inspect, select
    from sqlalchemy.orm import Session

    from stackarena.platform.core.lease import check_free
    from stackarena.platform.core.store import NoStoreError, Sweep, open_store
    from stackarena.platform.experiments.grid import merge_grids
    from stackarena.platform.experiments.sweep import grid_conflict

    try:
        engine = open_store(url, create=False)
    except NoStoreError:
        return grid  # a new store: no sweep yet
    try:
        with Session(engine) as session:
            stored = session.scalar(select(Sweep.grid).where(Sweep.name == name))
        if "leases" in inspect(engine).get_table_names():
            check_free(engine, f"sweep:{name}", f"sweep {name!r}")
    finally:
        engine.dispose()
    if stored is None:
        return grid
    if "pretrain" in stored or "exploit_of" in stored or "algos" not in stored:
        raise ConfigError(grid_conflict(name, stored))
    try:
        merge_grids(stored, grid)
    except ConfigError as error:
        raise ConfigError(grid_conflict(name, stored, str(error))) from None
    return dataclasses.replace(grid, seed_scheme=stored.get("seed_scheme", "sweep"))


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
    from stackarena.platform.cli.common import UsageError
    from stackarena.platform.core.queries import flat_rows, run_table

    try:
        if export is not None and export.suffix not in (".csv", ".parquet"):
            raise ConfigError(f"--export: use a .csv or .parquet file, got {export}")
        if export is not None and not export.resolve().parent.is_dir():
            raise ConfigError(f"--export: the folder {export.resolve().parent} does not exist")
        rows = run_table(_existing_store(root, db), sweep_name)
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


def _print_runs(rows: list[dict[str, Any]]) -> None:
    from rich.console import Console
    from rich.table import Table

    from stackarena.platform.core.queries import SCORE_EPISODES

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
    device: Annotated[str, typer.Option(help="Torch device: cpu or cuda.")] = "cpu",
    root: RootOption = Path("arena"),
    db: DbOption = None,
    name: Annotated[str | None, typer.Option(help="Name (default: pretrain-<game>).")] = None,
) -> None:
    """Make one starting pair by alternating best responses with MADDPG (each stage trains
    one player against the other, frozen; 10⁴ random steps, lr 8e-4, batch 100).
    Resumable; feed it to a sweep with `platform sweep ENV --init NAME`."""
    from dataclasses import replace

    from stackarena.platform.cli.common import UsageError
    from stackarena.platform.experiments.pretrain import PretrainRequest, run_pretrain, stage_specs

    try:
        env_spec = spec(env)
        if rounds < 1:
            raise ConfigError(f"--rounds must be ≥ 1, got {rounds}")
        if steps < 1:
            raise ConfigError(f"--steps must be ≥ 1, got {steps}")
        overrides = parse_overrides(set_ or [], ("maddpg",))
        command = shlex.join(["platform", *sys.argv[1:]])
        request = PretrainRequest(
            env_spec.id,
            check_name(name if name is not None else f"pretrain-{env_spec.short_name}"),
            root,
            "",
            rounds,
            steps,
            tuple(overrides.items()),
            device,
            command,
        )
        stage_specs(request)  # checks the configs before anything is written
        request = replace(request, db_url=resolve_store(root, db))
        path, sha = run_pretrain(request, Progress())
    except (ConfigError, StoreError, UnknownEnvError) as error:
        raise UsageError(str(error)) from None
    typer.echo(
        f"pretrain {request.name}: {2 * rounds} stages done; final pair {path} "
        f"(sha256 {sha[:12]}); use it with: platform sweep {env_spec.short_name} "
        f"--init {request.name}"
    )
