"""The `platform` command: one Typer app, one module per command group.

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


_registered: list[bool] = []


def _register() -> None:
    if _registered:  # main() may run many times in one process (the tests do)
        return
    _registered.append(True)
    from stackarena.platform import (
        cli_config,
        cli_demo,
        cli_exploit,
        cli_probe,
        cli_report,
        cli_study,
        cli_sweep,
        cli_tournament,
    )

    cli_demo.register(app)
    cli_config.register(app)
    cli_study.register(app)
    cli_exploit.register(app)
    cli_report.register(app)
    cli_probe.register(app)
    cli_sweep.register(app)
    cli_tournament.register(app)
    _unwrap_helps(app)


def aligned(header: list[str], rows: list[list[str]], right: frozenset[int]) -> list[str]:
    """A plain-text table: each column as wide as its widest cell (`right`: the columns,
    by index, aligned right); the last column is not padded."""
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]

    def line(row: list[str]) -> str:
        cells = [
            cell.rjust(w) if i in right else (cell if i == len(row) - 1 else cell.ljust(w))
            for i, (cell, w) in enumerate(zip(row, widths, strict=True))
        ]
        return "  ".join(cells).rstrip()

    return [line(header), *map(line, rows)]


def unwrap(text: str) -> str:
    """A docstring's paragraphs as single lines (Rich wraps them to the terminal; the
    source's own line breaks would break each line a second time). A line that starts
    a list item or is indented keeps its break."""
    paragraphs = []
    for paragraph in inspect.cleandoc(text).split("\n\n"):
        lines = paragraph.splitlines()
        out = lines[:1]
        for line in lines[1:]:
            if line.startswith(("- ", "  ", "Example")):
                out.append(line)
            else:
                out[-1] += " " + line.strip()
        paragraphs.append("\n".join(out))
    return "\n\n".join(paragraphs)


def _unwrap_helps(group: typer.Typer) -> None:
    """Every command's and group's help, unwrapped (see `unwrap`)."""
    for command in group.registered_commands:
        text = command.help or inspect.getdoc(command.callback)
        if text:
            command.help = unwrap(text)
    for sub_group in group.registered_groups:
        if sub_group.typer_instance is not None:
            _unwrap_helps(sub_group.typer_instance)


def main(argv: list[str] | None = None) -> None:
    _register()
    try:  # Typer ≥ 0.24 carries its own copy of Click
        from typer._click import exceptions as click_errors
    except ImportError:  # pragma: no cover - older Typer on the real Click
        from click import exceptions as click_errors  # type: ignore[no-redef]

    from stackarena.platform.errors import ArtifactError, GridError, NoSpaceError, StoreError
    from stackarena.platform.ray_session import RayStartError

    try:
        code = app(args=argv, standalone_mode=False)
    except (UsageError, RayStartError, GridError, StoreError, ArtifactError) as error:
        typer.echo(f"error: {error}", err=True)
        sys.exit(2)
    except click_errors.UsageError as error:  # a mistyped command line: one line, not Click's box
        where = f"{error.ctx.command_path}: " if error.ctx is not None else ""
        typer.echo(f"error: {where}{error.format_message()}", err=True)
        sys.exit(2)
    except typer.Abort:
        typer.echo("error: interrupted", err=True)
        sys.exit(130)
    except NoSpaceError as error:
        typer.echo(f"error: {error.strerror}; free some space and rerun to resume", err=True)
        sys.exit(1)
    sys.exit(code if isinstance(code, int) else 0)
