"""Checkpoint files: written atomically, read without executing code."""

from __future__ import annotations

import errno
import hashlib
import io
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from stackarena.agents.failpoints import failpoint
from stackarena.platform.core.errors import NoSpaceError, regular_file

FORMAT = 1


class CorruptCheckpointError(ValueError):
    pass


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> str:
    """Write `payload` to `path` (serialized in memory, then temp file, fsync,
    os.replace); return its sha256. A full disk is a `NoSpaceError` that says so, and
    leaves any older file at `path` as it was."""
    path = Path(path)
    buffer = io.BytesIO()
    torch.save({"format": FORMAT, **payload}, buffer)
    data = buffer.getbuffer()
    write_atomic(path, data)
    return hashlib.sha256(data).hexdigest()


def load_checkpoint(
    path: str | Path, sha256: str | None = None, data: bytes | None = None
) -> dict[str, Any]:
    """Read a checkpoint with `weights_only=True` from `path`, or from `data` (its bytes,
    sent from another node; `path` then only names it); check its hash when one is given."""
    path = Path(path)
    if data is None:
        data = regular_file(path, "checkpoint").read_bytes()
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise CorruptCheckpointError(f"checkpoint {path} does not match its sha256")
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as error:  # truncated, not a torch file, or holding code
        raise CorruptCheckpointError(f"cannot read checkpoint {path}: {error}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CorruptCheckpointError(f"{path} is not a StackArena checkpoint")
    return payload


def write_atomic(path: Path, data: bytes | memoryview) -> None:
    """Write `data` to `path`: temp file, fsync, os.replace (a full disk: NoSpaceError)."""
    tmp: str | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        failpoint("checkpoint:written")  # the temp file is whole, the old file still there
        os.replace(tmp, path)
    except BaseException as error:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        if isinstance(error, OSError) and error.errno == errno.ENOSPC:
            raise NoSpaceError(errno.ENOSPC, f"no space left on device writing {path}") from None
        raise


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
