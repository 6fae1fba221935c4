"""Release 6: every stored sweep grid names its seed scheme and its axes. Grids stored
before either existed derive their seeds from the sweep's name ("sweep") and span no
axis of their own; that is now written into the grid, so no reader supplies it.

Revision ID: v6
Revises: v5
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "v6"
down_revision = "v5"
branch_labels = None
depends_on = None

SWEEPS = sa.table("sweeps", sa.column("id", sa.Integer), sa.column("grid", sa.JSON))


def upgrade() -> None:
    bind = op.get_bind()
    for sweep_id, grid in bind.execute(sa.select(SWEEPS.c.id, SWEEPS.c.grid)).all():
        if "algos" not in grid or grid.get("pretrain") or grid.get("exploit_of"):
            continue  # a pre-training's or best responses' row: no grid of settings
        if "seed_scheme" in grid and "axes" in grid:
            continue
        explicit = {"axes": {}, "seed_scheme": "sweep", **grid}
        bind.execute(SWEEPS.update().where(SWEEPS.c.id == sweep_id).values(grid=explicit))


def downgrade() -> None:
    """Nothing to undo: release 5 reads both keys where they are there."""
