"""Release 4: a game's trained agents as foreign keys to their checkpoints (beside the
labels, which also name scripted players); filled in for the games already stored.

Revision ID: v4
Revises: v3
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "v4"
down_revision = "v3"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("games") as batch:
        for column in ("p0_checkpoint_id", "p1_checkpoint_id"):
            batch.add_column(sa.Column(column, sa.Integer, nullable=True))
            batch.create_foreign_key(
                f"fk_games_{column}", "checkpoints", [column], ["id"], ondelete="SET NULL"
            )
    for side in ("p0", "p1"):
        op.execute(
            f"UPDATE games SET {side}_checkpoint_id = CAST(SUBSTR({side}, 12) AS INTEGER) "
            f"WHERE {side} LIKE 'checkpoint:%' AND {side} NOT LIKE '%@%'"
        )


def downgrade() -> None:
    with op.batch_alter_table("games") as batch:
        for column in ("p0_checkpoint_id", "p1_checkpoint_id"):
            batch.drop_constraint(f"fk_games_{column}", type_="foreignkey")
            batch.drop_column(column)
