"""Read-only queries of the store, shared by the CLI and the reports."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from stackarena.platform.grid import GridError
from stackarena.platform.store import Metric, Sweep, open_store


def run_table(url: str, sweep_name: str | None = None) -> list[dict[str, Any]]:
    """One dict per run, with its sweep, setting, status and last value of each metric."""
    engine = open_store(url, create=False)
    with Session(engine) as session:
        query = select(Sweep).order_by(Sweep.id)
        if sweep_name is not None:
            query = query.where(Sweep.name == sweep_name)
        sweeps = session.scalars(query).all()
        if sweep_name is not None and not sweeps:
            raise GridError(f"no sweep named {sweep_name!r}")
        last_step = (
            select(Metric.run_id, Metric.name, func.max(Metric.step).label("step"))
            .group_by(Metric.run_id, Metric.name)
            .subquery()
        )
        latest: dict[int, dict[str, float]] = {}
        for run_id, name, value in session.execute(
            select(Metric.run_id, Metric.name, Metric.value).join(
                last_step,
                (Metric.run_id == last_step.c.run_id)
                & (Metric.name == last_step.c.name)
                & (Metric.step == last_step.c.step),
            )
        ):
            latest.setdefault(run_id, {})[name] = value
        rows = []
        for sweep in sweeps:
            for run in sweep.runs:
                rows.append(
                    {
                        "sweep": sweep.name,
                        "env_id": sweep.env_id,
                        "run_id": run.id,
                        "key": run.key,
                        "setting": run.setting,
                        "algo": run.algo,
                        "leader": run.leader,
                        "lam": run.lam,
                        "seed_index": run.seed_index,
                        "seed": run.seed,
                        "status": run.status,
                        "steps_done": run.steps_done,
                        "steps": run.config["steps"],
                        "attempts": run.attempts,
                        "error": (run.error or "").strip().splitlines()[-1] if run.error else None,
                        "last_metrics": latest.get(run.id, {}),
                    }
                )
    engine.dispose()
    return rows
