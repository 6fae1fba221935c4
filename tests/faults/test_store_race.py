"""Two drivers opening one fresh SQLite store at the same moment get one store."""

from __future__ import annotations

import multiprocessing
import sqlite3
from pathlib import Path

from stackarena.platform.core.store import HEAD, default_url, open_store


def _open(url: str, barrier, results) -> None:
    barrier.wait()
    try:
        open_store(url).dispose()
        results.put("ok")
    except Exception as error:  # the failure itself is what the test reports
        results.put(f"{type(error).__name__}: {error}")


def test_two_openers_of_a_fresh_store_never_race_on_the_schema(tmp_path: Path) -> None:
    context = multiprocessing.get_context("fork")
    for attempt in range(20):
        root = tmp_path / f"r{attempt}"
        root.mkdir()
        url = default_url(root)
        barrier, results = context.Barrier(2), context.Queue()
        workers = [context.Process(target=_open, args=(url, barrier, results)) for _ in range(2)]
        for w in workers:
            w.start()
        for w in workers:
            w.join(60)
        outcomes = [results.get(timeout=5) for _ in workers]
        assert outcomes == ["ok", "ok"], (attempt, outcomes)
        with sqlite3.connect(root / "arena.db") as c:
            assert c.execute("select count(*) from alembic_version").fetchone() == (1,)
            assert c.execute("select version_num from alembic_version").fetchone() == (HEAD,)


def test_a_file_that_is_not_a_store_is_refused_in_one_line(tmp_path: Path) -> None:
    import pytest

    from stackarena.platform.core.store import StoreError

    (tmp_path / "arena.db").write_bytes(b"this is not SQLite" * 100)
    for create in (True, False):
        with pytest.raises(StoreError) as refused:
            open_store(default_url(tmp_path), create=create)
        assert "\n" not in str(refused.value) and "not a database" in str(refused.value)
    with pytest.raises(StoreError) as refused:
        open_store("sqlite:///" + str(tmp_path / "x.db") + "?plugin=nosuch")
    assert "\n" not in str(refused.value)
