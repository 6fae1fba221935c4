"""Running a sweep: the driver, its Ray workers, and the sequential fallback.

The driver writes the store; workers train and send it their records: progress now
and then (for the live view), and at each checkpoint the checkpoint with the metrics
logged since the last one, which the driver writes in one transaction. A run resumes
from the state of its last stored checkpoint, so the store and the run directory never
disagree about what was done.
"""

from __future__ import annotations

import json
import math
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import delete, insert, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from stackarena.agents.checkpoint import (
    CorruptCheckpointError,
    load_checkpoint,
    sha256_file,
    write_atomic,
)
from stackarena.agents.config import population_key
from stackarena.agents.failpoints import failpoint
from stackarena.agents.run_files import KEEP_STATES, critic_from_state, state_files
from stackarena.platform.core.driver import Workers, holding, run_tasks
from stackarena.platform.core.errors import regular_file
from stackarena.platform.core.progress import Progress
from stackarena.platform.core.ray_session import Placement
from stackarena.platform.core.store import (
    Checkpoint,
    Metric,
    Run,
    Sweep,
    confined,
    utcnow,
)
from stackarena.platform.core.version import code_version
from stackarena.platform.experiments.grid import ConfigError, Grid, RunSpec, merge_grids, runs
from stackarena.platform.experiments.worker import execute_pack


@dataclass(frozen=True)
class SweepRequest:
    grid: Grid
    name: str
    root: Path
    db_url: str
    workers: int = 1
    address: str | None = None
    device: str = "cpu"
    command: str = ""
    checkpoint_seconds: float | None = 300.0  # also checkpoint after this much wall time
    pack: int | None = None  # runs of one setting per task (a population); None: automatic
    placement: Placement = field(default_factory=Placement)  # what each task asks Ray for


@dataclass
class SweepOutcome:
    sweep_id: int
    done: int
    failed: int
    skipped: int
    seconds: float
    failures: dict[str, str] = field(default_factory=dict)


# Worker side ------------------------------------------------------------------------
def run_folder(sweep: str, run_key: str) -> Path:
    """Where a run keeps its files, relative to the root."""
    return Path("runs") / sweep / run_key[:16]


def run_dir_of(root: Path, sweep: str, run_key: str) -> Path:
    """A run's folder under `root` (refused if a symlink leads it out of the root)."""
    return confined(root, run_folder(sweep, run_key))


def register_sweep(session: Session, request: SweepRequest, specs: list[RunSpec]) -> Sweep:
    """The sweep row with its runs; refuse a name reused with another grid."""
    grid_json = request.grid.to_json()
    sweep = session.scalar(select(Sweep).where(Sweep.name == request.name))
    if sweep is None:
        sweep = Sweep(
            name=request.name,
            env_id=request.grid.env_id,
            grid=grid_json,
            command=request.command,
            code_version=code_version(),
        )
        session.add(sweep)
        session.flush()
    elif isinstance(request.grid, Grid):  # a grid grows; what its runs share stays
        try:
            sweep.grid = merge_grids(sweep.grid, request.grid).to_json()
        except ConfigError as error:
            raise ConfigError(grid_conflict(request.name, sweep.grid, str(error))) from None
    elif sweep.grid != grid_json:
        raise ConfigError(grid_conflict(request.name, sweep.grid))
    known = {run.key for run in sweep.runs}
    for spec in specs:
        if spec.key not in known:
            s = spec.setting
            run = Run(
                sweep_id=sweep.id,
                key=spec.key,
                setting=s.name,
                algo=s.algo,
                leader=s.leader,
                lam=s.lam,
                seed_index=spec.seed_index,
                seed=spec.config.seed,
                config=spec.config.to_dict(),
            )
            session.add(run)
            adopt_finished(session, run)
    session.flush()
    return sweep


