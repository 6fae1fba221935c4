"""What enters a tournament: the trained agents of a sweep, read from the store."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from stackarena.platform.core.store import Checkpoint, Run, Sweep
from stackarena.tournaments import schedule as sched


def trained_agents(session: Session, sweep: Sweep) -> tuple[list[sched.TrainedAgent], dict]:
    """The final checkpoint of every finished run, and {label: (path, sha256)}."""
    agents, files = [], {}
    for run in session.scalars(select(Run).where(Run.sweep_id == sweep.id, Run.status == "done")):
        last = session.scalar(
            select(Checkpoint)
            .where(Checkpoint.run_id == run.id)
            .order_by(Checkpoint.step.desc())
            .limit(1)
        )
        if last is None:
            continue
        agent = sched.TrainedAgent(last.id, run.setting, run.seed_index, f"{run.key}@{last.step}")
        agents.append(agent)
        files[agent.ref().label] = (last.path, last.sha256)
    return agents, files


def run_checkpoints(
    session: Session, sweep: Sweep, every: int
) -> tuple[list[list[sched.TrainedAgent]], dict]:
    """For each finished run, its checkpoints in step order (those at multiples of
    `every`, 0: all, and always the last), and {label: (path, sha256)}."""
    runs, files = [], {}
    for run in session.scalars(
        select(Run).where(Run.sweep_id == sweep.id, Run.status == "done").order_by(Run.id)
    ):
        rows = session.scalars(
            select(Checkpoint).where(Checkpoint.run_id == run.id).order_by(Checkpoint.step)
        ).all()
        chosen = [
            c for i, c in enumerate(rows) if i == len(rows) - 1 or not every or c.step % every == 0
        ]
        agents = [
            sched.TrainedAgent(c.id, run.setting, run.seed_index, f"{run.key}@{c.step}")
            for c in chosen
        ]
        for agent, c in zip(agents, chosen, strict=True):
            files[agent.ref().label] = (c.path, c.sha256)
        if agents:
            runs.append(agents)
    return runs, files
