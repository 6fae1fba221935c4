"""The store's schema: a store made by the previous release is upgraded in place by its
Alembic migrations, and the models and the migrations describe the same schema."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

from stackarena.platform.store import SCHEMA_VERSION, default_url, open_store


def test_a_version_2_store_is_upgraded_with_its_rows_kept(trained: Path, tmp_path: Path) -> None:
    root = Path(shutil.copytree(trained, tmp_path / "old"))
    with sqlite3.connect(root / "arena.db") as c:  # what release 2 left: no leases, no hash,
        c.execute("drop table leases")  # no Alembic revision
        c.execute("drop table alembic_version")
        c.execute("alter table checkpoints drop column state_sha256")
        c.execute("update schema_info set version = 2")
        before = c.execute("select id, run_id, step, sha256 from checkpoints").fetchall()
    open_store(default_url(root)).dispose()
    with sqlite3.connect(root / "arena.db") as c:
        assert c.execute("select version from schema_info").fetchone()[0] == SCHEMA_VERSION == 3
        columns = {row[1] for row in c.execute("pragma table_info(checkpoints)")}
        assert "state_sha256" in columns
        assert c.execute("select id, run_id, step, sha256 from checkpoints").fetchall() == before
        assert c.execute("select count(*) from leases").fetchone()[0] == 0
        assert c.execute("select version_num from alembic_version").fetchone()[0] == "v3"


def test_a_newer_store_is_refused(trained: Path, tmp_path: Path) -> None:
    import pytest

    from stackarena.platform.store import StoreError

    root = Path(shutil.copytree(trained, tmp_path / "new"))
    with sqlite3.connect(root / "arena.db") as c:
        c.execute("update schema_info set version = 99")
    for create in (True, False):
        with pytest.raises(StoreError, match="newer than this StackArena"):
            open_store(default_url(root), create=create)


def test_the_migrations_build_the_schema_the_models_describe(tmp_path: Path) -> None:
    """A release-2 store (the v2 tables) upgraded to head has what `create_all` makes."""
    import sqlalchemy as sa
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from stackarena.platform.store import Base

    fresh = sa.create_engine(f"sqlite:///{tmp_path / 'old.db'}")
    Base.metadata.create_all(fresh)
    with fresh.begin() as c:
        c.exec_driver_sql("drop table leases")
        c.exec_driver_sql("alter table checkpoints drop column state_sha256")
        c.exec_driver_sql("insert into schema_info (id, version) values (1, 2)")
    fresh.dispose()
    engine = open_store(f"sqlite:///{tmp_path / 'old.db'}")
    with engine.connect() as c:
        diff = compare_metadata(MigrationContext.configure(c), Base.metadata)
    engine.dispose()
    assert diff == []