def adopt_finished(session: Session, run: Run) -> Run | None:
    """Give a new run the training of a finished run with its key in another sweep of the
    store, if there is one: the same resolved config trains the same run (seeded, and
    bit-identical on resume), so a baseline that two sweeps share is trained once. The
    run is marked done with the other's steps, time, checkpoints (the same files) and
    metrics; returns the run adopted from (None: the run trains)."""
    done = session.scalars(
        select(Run)
        .where(Run.key == run.key, Run.status == "done", Run.sweep_id != run.sweep_id)
        .order_by(Run.id)
    ).first()
    if done is None:
        return None
    session.flush()  # the new run's id
    run.status, run.steps_done, run.attempts = "done", done.steps_done, done.attempts
    run.seconds, run.started, run.finished = done.seconds, done.started, done.finished
    for c in done.checkpoints:
        session.add(
            Checkpoint(run_id=run.id, step=c.step, path=c.path, sha256=c.sha256,
                       state_sha256=c.state_sha256, roles=list(c.roles))
        )  # fmt: skip
    metrics = session.execute(
        select(Metric.step, Metric.name, Metric.value).where(Metric.run_id == done.id)
    ).all()
    if metrics:
        rows = [{"run_id": run.id, "step": s, "name": n, "value": v} for s, n, v in metrics]
        session.execute(insert(Metric), rows)
    return done


def grid_conflict(name: str, stored: dict[str, Any], difference: str = "") -> str:
    what = (
        f"differs in what its runs share ({difference})"
        if difference
        else (f"exists with another grid ({describe(stored)})")
    )
    return (
        f"sweep {name!r} {what}; rerun it with that grid to resume or grow it (more seeds, "
        f"settings or axis values), or give the new grid a new name with --name (e.g. "
        f"--name {name}-2)"
    )


def describe(grid: dict[str, Any]) -> str:
    return (
        f"{grid['env_id']}, algos {','.join(grid['algos'])}, leaders "
        f"{','.join(map(str, grid['leaders']))}, lambdas "
        f"{','.join(f'{x:g}' for x in grid['lambdas'])}, {grid['seeds']} seeds, "
        f"{grid['steps']} steps"
    )


