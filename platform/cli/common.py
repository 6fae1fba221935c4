"""What the command modules share: the error of bad input and the text helpers."""

from __future__ import annotations

import inspect
import os
from pathlib import Path

from stackarena.platform.core.errors import ConfigError

# The groups of `platform --help`, in the order a newcomer needs them.
START = "Start here"
LOOK = "Look at results"
MORE = "More"


class UsageError(Exception):
    """Bad input: reported as one line on stderr with exit code 2."""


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


def out_folder(path: Path | None) -> Path | None:
    """`--out FOLDER`, checked before any work: an existing file there, a missing parent
    or an unwritable place is a ConfigError (None: the command's default folder)."""
    if path is None:
        return None
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--out {path} is a file; give a folder")
    _writable_parent(path if path.is_dir() else path.parent, path)
    return path


def out_file(path: Path) -> Path:
    """`--out FILE`, checked before any work: its folder must exist and be writable, and
    the path must not be a folder."""
    if path.is_dir():
        raise ConfigError(f"--out {path} is a folder; give a file name")
    _writable_parent(path.parent, path)
    return path


def _writable_parent(folder: Path, path: Path) -> None:
    if not folder.is_dir():
        raise ConfigError(f"--out {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {path}: the folder {folder} is not writable")
