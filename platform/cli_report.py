"""`platform report`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from stackarena.platform.cli_sweep import DbOption, RootOption
from stackarena.platform.grid import GridError
from stackarena.platform.store import StoreError


def register(app: typer.Typer) -> None:
    app.command("report")(report)


def report(
    sweep: Annotated[str, typer.Argument(help="Sweep to report on.")],
    tournament: Annotated[
        list[int] | None, typer.Option(help="Only these tournament ids (repeatable).")
    ] = None,
    out: Annotated[Path, typer.Option(help="Folder for the report files.")] = Path("arena/reports"),
    format_: Annotated[str, typer.Option("--format", help="html, pdf or html,pdf.")] = "html,pdf",
    unit: Annotated[
        str, typer.Option(help="Unit of the U tests: game (as the paper) or seed.")
    ] = "game",
    root: RootOption = Path("arena"),
    db: DbOption = None,
) -> None:
    """Score distributions, U-test tables and training curves of a sweep, as HTML and PDF."""
    from stackarena.platform.cli import UsageError
    from stackarena.platform.cli_sweep import _existing_store
    from stackarena.reports.build import make_report

    try:
        formats = tuple(f.strip() for f in format_.split(","))
        if not formats or any(f not in ("html", "pdf") for f in formats):
            raise GridError(f"--format: use html, pdf or html,pdf, got {format_!r}")
        if unit not in ("game", "seed"):
            raise GridError(f"--unit: use game or seed, got {unit!r}")
        paths = make_report(_existing_store(root, db), sweep, out, formats, tournament, unit)
    except (GridError, StoreError) as error:
        raise UsageError(str(error)) from None
    for path in paths:
        typer.echo(f"report: {path.resolve()}")