class TensorBoardMirror:
    """Every metric the driver stores, also written as TensorBoard event files:
    `<dir>/<setting>/seed<k>`, one run per seed grouped by setting, so that
    `tensorboard --logdir ROOT/tensorboard` shows a running sweep's curves; each run's
    resolved config is its hyperparameters (the HPARAMS tab, against its episode score)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.writers: dict[str, Any] = {}

    def add(self, key: str, run: Run, metrics: list[tuple[int, str, float]]) -> None:
        if key not in self.writers:
            from torch.utils.tensorboard import SummaryWriter

            logdir = self.folder / run.setting / f"seed{run.seed_index}"
            self.writers[key] = SummaryWriter(log_dir=str(logdir), max_queue=1000)
            self._hparams(self.writers[key], run)
        writer = self.writers[key]
        for step, name, value in metrics:
            writer.add_scalar(name, value, step)
        writer.flush()

    @staticmethod
    def _hparams(writer: Any, run: Run) -> None:
        """The run's config as hyperparameters, in the run's own event file (not the
        new folder `SummaryWriter.add_hparams` makes)."""
        from torch.utils.tensorboard.summary import hparams

        values = {
            k: v if isinstance(v, (bool, int, float, str)) else json.dumps(v)
            for k, v in run.config.items()
            if v is not None
        }
        values |= {"setting": run.setting, "seed_index": run.seed_index}
        file_writer = writer._get_file_writer()
        for summary in hparams(values, {"episode/score": 0.0}):
            file_writer.add_summary(summary)

    def close(self, key: str | None = None) -> None:
        for k in [key] if key is not None else list(self.writers):
            writer = self.writers.pop(k, None)
            if writer is not None:
                writer.close()


class Driver:
    """The single writer of the store during a sweep."""

    def __init__(
        self,
        engine: Engine,
        sweep_id: int,
        progress: Progress,
        tensorboard: TensorBoardMirror | None = None,
        root: Path | None = None,
    ) -> None:
        self.engine = engine
        self.sweep_id = sweep_id
        self.progress = progress
        self.tensorboard = tensorboard
        self.root = root  # where the driver writes the runs' files (their only writer)
        self.run_ids: dict[str, int] = {}
        self.run_steps: dict[str, int] = {}  # each started run's last step

    def handle(self, kind: str, record: dict[str, Any]) -> int | None:
        """Write one worker record; return the checkpoint step now stored."""
        run_id = self.run_ids[record["key"]]
        if kind == "checkpoint" and "actors_bytes" in record:
            self._write_files(record)
        if kind == "progress":  # the step a run reports between checkpoints, for `runs`
            with Session(self.engine) as session, session.begin():
                session.get_one(Run, run_id).steps_done = record["step"]
            self.progress.step(record["key"], record["step"])
            return None
        with Session(self.engine) as session, session.begin():
            run = session.get_one(Run, run_id)
            session.add(
                Checkpoint(
                    run_id=run_id,
                    step=record["step"],
                    path=record["path"],
                    sha256=record["sha256"],
                    state_sha256=record.get("state_sha256"),
                    roles=record["roles"],
                )
            )
            session.add_all(
                Metric(run_id=run_id, step=s, name=n, value=v) for s, n, v in record["metrics"]
            )
            run.steps_done = record["step"]
            run.seconds += float(record.get("seconds", 0.0))  # every attempt's time counts
            if self.tensorboard is not None:
                self.tensorboard.add(record["key"], run, record["metrics"])
        failpoint("sweep:committed")
        self.progress.step(record["key"], record["step"])
        return int(record["step"])

    def _write_files(self, record: dict[str, Any]) -> None:
        """The checkpoint's actors and state files under the root, checked against their
        sha256; then the states before the last KEEP_STATES are removed."""
        import hashlib

        assert self.root is not None, "a driver that receives files needs a root"
        actors = confined(self.root, record["path"])
        state = actors.with_name(f"state-{record['step']:09d}.pt")
        for path, data, sha in (
            (actors, record.pop("actors_bytes"), record["sha256"]),
            (state, record.pop("state_bytes"), record["state_sha256"]),
        ):
            if hashlib.sha256(data).hexdigest() != sha:
                raise CorruptStateError(f"{path.name} arrived damaged (sha256 mismatch)")
            write_atomic(path, data)
        if record["step"] >= self.run_steps.get(record["key"], math.inf):
            # the run's last step: its final critic, weights only, beside its actors
            critic_from_state(state, record["state_sha256"])
        for old in state_files(actors.parent)[:-KEEP_STATES]:
            old.unlink(missing_ok=True)

    def start(self, run: Run, run_dir: Path | None = None) -> dict[str, Any]:
        """Mark `run` running and return its job; drop records past its last checkpoint.

        The state file of that checkpoint is checked against its stored sha256 (when
        `run_dir` is given): a corrupt one fails the run (CorruptStateError) and drops
        the checkpoints from it on, so that a rerun resumes from the last good state,
        or from the start."""
        with Session(self.engine) as session, session.begin():
            run = session.get_one(Run, run.id)
            self.run_ids[run.key] = run.id
            self.run_steps[run.key] = int(run.config.get("steps", 0))
            checkpoints = session.scalars(
                select(Checkpoint)
                .where(Checkpoint.run_id == run.id)
                .order_by(Checkpoint.step.desc())
            ).all()
            last = checkpoints[0] if checkpoints else None
            corrupt: str | None = None
            if last is not None and last.state_sha256 and run_dir is not None:
                problem = _state_problem(run_dir, last.step, last.state_sha256)
                if problem is not None:
                    good = next(
                        (
                            c
                            for c in checkpoints[1:]
                            if c.state_sha256
                            and _state_problem(run_dir, c.step, c.state_sha256) is None
                        ),
                        None,
                    )
                    keep = good.step if good is not None else -1
                    for c in checkpoints:
                        if c.step > keep:
                            session.delete(c)
                    session.execute(
                        delete(Metric).where(Metric.run_id == run.id, Metric.step > keep)
                    )
                    reason = (
                        f"{problem}; the run is marked failed and a rerun resumes it from "
                        f"step {max(keep, 0)}"
                        + (" (the last good state)" if good is not None else " (the start)")
                    )
                    run.status, run.error, run.steps_done = "failed", reason, max(keep, 0)
                    corrupt = reason  # raised once this transaction has committed
            if corrupt is None:
                return self._begin(session, run, last)
        raise CorruptStateError(corrupt)

    def _begin(self, session: Session, run: Run, last: Checkpoint | None) -> dict[str, Any]:
        """Drop metrics past the last checkpoint; the job that resumes from it."""
        cutoff = last.step if last is not None else -1
        session.execute(delete(Metric).where(Metric.run_id == run.id, Metric.step > cutoff))
        run.status, run.started, run.steps_done = "running", utcnow(), max(cutoff, 0)
        run.attempts += 1
        return {
            "key": run.key,
            "config": run.config,
            "resume_step": last.step if last is not None else None,
            "resume_sha256": last.state_sha256 if last is not None else None,
            "env_id": run.sweep.env_id,
        }

    def rewind(self, job: dict[str, Any], step: int | None, root: Path) -> dict[str, Any] | None:
        """A started run's job moved back to its checkpoint at `step` (None: the start),
        dropping the checkpoints and metrics it stored after; None where that state file
        is gone."""
        run_dir = confined(root, job["run_dir"])
        if step is not None and not (run_dir / f"state-{step:09d}.pt").is_file():
            return None
        cutoff = -1 if step is None else step
        with Session(self.engine) as session, session.begin():
            run_id = self.run_ids[job["key"]]
            kept = session.scalar(
                select(Checkpoint).where(Checkpoint.run_id == run_id, Checkpoint.step == step)
            )
            if step is not None and kept is None:
                return None
            session.execute(
                delete(Checkpoint).where(Checkpoint.run_id == run_id, Checkpoint.step > cutoff)
            )
            session.execute(delete(Metric).where(Metric.run_id == run_id, Metric.step > cutoff))
            session.get_one(Run, run_id).steps_done = max(cutoff, 0)
            job["resume_step"] = step
            job["resume_sha256"] = kept.state_sha256 if kept is not None else None
        attach_files(job, root, run_dir)
        return job

    def finish(self, key: str, result: dict | None, error: str | None) -> None:
        with Session(self.engine) as session, session.begin():
            run = session.get_one(Run, self.run_ids[key])
            run.finished = utcnow()
            if error is None and result is not None:
                run.status, run.error = "done", None
            else:
                run.status, run.error = "failed", error
        if self.tensorboard is not None:
            self.tensorboard.close(key)
        self.progress.finish(key, ok=error is None)


def attach_files(job: dict[str, Any], root: Path, run_dir: Path) -> None:
    """Put the bytes a run needs into its job: the state it resumes from (checked by
    `Driver.start`) and the actors file it starts from (`init`), so that a worker on any
    node can train it without seeing the root."""
    job["resume_bytes"] = (
        regular_file(run_dir / f"state-{job['resume_step']:09d}.pt", "state").read_bytes()
        if job["resume_step"] is not None
        else None
    )
    init = job["config"].get("init")
    job["init_bytes"] = (
        regular_file(confined(root, init), "starting pair").read_bytes() if init else None
    )


class CorruptStateError(RuntimeError):
    """A run's last stored state file does not match its sha256 (one line)."""


