"""A sweep or a pre-training from what a user asks for to a checked request: the options
of how it runs, the starting pair of `--init`, the store, and the grid the store already
holds under its name. The CLI's commands and a study's steps both come through here."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from sqlalchemy import inspect, select
from sqlalchemy.orm import Session

from stackarena.agents.config import PRETRAIN_RESPONSE, algorithm, algorithms
from stackarena.envs import spec
from stackarena.platform.core.errors import ConfigError
from stackarena.platform.core.launch import (
    check_cluster_first,
    check_workers,
    existing_store,
    resolve_store,
)
from stackarena.platform.core.lease import check_free
from stackarena.platform.core.ray_session import Placement
from stackarena.platform.core.store import NoStoreError, Sweep, open_store
from stackarena.platform.core.values import check_name
from stackarena.platform.experiments.grid import Grid, check_overrides, merge_grids, runs
from stackarena.platform.experiments.pretrain import PretrainRequest, pretrained_pair, stage_specs
from stackarena.platform.experiments.sweep import SweepOutcome, SweepRequest, grid_conflict


def check_running(
    workers: int,
    pack: int | None,
    checkpoint_minutes: float,
    device: str,
    address: str | None,
    no_ray: bool,
) -> None:
    """How the runs are trained (workers, packing, checkpoints, device, cluster)."""
    check_workers(workers, device, address, no_ray)
    if pack is not None and pack < 1:
        raise ConfigError(f"--pack must be ≥ 1, got {pack}")
    if not checkpoint_minutes >= 0 or checkpoint_minutes == float("inf"):
        raise ConfigError(f"--checkpoint-minutes must be ≥ 0, got {checkpoint_minutes}")
    check_cluster_first(address, device, no_ray)


def starting_pair(grid: Grid, init: str | None, root: Path, db: str | None) -> Grid:
    """`grid` with every run starting from pre-training `init`'s final pair (and no
    random warm-up), read from the store; `grid` itself without `init`."""
    if init is None:
        return grid
    if not all(algorithm(a).starts_from_pair for a in grid.algos):
        takes = ", ".join(a for a in algorithms() if algorithm(a).starts_from_pair)
        raise ConfigError(f"--init: pre-trained pairs start {takes} runs only")
    path, sha = pretrained_pair(existing_store(root, db), init, grid.env_id)
    overrides = {"warmup_steps": 0, **grid.overrides, "init": path, "init_sha256": sha}
    return dataclasses.replace(grid, overrides=overrides)


def check_grid(url: str, name: str, grid: Grid) -> Grid:
    """The grid to train: `grid`, with the seed scheme of the sweep the store holds under
    `name`. Refuse a change to what that sweep's runs share, or a sweep another driver is
    running (reading only)."""
    try:
        engine = open_store(url, create=False)
    except NoStoreError:
        return grid  # a new store: no sweep yet
    try:
        with Session(engine) as session:
            stored = session.scalar(select(Sweep.grid).where(Sweep.name == name))
        if "leases" in inspect(engine).get_table_names():
            check_free(engine, f"sweep:{name}", f"sweep {name!r}")
    finally:
        engine.dispose()
    if stored is None:
        return grid
    if "pretrain" in stored or "exploit_of" in stored or "algos" not in stored:
        raise ConfigError(grid_conflict(name, stored))
    try:
        merge_grids(stored, grid)
    except ConfigError as error:
        raise ConfigError(grid_conflict(name, stored, str(error))) from None
    return dataclasses.replace(grid, seed_scheme=stored["seed_scheme"])


def sweep_request(
    grid: Grid,
    name: str,
    root: Path,
    db: str | None = None,
    *,
    init: str | None = None,
    workers: int = 2,
    address: str | None = None,
    device: str = "cpu",
    no_ray: bool = False,
    checkpoint_minutes: float = 5.0,
    placement: Placement | None = None,
    pack: int | None = None,
    command: str = "",
) -> SweepRequest:
    """The request `run_sweep` trains, every part checked before anything is written
    (ConfigError, StoreError, RayStartError; UnknownEnvError for the game)."""
    check_running(workers, pack, checkpoint_minutes, device, address, no_ray)
    grid = starting_pair(grid, init, root, db)
    url = resolve_store(root, db)
    grid = check_grid(url, name, grid)
    return SweepRequest(
        grid,
        name,
        root,
        url,
        workers,
        address,
        device,
        command,
        checkpoint_seconds=checkpoint_minutes * 60 if checkpoint_minutes > 0 else None,
        placement=placement or Placement(),
        pack=pack,
    )


def announce(request: SweepRequest) -> str:
    """What a sweep is about to train, in one line."""
    grid, count = request.grid, len(runs(request.grid, request.name, request.device))
    return (
        f"sweep {request.name}: {count} runs ({len(grid.settings())} settings × "
        f"{grid.seeds} seeds) on {spec(grid.env_id).id}, store {request.db_url}"
    )


def summary(name: str, outcome: SweepOutcome) -> list[tuple[str, bool]]:
    """What a sweep did, line by line, each with whether it goes to standard error (the
    failed runs) rather than standard output (the result)."""
    return [
        (f"sweep {name}: {outcome.done} runs trained, {outcome.skipped} already done, "
         f"{outcome.failed} failed in {outcome.seconds:.1f}s", False),
        *((f"  run {key[:12]} failed: {reason}", True) for key, reason in outcome.failures.items()),
    ]  # fmt: skip


def pretrain_request(
    game: str,
    name: str | None,
    root: Path,
    db: str | None = None,
    *,
    rounds: int = 2,
    steps: int = 20_000,
    overrides: dict[str, Any] | None = None,
    device: str = "cpu",
    command: str = "",
) -> PretrainRequest:
    """The request `run_pretrain` trains, every part checked before anything is written.
    `name` None: pretrain-<game>."""
    env_spec = spec(game)
    if rounds < 1:
        raise ConfigError(f"--rounds must be ≥ 1, got {rounds}")
    if steps < 1:
        raise ConfigError(f"--steps must be ≥ 1, got {steps}")
    values = check_overrides(overrides or {}, (PRETRAIN_RESPONSE.algo,))
    request = PretrainRequest(
        env_spec.id,
        check_name(name if name is not None else f"pretrain-{env_spec.short_name}"),
        root,
        "",
        rounds,
        steps,
        tuple(values.items()),
        device,
        command,
    )
    stage_specs(request)  # checks the configs before anything is written
    return dataclasses.replace(request, db_url=resolve_store(root, db))


def pretrain_summary(request: PretrainRequest, path: str, sha: str) -> str:
    return (
        f"pretrain {request.name}: {2 * request.rounds} stages done; final pair {path} "
        f"(sha256 {sha[:12]}); use it with: platform sweep {spec(request.env_id).short_name} "
        f"--init {request.name}"
    )
