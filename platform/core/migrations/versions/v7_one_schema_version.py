"""Release 7: Alembic's revision is the store's one schema version. The `schema_info`
table, which numbered the schema before migrations shipped (a store of release 2 has
no revision and is stamped from it), is dropped.

Revision ID: v7
Revises: v6
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "v7"
down_revision = "v6"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.drop_table("schema_info")


def downgrade() -> None:
    info = op.create_table(
        "schema_info",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("version", sa.Integer, nullable=False),
    )
    op.bulk_insert(info, [{"id": 1, "version": 6}])
