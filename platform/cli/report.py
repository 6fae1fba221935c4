"""`platform report`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from stackarena.platform.cli.common import START, UsageError, out_folder
from stackarena.platform.cli.sweep import DbOption, RootOption
from stackarena.platform.core.errors import ArtifactError, ConfigError
from stackarena.platform.core.launch import existing_store
from stackarena.platform.core.store import StoreError, confined
from stackarena.platform.core.values import check_name


def register(app: typer.Typer) -> None:
    app.command("report", rich_help_panel=START)(report)


def report(
    sweeps: Annotated[
        list[str], typer.Argument(help="Sweep(s) to report on; several sweeps of one game pool.")
    ],
    tournament: Annotated[
        list[int] | None, typer.Option(help="Only these tournament ids (repeatable).")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Folder for the report files (default: ROOT/reports).")
    ] = None,
    format_: Annotated[str, typer.Option("--format", help="html, pdf or html,pdf.")] = "html,pdf",
    unit: Annotated[
        str,
        typer.Option(
            help="Unit of the headline's verdicts: seed (each trained agent's mean, the "
            "independent unit) or game (as the paper). Every U table shows both."
        ),
    ] = "seed",
    title: Annotated[str | None, typer.Option(help="The report's title (a study's).")] = None,
    name: Annotated[
        str | None, typer.Option(help="File name: report-NAME.html (default: the sweeps').")
    ] = None,
    separate: Annotated[
        bool,
        typer.Option(
            "--separate",
            help="Report each sweep on its own (different games: a study), under a first "
            "section that gathers their results; without it, several sweeps pool.",
        ),
    ] = False,
    root: RootOption = Path("arena"),
    db: DbOption = None,
) -> None:
    """Headline comparisons, U tests at both units, score distributions, training curves
    and Stackelberg diagnostics of one or more sweeps, as HTML and PDF.

    Example: platform report demo --format html
    """
    # (loads pandas, Matplotlib: imported here so that --help does without)
    from stackarena.reports.build import make_report, make_study_report

    try:
        out = out_folder(out)
        formats = tuple(f.strip() for f in format_.split(","))
        if not formats or any(f not in ("html", "pdf") for f in formats):
            raise ConfigError(f"--format: use html, pdf or html,pdf, got {format_!r}")
        if unit not in ("game", "seed"):
            raise ConfigError(f"--unit: use game or seed, got {unit!r}")
        for sweep in sweeps:
            check_name(sweep, "SWEEP")
        if name is not None:
            check_name(name)
        if separate:
            if tournament:
                raise ConfigError(
                    "--separate reports every tournament of each sweep: no --tournament"
                )
            paths = make_study_report(
                existing_store(root, db),
                sweeps,
                out or confined(root, "reports"),
                formats,
                unit,
                title or "StackArena report",
                name or "+".join(sweeps),
            )
        else:
            paths = make_report(
                existing_store(root, db),
                sweeps,
                out or confined(root, "reports"),
                formats,
                tournament,
                unit,
                title,
                name,
            )
    except (ConfigError, StoreError, ArtifactError) as error:
        raise UsageError(str(error)) from None
    for path in paths:
        typer.echo(f"report: {path.resolve()}")
