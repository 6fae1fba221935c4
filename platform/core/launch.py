"""Where work runs, checked before anything is written: the root and its store, the
torch device, the Ray cluster and what each task asks it for. Every entry point (the CLI,
a study, the Python API) calls these before it trains or plays."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

from stackarena.platform.core.errors import ConfigError, StoreError
from stackarena.platform.core.ray_session import (
    Placement,
    check_address,
    probe_cluster,
    reap_stale_sessions,
)
from stackarena.platform.core.store import (
    ROOT_LAYOUT,
    can_create_in,
    check_url,
    confined,
    default_url,
)
from stackarena.platform.core.values import parse_assignments


def placement_from(gpus: float | None, resources: list[str] | None, device: str) -> Placement:
    """What each task asks Ray for, checked."""
    share = (1.0 if device.startswith("cuda") else 0.0) if gpus is None else gpus
    if not math.isfinite(share) or share < 0:
        raise ConfigError(f"--gpus-per-task must be a number ≥ 0, got {gpus}")
    amounts = []
    for key, raw in parse_assignments(resources or [], "--task-resource").items():
        try:
            amount = float(raw)
        except ValueError:
            amount = float("nan")
        if not math.isfinite(amount) or amount <= 0:
            raise ConfigError(f"--task-resource {key}: {raw!r} is not a positive amount")
        amounts.append((key, amount))
    return Placement(share, tuple(amounts))


def check_workers(workers: int, device: str, address: str | None, no_ray: bool) -> None:
    """How many tasks run at once, and on what device (the cluster's GPUs, on a cluster)."""
    if workers < 1:
        raise ConfigError(f"--workers must be ≥ 1, got {workers}")
    check_device(device, None if no_ray else address)


def check_cluster_first(address: str | None, device: str, no_ray: bool) -> None:
    """Before anything is written: a cluster that can be reached, runs this code on every
    node and, for --device cuda, has a GPU."""
    if no_ray:
        return
    check_address(address)
    if address is not None:
        probe_cluster(address, need_gpu=device.startswith("cuda"), stay=True)


def check_device(device: str, address: str | None = None) -> None:
    """Refuse a device that is not cpu or cuda[:N], or CUDA where torch sees none (on a
    cluster, Ray's GPUs are checked instead: the driver itself may have none)."""
    if device != "cpu" and device != "cuda" and not device.startswith("cuda:"):
        raise ConfigError(f"--device must be cpu or cuda, got {device!r}")
    if device.startswith("cuda") and address is None:
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"--device {device}: no CUDA device is visible here")


def check_root(root: Path) -> None:
    """Refuse a root that exists as a file, cannot be created or written, or whose
    layout (the store, runs, tournaments, reports, tensorboard) leads out of it."""
    if root.exists() and not root.is_dir():
        raise ConfigError(f"--root {root} is not a directory")
    if not can_create_in(root):
        raise ConfigError(f"--root {root} is not writable")
    for name in ROOT_LAYOUT:
        confined(root, name)


def existing_store(root: Path, db: str | None) -> str:
    """The URL of a store that must exist already (for commands that only read it)."""
    if db is None and not (root / "arena.db").exists():
        raise StoreError(f"no store under {root} (run a sweep first, or pass --root/--db)")
    return resolve_store(root, db)


def resolve_store(root: Path, db: str | None) -> str:
    """The store's URL, once the root can be written and the database reached. Every
    command that opens a store first ends the local Ray processes of drivers that were
    killed (a rerun with nothing left to train never starts Ray, so would never reap)."""
    reap_stale_sessions()
    check_root(root)
    url = db or default_url(root)
    check_url(url, must_exist=db is not None)
    probe_root(root)
    return url


def probe_root(root: Path) -> None:
    """Make the root and write a file in it (then remove it): a root that cannot hold a
    run's files is refused here, in one line, before the store is touched."""
    import tempfile

    made = not root.exists()
    try:
        root.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=root):
            pass
    except OSError as error:
        if made:
            with contextlib.suppress(OSError):
                root.rmdir()
        raise ConfigError(
            f"--root {root}: cannot write there ({error.strerror or error})"
        ) from None
