"""Values of the command line and of study files, parsed and checked where every layer
can reach them: lists of numbers, KEY=VALUE pairs and names that become file names."""

from __future__ import annotations

import math
import re

from stackarena.platform.core.errors import ConfigError

_NUMBER = re.compile(r"[0-9]+(\.[0-9]*)?([eE][+-]?[0-9]+)?|\.[0-9]+([eE][+-]?[0-9]+)?")


def parse_number_list(text: str, what: str, integer: bool = False) -> list[float]:
    """'50,500,1000' → [50.0, 500.0, 1000.0]; ASCII digits only, finite, ≥ 0, no repeats."""
    items = text.split(",")
    values: list[float] = []
    for item in items:
        item = item.strip()
        if not item:
            raise ConfigError(f"{what}: empty entry in {text!r}")
        if not item.isascii() or not _NUMBER.fullmatch(item):
            raise ConfigError(f"{what}: {item!r} is not a non-negative number (ASCII digits)")
        value = float(item)
        if not math.isfinite(value):
            raise ConfigError(f"{what}: {item!r} is not finite")
        if integer and value != int(value):
            raise ConfigError(f"{what}: {item!r} is not an integer")
        if value in values:
            raise ConfigError(f"{what}: {item!r} appears twice")
        values.append(value)
    return values


def parse_assignments(pairs: list[str], what: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{what}: expected KEY=VALUE, got {pair!r}")
        out[key.strip()] = value.strip()
    return out


NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")


def check_name(name: str, what: str = "--name") -> str:
    """Refuse a name that could leave the root or be no file name: letters, digits,
    '.', '_' and '-', at most 100 characters, not starting with a punctuation mark."""
    if not NAME.fullmatch(name):
        shown = name if len(name) <= 40 else name[:40] + "…"
        raise ConfigError(
            f"{what}: {shown!r} is not a valid name (letters, digits, '.', '_', '-'; "
            "at most 100 characters; starting with a letter or digit)"
        )
    return name
