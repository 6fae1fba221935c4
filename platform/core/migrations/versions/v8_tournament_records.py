"""Release 8: a tournament's record holds its own kind's parameters only. Earlier records
also named `opponent`, `role`, `forces` and `max_steps` for every kind, at fixed values
where the kind takes none; those keys go, and each tournament whose record changed gets
the name today's code gives it (the sweep, the kind, a hash of the record and of the
checkpoints that play), so that rerunning the same command finds it.

The checkpoints that play are read from its games (every stored tournament played at
least one game of each; a tournament with no game holds nothing and is deleted, a rerun
plans it afresh). Games keep their seeds and their trajectory files where they are.

Revision ID: v8
Revises: v7
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from typing import Any

import sqlalchemy as sa
from alembic import op

revision = "v8"
down_revision = "v7"
branch_labels = None
depends_on = None

# What every record of the earlier releases named, at these values where the kind takes
# none, and which kinds take which of them (the kinds of release 7).
LEGACY: dict[str, Any] = {"opponent": None, "role": 0, "forces": [], "max_steps": 3000}
TAKES = {"heuristic": {"opponent", "role"}, "disturbance": {"forces", "max_steps"}}

TOURNAMENTS = sa.table(
    "tournaments",
    sa.column("id", sa.Integer),
    sa.column("name", sa.String),
    sa.column("kind", sa.String),
    sa.column("config", sa.JSON),
)
# Every checkpoint that played in a tournament, in either role.
PLAYERS = sa.text(
    "select r.key, c.step from games g join checkpoints c "
    "on c.id in (g.p0_checkpoint_id, g.p1_checkpoint_id) "
    "join runs r on r.id = c.run_id where g.tournament_id = :tournament"
)


def _agents(bind: sa.Connection, tournament: int) -> list[str]:
    """`<run key>@<step>` of every checkpoint that played in the tournament, sorted."""
    rows = bind.execute(PLAYERS, {"tournament": tournament})
    return sorted({f"{key}@{step}" for key, step in rows})


def _name(record: dict[str, Any], agents: list[str]) -> str:
    """The name `tournaments.run.tournament_name` gives (written out here: a migration
    keeps the rule of its release, whatever the code later does)."""
    text = json.dumps({**record, "agents": agents}, sort_keys=True)
    return f"{record['sweep']}/{record['kind']}/{hashlib.sha256(text.encode()).hexdigest()[:10]}"


def _rekey(record_of: Callable[[str, dict[str, Any]], dict[str, Any]]) -> None:
    """Each tournament's record made `record_of(kind, record)`, and its name made again
    where that changed it."""
    bind = op.get_bind()
    rows = bind.execute(sa.select(TOURNAMENTS)).all()
    for tid, name, kind, config in rows:
        record = record_of(kind, config)
        if record == config:
            continue
        if bind.execute(sa.text("select 1 from games where tournament_id = :t limit 1"),
                        {"t": tid}).first() is None:  # fmt: skip
            bind.execute(TOURNAMENTS.delete().where(TOURNAMENTS.c.id == tid))
            continue
        agents = _agents(bind, tid)
        new = _name(record, agents) if "sweep" in record and "kind" in record else name
        bind.execute(
            TOURNAMENTS.update().where(TOURNAMENTS.c.id == tid).values(name=new, config=record)
        )


def upgrade() -> None:
    def own(kind: str, config: dict[str, Any]) -> dict[str, Any]:
        takes = TAKES.get(kind, set())
        return {k: v for k, v in config.items() if k not in LEGACY or k in takes}

    _rekey(own)


def downgrade() -> None:
    """Back to the records of release 7: every legacy key named, at its fixed value
    where the kind takes none."""

    def legacy(kind: str, config: dict[str, Any]) -> dict[str, Any]:
        if "sweep" not in config:
            return config
        return {**LEGACY, **config}

    _rekey(legacy)
