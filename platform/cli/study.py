"""`platform study run|status|check FILE`: the paper's experiments from study files."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated, Any

import typer

from stackarena.platform.cli.common import START, UsageError
from stackarena.platform.cli.sweep import DbOption, RootOption
from stackarena.platform.core.store import StoreError, default_url

study_app = typer.Typer(
    help="The paper's experiments as study files (studies/*.toml): one resumable command each.",
    no_args_is_help=True,
)
StudyFile = Annotated[Path, typer.Argument(help="Study file (TOML), e.g. studies/cartpoles.toml.")]
Scale = Annotated[
    str,
    typer.Option(
        help="paper (the study as written), machine (what one 2-core machine trains in about "
        "2.5 hours; --dry-run estimates it) or quick (minutes: a smoke test)."
    ),
]


def register(app: typer.Typer) -> None:
    app.add_typer(study_app, name="study", rich_help_panel=START)


def _load(file: Path, scale: str):
    # (loads PyTorch, Ray: imported here so that --help does without)
    from stackarena.platform.studies.study import StudyError, load_study

    try:
        return load_study(file, scale)
    except StudyError as error:
        raise UsageError(str(error)) from None


@study_app.command("run")
def run(
    file: StudyFile,
    scale: Scale = "paper",
    workers: Annotated[
        int | None,
        typer.Option(help="Runs or chunks at once (Ray workers; default: each command's)."),
    ] = None,
    no_ray: Annotated[
        bool, typer.Option("--no-ray", help="Every step in this process, one after another.")
    ] = False,
    dry_run: Annotated[
        bool,
        typer.Option(
            "--dry-run",
            help="Print the steps' command lines and an estimate of the training time, "
            "measured by a short probe of each sweep on this machine; train nothing.",
        ),
    ] = False,
    root: RootOption = Path("arena"),
    db: DbOption = None,
) -> None:
    """Run every step of a study in order — pre-trainings, sweeps, tournaments, the
    report — each as its `platform` command would. Rerun it to resume: finished work is
    skipped, interrupted work continues, and a grown study trains only what is new.

    Example: platform study run studies/cartpoles.toml --scale quick --no-ray
    """
    # (loads PyTorch, Ray, pandas, Matplotlib: imported here so that --help does without)
    from stackarena.platform.studies.execute import Running, StepFailed, run_study
    from stackarena.platform.studies.study import commands

    if workers is not None and workers < 1:
        raise UsageError(f"--workers must be ≥ 1, got {workers}")
    study = _load(file, scale)
    if dry_run:
        lines = commands(study, workers, no_ray)
        for i, line in enumerate(lines, 1):
            typer.echo(f"study {study.name} [{i}/{len(lines)}]: platform {shlex.join(line)}",
                       err=True)  # fmt: skip
        _print_estimate(study, workers)
        return
    try:
        run_study(study, Running(root, db, workers, no_ray), _say)
    except StepFailed as failed:
        if failed.cause is not None:  # refused: one line, the step's own reason
            typer.echo(f"error: {failed.cause} ({failed.where}; rerun the study once fixed)",
                       err=True)  # fmt: skip
        else:
            typer.echo(f"error: {failed}", err=True)
        raise typer.Exit(failed.code) from None
    typer.echo(f"study {study.name}: all {len(study.steps())} steps done")


def _say(line: str, to_stderr: bool) -> None:
    typer.echo(line, err=to_stderr)


def _print_estimate(study: Any, workers: int | None) -> None:
    """The study's training time on this machine, sweep by sweep (a measured probe)."""
    import os

    # (loads PyTorch, Ray: imported here so that --help does without)
    from stackarena.platform.studies.estimate import (
        _duration,
        describe,
        estimate_pretrain,
        estimate_sweep,
    )

    tasks = workers or os.cpu_count() or 1
    typer.echo(f"study {study.name}: estimating the training time ({tasks} workers)…", err=True)
    total = 0.0
    for estimate in [
        *(estimate_pretrain(p) for p in study.pretrains),
        *(estimate_sweep(s, tasks) for s in study.sweeps),
    ]:
        total += estimate.seconds
        typer.echo(f"  {describe(estimate)}")
    typer.echo(
        f"study {study.name}: training about {_duration(total)} on this machine "
        "(without Ray's start-up and the tournaments)"
    )


@study_app.command("status")
def status(
    file: StudyFile,
    scale: Scale = "paper",
    root: RootOption = Path("arena"),
    db: DbOption = None,
) -> None:
    """Each step of a study and how far the store has it (reads only).

    Example: platform study status studies/cartpoles.toml --scale quick
    """
    from rich.console import Console
    from rich.table import Table

    # (loads PyTorch, Ray: imported here so that --help does without)
    from stackarena.platform.studies.study import study_status

    study = _load(file, scale)
    url = db if db is not None else (default_url(root) if (root / "arena.db").exists() else None)
    table = Table("step", "what", "progress", "state", title=f"study {study.name} ({scale})")
    try:
        rows = study_status(study, url, root)
    except StoreError as error:  # an unreachable or broken store is not "to do"
        raise UsageError(str(error)) from None
    for row in rows:
        table.add_row(row["step"], row["what"], row["progress"], row["state"])
    Console(width=120).print(table)
    if url is not None and all(row["state"] == "to do" for row in rows):
        _point_to_other_scales(file, scale, url, root)


def _point_to_other_scales(file: Path, scale: str, url: str, root: Path) -> None:
    """Nothing of SCALE is stored: name the scales of this study that are."""
    # (loads PyTorch, Ray: imported here so that --help does without)
    from stackarena.platform.studies.study import SCALES, study_status

    stored = [
        other
        for other in SCALES
        if other != scale
        and any(row["state"] != "to do" for row in study_status(_load(file, other), url, root))
    ]
    if stored:
        typer.echo(
            f"note: nothing of this study at the {scale} scale is stored; "
            f"{' and '.join(stored)} {'is' if len(stored) == 1 else 'are'}: "
            f"platform study status {file} --scale {stored[0]}",
            err=True,
        )


@study_app.command("check")
def check(file: StudyFile, scale: Scale = "paper") -> None:
    """Validate a study file at every scale; print the steps' command lines at SCALE.

    Example: platform study check studies/hopper.toml
    """
    # (loads PyTorch, Ray: imported here so that --help does without)
    from stackarena.platform.studies.study import SCALES, commands

    for other in SCALES:  # a mistake in any scale's table is a mistake in the file
        _load(file, other)
    study = _load(file, scale)
    for line in commands(study):
        typer.echo(f"platform {shlex.join(line)}")
