"""The one protocol of every long job — a sweep, a pre-training, best responses, a
tournament: open the store, take the job's lease, run its tasks on Ray or in this
process, write their results from this process only (the store's one writer), release
the lease and dispose of the engine, whatever happened.

`holding` is the store and the lease; `run_tasks` is the one loop that runs tasks and
hands each result, or each failure, back to the driver that writes it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator, Sized
from dataclasses import dataclass, field
from typing import Any, TypeVar

from sqlalchemy.engine import Engine

from stackarena.platform.core.lease import lease
from stackarena.platform.core.ray_session import Placement, ray_session
from stackarena.platform.core.store import open_store

Job = TypeVar("Job")
Result = TypeVar("Result")


@contextlib.contextmanager
def holding(url: str, job: Callable[[Engine], tuple[str, str]]) -> Iterator[Engine]:
    """The store at `url`, opened, with the lease `job(engine)` names ((lease, holder):
    computed from the open store, as a tournament's name is from its plan) held; on the
    way out, released and the engine disposed."""
    engine = open_store(url)
    try:
        name, holder = job(engine)
        with lease(engine, name, holder):
            yield engine
    finally:
        engine.dispose()


@dataclass(frozen=True)
class Workers:
    """Where tasks run: on Ray, at most `count` at once (a local Ray unless `address`
    names a cluster), each placed by `placement`; or, with `use_ray` false, one after
    another in this process."""

    count: int = 2
    address: str | None = None
    placement: Placement = field(default_factory=Placement)
    use_ray: bool = True


def run_tasks(
    jobs: Iterable[Job],
    local: Callable[[Job], Result],
    remote: Callable[[], Any],
    workers: Workers,
    done: Callable[[Job, Result], None],
    failed: Callable[[Job, BaseException], None],
    *,
    extra: Callable[[], tuple[Any, ...]] = tuple,
    between: Callable[..., None] | None = None,
) -> None:
    """Run every job: in this process by `local(job)`, or on Ray as the remote function
    `remote()` returns (imported only then), called as `task.remote(job, *extra())`,
    with `extra` made once Ray runs (a sweep's record board). Jobs are taken from
    `jobs` one at a time as a worker frees, so a lazy iterable prepares each job only
    when it can start. `done(job, result)` and `failed(job, error)` run here, in the
    driver: the error is the task's own, or its worker's death. `between(*extra)` runs
    every half second while tasks run and before each result is handed over (a sweep
    writes its workers' records then). An empty collection of jobs starts no Ray (a lazy
    iterable cannot say it is empty: its caller checks)."""
    if isinstance(jobs, Sized) and not len(jobs):
        return
    if not workers.use_ray:
        for job in jobs:
            try:
                result = local(job)
            except Exception as error:
                failed(job, error)
                continue
            done(job, result)
        return
    import ray

    task = remote().options(**workers.placement.options())
    with ray_session(workers.address, workers.count, check=True):
        args = extra()
        waiting = iter(jobs)
        running: dict[Any, Job] = {}

        def fill() -> None:
            while len(running) < workers.count:
                job = next(waiting, None)
                if job is None:
                    return
                running[task.remote(job, *args)] = job

        fill()
        while running:
            timeout = 0.5 if between is not None else None
            ready, _ = ray.wait(list(running), num_returns=1, timeout=timeout)
            if between is not None:
                between(*args)
            for ref in ready:
                job = running.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as error:  # the task raised, or its worker died
                    if between is not None:
                        between(*args)
                    failed(job, getattr(error, "cause", None) or error)
                    continue
                if between is not None:
                    between(*args)
                done(job, result)
            fill()
