"""The store of release 2 (sweeps, runs, checkpoints, metrics, tournaments, games), as
its `create_all` made it: the baseline every later migration starts from.

Revision ID: v2
Revises:
"""

from __future__ import annotations

revision = "v2"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Nothing: a store of release 2 is stamped with this revision."""


def downgrade() -> None:
    pass
