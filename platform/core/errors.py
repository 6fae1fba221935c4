"""The errors every layer may raise: the bottom of StackArena's layers.

Each is told to the user in one line (the CLI exits 2), by kind:

- `ConfigError`: bad input — a command line's option, a study file's key, a config's
  field, a game's argument — naming what is at fault;
- `StoreError` (and `NoStoreError`): the store cannot be opened or used;
- `ArtifactError`: a file the store names is missing, damaged, or outside the root;
- `NoSpaceError`: the disk filled up (the CLI exits 1: free space and rerun).
"""

from __future__ import annotations

import stat
from pathlib import Path


class ConfigError(ValueError):
    """Bad input (one line for the user, naming the option, key or field at fault);
    `field` is the config field or game argument it concerns, where there is one."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class StoreError(Exception):
    """The store cannot be opened or used (one line for the user)."""


class NoStoreError(StoreError):
    """The database holds no StackArena store (yet): a reader's refusal, a writer's start."""


class ArtifactError(ValueError):
    """A file the store names (a trajectory, a checkpoint) is missing, damaged, or lies
    outside the root (one line for the user, naming the file)."""


class NoSpaceError(OSError):
    """The disk filled up while a file was written (nothing was replaced)."""


def regular_file(path: Path, what: str, max_bytes: int | None = None) -> Path:
    """`path` where it is a regular file (a symlink to one counts) of at most `max_bytes`;
    an `ArtifactError` in one line where it is a folder, a FIFO, a device or a socket (a
    read of which would fail or block) or is larger. A missing path passes: the caller
    says what its absence means."""
    try:
        mode = path.stat()
    except FileNotFoundError:
        return path
    except OSError as error:
        raise ArtifactError(f"{what} {path} cannot be read ({error.strerror})") from None
    if not stat.S_ISREG(mode.st_mode):
        kind = _kinds.get(stat.S_IFMT(mode.st_mode), "not a regular file")
        raise ArtifactError(f"{what} {path} is {kind}, not a regular file")
    if max_bytes is not None and mode.st_size > max_bytes:
        raise ArtifactError(
            f"{what} {path} holds {mode.st_size:,} bytes, more than the {max_bytes:,} expected"
        )
    return path


_kinds = {stat.S_IFDIR: "a folder", stat.S_IFIFO: "a FIFO", stat.S_IFCHR: "a device",
          stat.S_IFBLK: "a device", stat.S_IFSOCK: "a socket"}  # fmt: skip
