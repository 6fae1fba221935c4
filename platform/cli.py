"""The `platform` command: one Typer app, one module per command group.

Commands are thin: they parse and check the input, build a typed config and call one
library function. Bad input ends in one line on stderr and exit code 2 (`UsageError`),
before anything is written.
"""

from __future__ import annotations

import sys
from importlib.metadata import version
from typing import Annotated

import typer

app = typer.Typer(
    name="platform",
    help="StackArena: Stackelberg learning for competitive multi-agent RL "
    "(sweeps on Ray, tournaments, reports).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


class UsageError(Exception):
    """Bad input: reported as one line on stderr with exit code 2."""


def _version(value: bool) -> None:
    if value:
        typer.echo(f"stackarena {version('stackarena')}")
        raise typer.Exit()


@app.callback()
def root(
    show_version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
) -> None:
    """StackArena: Stackelberg learning for competitive multi-agent RL."""


def _register() -> None:
    from stackarena.platform import cli_demo, cli_report, cli_sweep, cli_tournament

    cli_demo.register(app)
    cli_report.register(app)
    cli_sweep.register(app)
    cli_tournament.register(app)


def main(argv: list[str] | None = None) -> None:
    _register()
    from stackarena.platform.ray_session import RayStartError

    try:
        app(args=argv, standalone_mode=True)
    except (UsageError, RayStartError) as error:
        typer.echo(f"error: {error}", err=True)
        sys.exit(2)
