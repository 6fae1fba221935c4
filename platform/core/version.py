"""Which code this is: the installed version and a hash of the code itself, so that a
sweep, a report or a cluster node can say what ran wherever it was installed from (a
wheel has no git history; a source checkout may have local changes)."""

from __future__ import annotations

import functools
import hashlib
import importlib.util
from importlib.metadata import version
from pathlib import Path

SUBPACKAGES = ("agents", "envs", "platform", "reports", "tournaments")


@functools.cache
def code_fingerprint() -> tuple[str, str]:
    """The installed StackArena version and a sha256 of its code and game files."""
    digest = hashlib.sha256()
    for sub in SUBPACKAGES:
        spec = importlib.util.find_spec(f"stackarena.{sub}")
        folders = list(spec.submodule_search_locations or []) if spec else []
        for folder in folders:
            for path in sorted(Path(folder).rglob("*")):
                if path.suffix in (".py", ".xml") and "__pycache__" not in path.parts:
                    digest.update(f"{sub}/{path.relative_to(folder)}".encode())
                    digest.update(path.read_bytes())
    return version("stackarena"), digest.hexdigest()


def code_version() -> str:
    """`stackarena VERSION code HASH12`: the version and the code's own hash, the same
    for a wheel and for the source checkout it was built from."""
    installed, digest = code_fingerprint()
    return f"stackarena {installed} code {digest[:12]}"
