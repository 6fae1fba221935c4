"""Pre-training by iterated best response (the fencing game's starting pair).

Stages alternate the players: each trains its actor with MADDPG against the other,
frozen, starting from the previous stage's pair (`rounds` best responses per player;
the paper: 10⁴ random steps per stage, lr 8e-4, batch 100). Stages are stored as the
runs of a sweep named after the pre-training, run one after another in-process, and
resume like any run. `platform sweep ENV --init NAME` starts every run from the pair
of the last stage.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from stackarena.agents.config import PRETRAIN_RESPONSE, default_config
from stackarena.envs import make
from stackarena.platform.core.driver import holding
from stackarena.platform.core.progress import Progress
from stackarena.platform.core.store import Checkpoint, Run, Sweep, open_store
from stackarena.platform.experiments.grid import (
    ConfigError,
    RunSpec,
    Setting,
    derive_seed,
    single_grid_json,
)
from stackarena.platform.experiments.sweep import (
    Driver,
    SweepRequest,
    attach_files,
    register_sweep,
    run_dir_of,
    run_folder,
    sweep_lease,
)
from stackarena.platform.experiments.worker import execute_run


@dataclass(frozen=True)
class PretrainRequest:
    env_id: str
    name: str
    root: Path
    db_url: str
    rounds: int = 2
    steps: int = 20_000
    overrides: tuple[tuple[str, Any], ...] = ()
    device: str = "cpu"
    command: str = ""

    def grid(self) -> Any:
        """A grid-like value for the sweep row (what identifies this pre-training)."""
        return _PretrainGrid(self.env_id, self.rounds, self.steps, dict(self.overrides))


@dataclass(frozen=True)
class _PretrainGrid:
    env_id: str
    rounds: int
    steps: int
    overrides: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return single_grid_json(
            self.env_id,
            self.steps,
            self.overrides,
            PRETRAIN_RESPONSE.algo,
            pretrain=True,
            rounds=self.rounds,
        )


def stage_specs(request: PretrainRequest) -> list[RunSpec]:
    """The stages in order; each starts from the previous stage's final actors."""
    agents = make(request.env_id).possible_agents
    specs: list[RunSpec] = []
    previous: RunSpec | None = None
    for stage in range(2 * request.rounds):
        player = stage % 2
        init = ""
        if previous is not None:
            folder = run_folder(request.name, previous.key)
            init = str(folder / f"actors-{request.steps:09d}.pt")
        values = {
            **PRETRAIN_RESPONSE.values,
            **dict(request.overrides),
            "steps": request.steps,
            "train_only": player,
            "init": init,
            "device": request.device,
            "seed": derive_seed(request.name, "pretrain", stage),
        }
        try:
            config = default_config(request.env_id, PRETRAIN_RESPONSE.algo, **values)
        except (TypeError, ValueError) as error:
            raise ConfigError(str(error), getattr(error, "field", None)) from None
        setting = Setting(f"pretrain-{stage // 2 + 1}-{agents[player]}")
        spec = RunSpec(setting, stage, config, request.env_id)
        specs.append(spec)
        previous = spec
    return specs


def run_pretrain(request: PretrainRequest, progress: Progress | None = None) -> tuple[str, str]:
    """Train the stages not done yet; return the final pair's (path, sha256)."""
    specs = stage_specs(request)
    request.root.mkdir(parents=True, exist_ok=True)
    with holding(request.db_url, sweep_lease(request.name, "pre-training")) as engine:
        return _drive_pretrain(request, engine, specs, progress)


def _drive_pretrain(
    request: PretrainRequest, engine: Engine, specs: list[RunSpec], progress: Progress | None
) -> tuple[str, str]:
    as_sweep = SweepRequest(
        request.grid(),
        request.name,
        request.root,
        request.db_url,
        command=request.command,
        device=request.device,
    )
    with Session(engine) as session, session.begin():
        sweep_id = register_sweep(session, as_sweep, specs).id
    progress = progress or Progress(quiet=True)
    progress.begin(
        total=len(specs), done=0, steps_per_run=request.steps, keys=[s.key for s in specs]
    )
    driver = Driver(engine, sweep_id, progress, root=request.root)
    previous_sha = ""
    for spec in specs:
        with Session(engine) as session:
            run = session.scalar(select(Run).where(Run.sweep_id == sweep_id, Run.key == spec.key))
            assert run is not None
            if run.status == "done":
                previous_sha = _last_checkpoint(session, run.id)[1]
                progress.finish(spec.key, ok=True)
                continue
            job = driver.start(run, run_dir_of(request.root, request.name, spec.key))
        if getattr(spec.config, "init", ""):
            job["config"] = {**job["config"], "init_sha256": previous_sha}
        run_dir = run_dir_of(request.root, request.name, spec.key)
        job["run_dir"] = str(run_dir.relative_to(request.root))
        attach_files(job, request.root, run_dir)
        try:
            result = execute_run(job, driver.handle)
        except Exception as error:
            driver.finish(spec.key, None, str(error))
            raise
        driver.finish(spec.key, result, None)
        with Session(engine) as session:
            previous_sha = _last_checkpoint(session, run.id)[1]
    with Session(engine) as session:
        last_run = session.scalar(
            select(Run).where(Run.sweep_id == sweep_id, Run.key == specs[-1].key)
        )
        assert last_run is not None
        path, sha = _last_checkpoint(session, last_run.id)
    progress.end()
    return path, sha


def _last_checkpoint(session: Session, run_id: int) -> tuple[str, str]:
    row = session.scalar(
        select(Checkpoint)
        .where(Checkpoint.run_id == run_id)
        .order_by(Checkpoint.step.desc())
        .limit(1)
    )
    if row is None:
        raise ConfigError("a finished pre-training stage has no checkpoint")
    return row.path, row.sha256


def pretrained_pair(db_url: str, name: str, env_id: str) -> tuple[str, str]:
    """The final pair of a finished pre-training, for `platform sweep --init NAME`."""
    engine = open_store(db_url, create=False)
    try:
        with Session(engine) as session:
            sweep = session.scalar(select(Sweep).where(Sweep.name == name))
            if sweep is None or not sweep.grid.get("pretrain"):
                raise ConfigError(f"--init: no pre-training named {name!r} (platform pretrain ENV)")
            if sweep.env_id != env_id:
                raise ConfigError(
                    f"--init: pre-training {name!r} is on {sweep.env_id}, not {env_id}"
                )
            runs = sorted(sweep.runs, key=lambda r: r.seed_index)
            if not runs or any(r.status != "done" for r in runs):
                raise ConfigError(f"--init: pre-training {name!r} has not finished; rerun it")
            return _last_checkpoint(session, runs[-1].id)
    finally:
        engine.dispose()