def _state_problem(run_dir: Path, step: int, sha256: str) -> str | None:
    """Why a run's state file cannot be resumed from (None: it can): missing, not the
    stored bytes, or bytes that do not load as a checkpoint (weights_only refuses them,
    whatever their hash says)."""
    path = run_dir / f"state-{step:09d}.pt"
    if not path.is_file():
        return f"{path} is missing"
    if sha256_file(path) != sha256:
        return f"{path} does not match its sha256 (corrupt)"
    try:
        load_checkpoint(path, sha256)
    except CorruptCheckpointError:
        return f"{path} cannot be read as a checkpoint (corrupt)"
    return None


def run_sweep(
    request: SweepRequest, progress: Progress | None = None, use_ray: bool = True
) -> SweepOutcome:
    """Train every run of the grid not done yet; resume the interrupted ones."""
    specs = runs(request.grid, request.name, request.device)
    request.root.mkdir(parents=True, exist_ok=True)
    with holding(request.db_url, sweep_lease(request.name)) as engine:
        return drive_sweep(request, engine, specs, progress, use_ray)


def sweep_lease(name: str, what: str = "sweep") -> Callable[[Engine], tuple[str, str]]:
    """The lease a sweep's driver holds (pre-trainings and best responses are sweeps)."""
    return lambda engine: (f"sweep:{name}", f"{what} {name!r}")


