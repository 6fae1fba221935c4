"""Read-only queries of the store, shared by the CLI and the reports."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from stackarena.platform.core.errors import ConfigError
from stackarena.platform.core.store import (
    Checkpoint,
    Game,
    Metric,
    Run,
    Sweep,
    Tournament,
    open_store,
)

SCORE_EPISODES = 10  # `runs` shows the mean score of each run's last this many episodes


def run_table(url: str, sweep_name: str | None = None) -> list[dict[str, Any]]:
    """One dict per run: sweep, setting, status, steps, time, the mean score of its last
    `SCORE_EPISODES` training episodes, the last value of each metric, its failure
    reason and its final actors file."""
    engine = open_store(url, create=False)
    with Session(engine) as session:
        query = select(Sweep).order_by(Sweep.id)
        if sweep_name is not None:
            query = query.where(Sweep.name == sweep_name)
        sweeps = session.scalars(query).all()
        if sweep_name is not None and not sweeps:
            known = ", ".join(session.scalars(select(Sweep.name))) or "none"
            raise ConfigError(f"no sweep named {sweep_name!r} (sweeps: {known})")
        latest = _latest_metrics(session)
        rows = [
            _run_row(session, sweep, run, latest.get(run.id, {}))
            for sweep in sweeps
            for run in sweep.runs
        ]
    engine.dispose()
    return rows


def _latest_metrics(session: Session) -> dict[int, dict[str, float]]:
    """Each run's last value of each metric, by run id."""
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
    return latest


def _run_row(session: Session, sweep: Sweep, run: Run, last: dict[str, float]) -> dict[str, Any]:
    """One run's row of `run_table`."""
    scores = session.scalars(
        select(Metric.value)
        .where(Metric.run_id == run.id, Metric.name == "episode/score")
        .order_by(Metric.step.desc(), Metric.id.desc())
        .limit(SCORE_EPISODES)
    ).all()
    final = session.scalar(
        select(Checkpoint.path)
        .where(Checkpoint.run_id == run.id)
        .order_by(Checkpoint.step.desc())
        .limit(1)
    )
    return {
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
        "seconds": run.seconds,
        "steps_per_s": run.steps_done / run.seconds if run.seconds else None,
        f"score_last{SCORE_EPISODES}": sum(scores) / len(scores) if scores else None,
        "error": reason_of(run.error),
        "actors": final if run.status == "done" else None,
        "last_metrics": last,
    }


def reason_of(error: str | None) -> str | None:
    """The last line of a stored traceback: the exception and its message."""
    if not error:
        return None
    lines = [line for line in error.strip().splitlines() if line.strip()]
    return lines[-1].strip() if lines else None


def flat_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """`run_table` rows with each last metric as its own column (`last/<name>`)."""
    out = []
    for row in rows:
        flat = {k: v for k, v in row.items() if k != "last_metrics"}
        flat.update({f"last/{name}": value for name, value in sorted(row["last_metrics"].items())})
        out.append(flat)
    return out


def probe_target(url: str, sweep_name: str, run_id: int, step: int | None) -> dict[str, Any]:
    """What `platform probe` reads of a run: its config, game and the checkpoint at
    `step` (None: its last) whose resumable state is kept (path relative to the root)."""
    engine = open_store(url, create=False)
    try:
        with Session(engine) as session:
            sweep = session.scalar(select(Sweep).where(Sweep.name == sweep_name))
            if sweep is None:
                raise ConfigError(f"no sweep named {sweep_name!r}")
            run = session.get(Run, run_id)
            if run is None or run.sweep_id != sweep.id:
                raise ConfigError(f"sweep {sweep_name!r} has no run {run_id} (see platform runs)")
            kept = [c for c in run.checkpoints if c.state_sha256]
            if not kept:
                raise ConfigError(f"run {run_id} has no checkpoint with a resumable state yet")
            chosen = kept[-1] if step is None else next((c for c in kept if c.step == step), None)
            if chosen is None:
                steps = ", ".join(str(c.step) for c in kept)
                raise ConfigError(f"run {run_id} has no checkpoint at step {step} (steps: {steps})")
            return {
                "env_id": sweep.env_id,
                "config": dict(run.config),
                "setting": run.setting,
                "seed_index": run.seed_index,
                "step": chosen.step,
                "actors": chosen.path,
                "state_sha256": chosen.state_sha256,
            }
    finally:
        engine.dispose()


def sweep_table(url: str) -> list[dict[str, Any]]:
    """One dict per sweep of the store: its game, settings, seeds, steps, its runs by
    status, and its tournaments (name, kind, games stored of expected)."""
    engine = open_store(url, create=False)
    rows = []
    try:
        with Session(engine) as session:
            for sweep in session.scalars(select(Sweep).order_by(Sweep.id)):
                statuses: dict[str, int] = {}
                for (status,) in session.execute(
                    select(Run.status).where(Run.sweep_id == sweep.id)
                ):
                    statuses[status] = statuses.get(status, 0) + 1
                settings = session.scalars(
                    select(Run.setting).where(Run.sweep_id == sweep.id).distinct()
                ).all()
                tournaments = [
                    {"name": t.name, "kind": t.kind, "expected": t.games_expected,
                     "stored": session.scalar(select(func.count(Game.id))
                                              .where(Game.tournament_id == t.id))}
                    for t in session.scalars(
                        select(Tournament).where(Tournament.sweep_id == sweep.id)
                        .order_by(Tournament.id))
                ]  # fmt: skip
                rows.append({
                    "sweep": sweep.name, "env_id": sweep.env_id, "settings": sorted(settings),
                    "seeds": int(sweep.grid.get("seeds", 1)), "steps": int(sweep.grid["steps"]),
                    "runs": sum(statuses.values()), "status": statuses,
                    "tournaments": tournaments, "created": str(sweep.created),
                })  # fmt: skip
    finally:
        engine.dispose()
    return rows
