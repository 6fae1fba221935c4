"""Release 5: the pack a run trains in (the id of its pack's first run), fixed when the
run is first planned, so that a resumed sweep trains each run with the members it
started with, whatever `--pack` or `--workers` the rerun is given.

Revision ID: v5
Revises: v4
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "v5"
down_revision = "v4"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("pack", sa.Integer, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("pack")
