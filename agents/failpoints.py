"""Fail points: named places where a test can kill this process, to prove resumption.

`STACKARENA_FAILPOINT=NAME` (or `NAME@N`, the N-th time it is reached) makes the
process SIGKILL itself at `failpoint(NAME)`, exactly as a crash or an `kill -9` would;
with `STACKARENA_FAILPOINT_SIGNAL=INT`, it sends itself SIGINT instead, as Ctrl-C in its
terminal would (with Python's own handler, whatever the process inherited). Unset
(always, outside the fault tests), a fail point is one dictionary lookup.
"""

from __future__ import annotations

import os
import signal

_SPEC = os.environ.get("STACKARENA_FAILPOINT", "")
_NAME, _, _AT = _SPEC.partition("@")
_COUNT = int(_AT) if _AT.isdigit() else 1
_hits = {"n": 0}
_INTERRUPT = os.environ.get("STACKARENA_FAILPOINT_SIGNAL", "") == "INT"


def failpoint(name: str) -> None:
    if not _SPEC or name != _NAME:
        return
    _hits["n"] += 1
    if _hits["n"] < _COUNT:
        return
    if _INTERRUPT and _hits["n"] == _COUNT:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        os.kill(os.getpid(), signal.SIGINT)
    elif not _INTERRUPT:
        os.kill(os.getpid(), signal.SIGKILL)


def fires(name: str) -> bool:
    """For faults that are not kills: true once, the N-th time `name` is reached (as
    `failpoint`, `STACKARENA_FAILPOINT=NAME[@N]`). `train:nan` makes the last member of
    a population diverge (its critic's weights become NaN)."""
    if not _SPEC or name != _NAME:
        return False
    _hits["n"] += 1
    return _hits["n"] == _COUNT
