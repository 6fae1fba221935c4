"""The `platform` command: one Typer app, one module per command group (this module
assembles them; `common` holds what they share).

Commands are thin: they parse and check the input, build a typed config and call one
library function. Bad input ends in one line on stderr and exit code 2 (`UsageError`),
before anything is written.
"""

from __future__ import annotations

import inspect
import sys
from importlib.metadata import version
from typing import Annotated

import typer

from stackarena.platform.cli.common import UsageError, unwrap
from stackarena.platform.core.errors import ArtifactError, ConfigError, NoSpaceError, StoreError
from stackarena.platform.core.ray_session import RayStartError

app = typer.Typer(
    name="platform",
    help="StackArena: Stackelberg learning for competitive multi-agent RL "
    "(sweeps on Ray, tournaments, reports).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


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


_registered: list[bool] = []


def _register() -> None:
    if _registered:  # main() may run many times in one process (the tests do)
        return
    _registered.append(True)
    # the command modules, imported when the command line is first read: each imports its
    # own libraries lazily, so that `platform --help` starts in a fraction of a second
    from stackarena.platform.cli import (
        config,
        demo,
        exploit,
        probe,
        report,
        study,
        sweep,
        tournament,
    )

    study.register(app)  # (the "Start here" group first: study, sweep, tournament, report)
    sweep.register(app)
    tournament.register(app)
    report.register(app)
    probe.register(app)
    exploit.register(app)
    demo.register(app)
    config.register(app)
    _unwrap_helps(app)


def _unwrap_helps(group: typer.Typer) -> None:
    """Every command's and group's help, unwrapped (see `unwrap`)."""
    for command in group.registered_commands:
        text = command.help or inspect.getdoc(command.callback)
        if text:
            command.help = unwrap(text)
    for sub_group in group.registered_groups:
        if sub_group.typer_instance is not None:
            _unwrap_helps(sub_group.typer_instance)


INTERRUPTED = "interrupted; rerun the same command to resume"


def main(argv: list[str] | None = None) -> None:
    _register()
    try:  # Typer ≥ 0.24 carries its own copy of Click
        from typer._click import exceptions as click_errors
    except ImportError:  # pragma: no cover - older Typer on the real Click
        from click import exceptions as click_errors  # type: ignore[no-redef]

    try:
        code = app(args=argv, standalone_mode=False)
    except (UsageError, RayStartError, ConfigError, StoreError, ArtifactError) as error:
        typer.echo(f"error: {error}", err=True)
        sys.exit(2)
    except click_errors.UsageError as error:  # a mistyped command line: one line, not Click's box
        where = f"{error.ctx.command_path}: " if error.ctx is not None else ""
        typer.echo(f"error: {where}{error.format_message()}", err=True)
        sys.exit(2)
    except typer.Abort:
        code = 130
    except NoSpaceError as error:
        typer.echo(f"error: {error.strerror}; free some space and rerun to resume", err=True)
        sys.exit(1)
    if code == 130:  # Ctrl-C (Click's exit code for it); the lease is released, the rows kept
        typer.echo(f"error: {INTERRUPTED}", err=True)
    sys.exit(code if isinstance(code, int) else 0)
