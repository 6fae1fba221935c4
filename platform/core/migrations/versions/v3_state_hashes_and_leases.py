"""Release 3: the sha256 of each checkpoint's state file, and the drivers' leases.

Revision ID: v3
Revises: v2
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "v3"
down_revision = "v2"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("checkpoints") as batch:
        batch.add_column(sa.Column("state_sha256", sa.String(64), nullable=True))
    op.create_table(
        "leases",
        sa.Column("resource", sa.String(250), primary_key=True),
        sa.Column("owner", sa.String(250), nullable=False),
        sa.Column("host", sa.String(200), nullable=False),
        sa.Column("pid", sa.Integer, nullable=False),
        sa.Column("heartbeat", sa.DateTime(timezone=True), nullable=False),
    )


def downgrade() -> None:
    op.drop_table("leases")
    with op.batch_alter_table("checkpoints") as batch:
        batch.drop_column("state_sha256")
