"""The errors every layer may raise: the bottom of StackArena's layers.

Each is told to the user in one line (the CLI exits 2), by kind:

- `ConfigError`: bad input — a command line's option, a study file's key, a config's
  field, a game's argument — naming what is at fault;
- `StoreError` (and `NoStoreError`): the store cannot be opened or used;
- `ArtifactError`: a file the store names is missing, damaged, or outside the root;
- `NoSpaceError`: the disk filled up (the CLI exits 1: free space and rerun).
"""

from __future__ import annotations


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