def drive_sweep(
    request: SweepRequest,
    engine: Engine,
    specs: list[RunSpec],
    progress: Progress | None,
    use_ray: bool,
) -> SweepOutcome:
    """The driver's loop over the runs to train, holding the sweep's lease."""
    with Session(engine) as session, session.begin():
        sweep_id = register_sweep(session, request, specs).id
    failpoint("sweep:registered")
    with Session(engine) as session, session.begin():
        keys = {spec.key for spec in specs}
        all_runs = session.scalars(select(Run).where(Run.sweep_id == sweep_id).order_by(Run.id))
        grid_runs = [r for r in all_runs if r.key in keys]
        todo = [(r.id, r.key) for r in grid_runs if r.status != "done"]
        skipped = len(grid_runs) - len(todo)
    progress = progress or Progress(quiet=True)
    progress.begin(
        total=len(todo) + skipped,
        done=skipped,
        steps_per_run=request.grid.steps,
        keys=[key for _, key in todo],
    )
    mirror = TensorBoardMirror(confined(request.root, Path("tensorboard") / request.name))
    driver = Driver(engine, sweep_id, progress, mirror, request.root)
    start = time.perf_counter()
    jobs = _PackJobs(request, engine, driver, dict(todo))
    packs = plan_packs(engine, [run_id for run_id, _ in todo], request.pack, request.workers)
    if packs:  # (the jobs below are lazy: each pack is prepared when it can start)
        try:
            run_tasks(
                (pack_jobs for pack in packs for pack_jobs in jobs.of(pack)),
                lambda pack_jobs: execute_pack(pack_jobs, driver.handle),
                _ray_task,
                Workers(request.workers, request.address, request.placement, use_ray),
                lambda _, results: _finish_pack(driver, results, jobs.failures),
                jobs.failed,
                extra=_board,
                between=lambda board: drain(board, driver),
            )
        except BaseException:  # stopped (Ctrl-C, a full disk, a lost store): not running
            mark_interrupted(engine, sweep_id)
            raise
    progress.end()
    mirror.close()
    failpoint("sweep:end")
    failures = jobs.failures
    return SweepOutcome(
        sweep_id, len(todo) - len(failures), len(failures), skipped,
        time.perf_counter() - start, failures,
    )  # fmt: skip


def mark_interrupted(engine: Engine, sweep_id: int) -> None:
    """The sweep's runs left `running` by a driver that stops are `interrupted` (a rerun
    resumes them from their last checkpoint, as it would from `running`). Best effort: a
    store that cannot be written (a full disk) keeps them as they were."""
    try:
        with Session(engine) as session, session.begin():
            session.execute(
                update(Run)
                .where(Run.sweep_id == sweep_id, Run.status == "running")
                .values(status="interrupted")
            )
    except Exception:
        pass


class _PackJobs:
    """The jobs of a sweep's packs, each prepared when its pack can start, and the runs
    that failed (run key → one line)."""

    def __init__(
        self, request: SweepRequest, engine: Engine, driver: Driver, key_of: dict[int, str]
    ) -> None:
        self.request, self.engine, self.driver, self.key_of = request, engine, driver, key_of
        self.failures: dict[str, str] = {}

    def job(self, run_id: int) -> dict[str, Any] | None:
        """One run's job (None: its state is corrupt, and the run failed)."""
        key, root = self.key_of[run_id], self.request.root
        run_dir = run_dir_of(root, self.request.name, key)
        try:
            with Session(self.engine) as session:
                job = self.driver.start(session.get_one(Run, run_id), run_dir)
        except CorruptStateError as error:
            self.failures[key] = str(error)
            self.driver.progress.finish(key, ok=False)
            return None
        job["run_dir"] = str(run_dir.relative_to(root))
        job["checkpoint_seconds"] = self.request.checkpoint_seconds
        attach_files(job, root, run_dir)
        return job

    def of(self, pack: list[int]) -> list[list[dict[str, Any]]]:
        """A pack's jobs, all resuming from one step: runs that stored a later checkpoint
        than the others (a driver killed between their commits) go back to the pack's
        earliest, so that the pack trains on with the numbers of an uninterrupted one;
        where a state for that is gone, the pack splits by step."""
        jobs = [job for job in map(self.job, pack) if job is not None]
        steps = [job["resume_step"] for job in jobs]
        if len(set(steps)) > 1:
            earliest = None if None in steps else min(s for s in steps if s is not None)
            for i, job in enumerate(jobs):
                if job["resume_step"] != earliest:
                    jobs[i] = self.driver.rewind(job, earliest, self.request.root) or job
        by_step: dict[int | None, list[dict[str, Any]]] = {}
        for job in jobs:
            by_step.setdefault(job["resume_step"], []).append(job)
        return list(by_step.values())

    def failed(self, jobs: list[dict[str, Any]], error: BaseException) -> None:
        for job in jobs:
            self.failures[job["key"]] = _one_line(error)
            self.driver.finish(job["key"], None, "".join(traceback.format_exception(error)))


