"""The errors every layer may raise: the bottom of StackArena's layers.

`GridError` is bad input, told to the user in one line (the CLI exits 2); it names the
option or field at fault in its message.
"""

from __future__ import annotations


class GridError(ValueError):
    """Bad input (one line for the user, naming the option or field)."""


class NoSpaceError(OSError):
    """The disk filled up while a file was written (nothing was replaced)."""
