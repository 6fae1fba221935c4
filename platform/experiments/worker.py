"""The worker side of a sweep: a pack of runs trained as one population, on a Ray worker
or in the driver's process, its records sent back through a callback."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stackarena.agents.config import config_from_dict
from stackarena.agents.failpoints import failpoint
from stackarena.agents.train import Member, train_population
from stackarena.envs import make

Report = Callable[[str, dict[str, Any]], "int | None"]


def execute_run(job: dict[str, Any], report: Report) -> dict:
    """Train one run (a pack of one; see `execute_pack`); raise where it failed."""
    (result,) = execute_pack([job], report)
    if "error" in result:
        raise FloatingPointError(result["error"])
    return result


def execute_pack(jobs: list[dict[str, Any]], report: Report) -> list[dict]:
    """Train the runs of one setting together as a population (on a worker or
    in-process); send each run's records through `report`, under its own key.

    The runs train in a scratch folder of their node: nothing here reads or writes the
    driver's root. The state each resumes from (all from the same step) and the actors
    it starts from come in its job as bytes; each checkpoint's files go back as bytes
    in its record, and the driver writes them under the root. A checkpoint report
    returns the last checkpoint step the store has confirmed: the run keeps every state
    from that step on. Returns one result per job: its steps and seconds, or the
    `error` that failed it alone (a diverged member; the others went on).
    """
    import tempfile

    import torch

    torch.set_num_threads(1)
    resume_steps = {job["resume_step"] for job in jobs}
    if len(resume_steps) != 1:
        raise ValueError("the runs of a pack resume from one step")
    resume_step = resume_steps.pop()
    scratch = Path(tempfile.mkdtemp(prefix="stackarena-run-"))
    members = []
    try:
        for job in jobs:
            config = config_from_dict(job["config"])
            run_dir = scratch / "runs" / job["key"][:16]
            run_dir.mkdir(parents=True)
            if resume_step is not None:
                (run_dir / f"state-{resume_step:09d}.pt").write_bytes(job["resume_bytes"])
            if job.get("init_bytes") is not None:
                (scratch / config.init).parent.mkdir(parents=True, exist_ok=True)
                (scratch / config.init).write_bytes(job["init_bytes"])
            env = make(job["env_id"], **config.env_options)
            on_metrics, on_checkpoint = _reporters(job, env, run_dir, resume_step, report)
            members.append(
                Member(config, env, run_dir, on_metrics, on_checkpoint, job.get("resume_sha256"))
            )
        results = train_population(
            members,
            resume=resume_step,
            init_root=scratch,
            checkpoint_seconds=jobs[0].get("checkpoint_seconds"),
        )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return [
        {"key": job["key"], "steps": r.steps, "seconds": r.seconds}
        if r.error is None
        else {"key": job["key"], "error": r.error}
        for job, r in zip(jobs, results, strict=True)
    ]


def _reporters(
    job: dict[str, Any], env: Any, run_dir: Path, resume_step: int | None, report: Report
) -> tuple[Callable[[int, dict[str, float]], None], Callable[[int, Path, str, str], int]]:
    """A run's metric and checkpoint callbacks: metrics wait for the next checkpoint's
    record (progress goes now and then); a checkpoint sends its files as bytes."""
    pending: list[tuple[int, str, float]] = []
    last_progress = [0.0]
    last_checkpoint = [time.perf_counter()]  # wall time is stored per checkpoint
    stored_dir = Path(job["run_dir"])  # where the driver keeps the files, under its root

    def on_metrics(step: int, metrics: dict[str, float]) -> None:
        failpoint("train:metrics")
        pending.extend((step, name, float(value)) for name, value in metrics.items())
        now = time.monotonic()
        if now - last_progress[0] > 1.0:
            last_progress[0] = now
            report("progress", {"key": job["key"], "step": step})

    def on_checkpoint(step: int, path: Path, sha256: str, state_sha256: str) -> int:
        state = run_dir / f"state-{step:09d}.pt"
        record = {
            "key": job["key"],
            "step": step,
            "path": str(stored_dir / path.name),
            "sha256": sha256,
            "state_sha256": state_sha256,
            "actors_bytes": path.read_bytes(),
            "state_bytes": state.read_bytes(),
            "metrics": list(pending),
            "roles": list(env.possible_agents),
            "seconds": time.perf_counter() - last_checkpoint[0],
        }
        last_checkpoint[0] = time.perf_counter()
        pending.clear()
        confirmed = report("checkpoint", record)
        return (resume_step or 0) if confirmed is None else confirmed

    return on_metrics, on_checkpoint