def _ray_task() -> Any:
    from stackarena.platform.experiments.ray_workers import train_task  # Ray: only if used

    return train_task


def _board() -> tuple[Any]:
    from stackarena.platform.experiments.ray_workers import make_board  # Ray: only if used

    return (make_board(),)


def _one_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else ''}"


def plan_packs(engine: Engine, ids: list[int], pack: int | None, workers: int) -> list[list[int]]:
    """The runs to train, in packs of up to `pack` runs of one setting (a population
    each). None packs automatically where a population is faster than its members one
    after another (`packs_well`): as many runs as keep every worker busy, at most
    AUTO_PACK; elsewhere one run a pack.

    A run keeps the pack of its first plan (stored in `runs.pack`): a population's
    arithmetic depends on its members, so a resumed run trains beside the members it
    started with, whatever `pack` and `workers` the rerun is given, and ends with the
    numbers of an uninterrupted sweep."""
    with Session(engine) as session, session.begin():
        runs = {r.id: r for r in session.scalars(select(Run).where(Run.id.in_(ids)))}
        kept: dict[int, list[int]] = {}
        for run_id in sorted(ids):
            if (first := runs[run_id].pack) is not None:
                kept.setdefault(first, []).append(run_id)
        new = [run_id for run_id in ids if runs[run_id].pack is None]
        auto = min(AUTO_PACK, max(1, -(-len(new) // workers)))
        groups: dict[str, list[int]] = {}
        for run_id in new:
            group = json.dumps(population_key(runs[run_id].config), sort_keys=True)
            groups.setdefault(group, []).append(run_id)
        planned = []
        for members in groups.values():
            config = runs[members[0]].config
            size = pack if pack is not None else (auto if packs_well(config) else 1)
            planned += [members[i : i + size] for i in range(0, len(members), size)]
        for members in planned:
            for run_id in members:
                runs[run_id].pack = members[0]
    return [*kept.values(), *planned]


AUTO_PACK = 8


def packs_well(config: dict[str, Any]) -> bool:
    """Whether stacking members speeds a run of this config up. On a GPU, always (one
    run leaves it idle). On a CPU, where the products are small (hidden ≤ 128 units,
    batch ≤ 256) and per-call overhead dominates: at 2×256 or batch 1024 the products
    dominate, and a population's larger working set made it 0.75–0.98× as fast as its
    members in turn (benchmarks/population_throughput.py)."""
    if str(config.get("device", "cpu")).startswith("cuda"):
        return True
    small = max(config.get("hidden", [256])) <= 128
    return small and int(config.get("batch_size", 4000)) <= 256


def _finish_pack(driver: Driver, results: list[dict], failures: dict[str, str]) -> None:
    for result in results:
        if "error" in result:
            failures[result["key"]] = result["error"]
            driver.finish(result["key"], None, result["error"])
        else:
            driver.finish(result["key"], result, None)


def drain(board: Any, driver: Driver) -> None:
    """Write the board's records, then confirm the stored checkpoints to the workers."""
    import ray

    for kind, record in ray.get(board.drain.remote()):
        stored = driver.handle(kind, record)
        if stored is not None:
            board.confirm.remote(record["key"], stored)
