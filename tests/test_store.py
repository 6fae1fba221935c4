"""The store's schema: a store made by the previous release is upgraded in place by its
Alembic migrations, and the models and the migrations describe the same schema."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

from stackarena.platform.core.store import HEAD, REVISIONS, default_url, open_store


def release_2(url: str) -> None:
    """Turn a store into what release 2 left: its migrations down to v2, then no Alembic
    revision (release 2 had none) and schema version 2 in `schema_info`."""
    import sqlalchemy as sa
    from alembic import command

    from stackarena.platform.core.store import _alembic

    engine = sa.create_engine(url)
    with engine.begin() as c:
        command.downgrade(_alembic(c), "v2")
        c.exec_driver_sql("drop table alembic_version")
        c.exec_driver_sql("update schema_info set version = 2")
    engine.dispose()


def test_a_version_2_store_is_upgraded_with_its_rows_kept(trained: Path, tmp_path: Path) -> None:
    root = Path(shutil.copytree(trained, tmp_path / "old"))
    with sqlite3.connect(root / "arena.db") as c:
        c.execute(
            "insert into tournaments (id, sweep_id, name, kind, config, env_id, games_expected,"
            " command, created) values (7, 1, 't', 'round-robin', '{}', 'x', 1, '', "
            "'2026-01-01')"
        )
        c.execute(
            "insert into games (tournament_id, p0, p1, setting, game_index, seed, env_id, score,"
            " length, outcome, returns, stats, bytes) values (7, 'checkpoint:1', "
            "'scripted:balancer', 's', 0, 1, 'x', 1.0, 5, 'draw', '{}', '{}', 0)"
        )
    release_2(default_url(root))
    with sqlite3.connect(root / "arena.db") as c:
        tables = {t for (t,) in c.execute("select name from sqlite_master where type='table'")}
        assert "leases" not in tables and "alembic_version" not in tables
        assert "state_sha256" not in {row[1] for row in c.execute("pragma table_info(checkpoints)")}
        before = c.execute("select id, run_id, step, sha256 from checkpoints").fetchall()
    open_store(default_url(root)).dispose()
    with sqlite3.connect(root / "arena.db") as c:
        assert "schema_info" not in {
            t for (t,) in c.execute("select name from sqlite_master where type='table'")
        }  # the revision is the one schema version
        columns = {row[1] for row in c.execute("pragma table_info(checkpoints)")}
        assert "state_sha256" in columns
        assert c.execute("select id, run_id, step, sha256 from checkpoints").fetchall() == before
        assert c.execute("select count(*) from leases").fetchone()[0] == 0
        assert c.execute("select version_num from alembic_version").fetchone()[0] == HEAD == "v8"
        # the games already stored get their agents as keys, scripted players none
        assert c.execute("select p0_checkpoint_id, p1_checkpoint_id from games").fetchall() == [
            (1, None)
        ]


def test_the_named_revisions_are_the_migrations() -> None:
    """`REVISIONS`, which opening a store reads instead of the migration scripts, lists
    the scripts' revisions, oldest first."""
    from alembic.script import ScriptDirectory

    from stackarena.platform.core.store import _alembic

    scripts = ScriptDirectory.from_config(_alembic(None))
    assert [r.revision for r in scripts.walk_revisions()][::-1] == list(REVISIONS)
    assert scripts.get_current_head() == HEAD


def test_a_newer_store_is_refused(trained: Path, tmp_path: Path) -> None:
    import pytest

    from stackarena.platform.core.store import StoreError

    root = Path(shutil.copytree(trained, tmp_path / "new"))
    with sqlite3.connect(root / "arena.db") as c:
        c.execute("update alembic_version set version_num = 'v99'")
    for create in (True, False):
        with pytest.raises(StoreError, match="newer than this StackArena"):
            open_store(default_url(root), create=create)


def test_the_migrations_build_the_schema_the_models_describe(tmp_path: Path) -> None:
    """A release-2 store upgraded to head has exactly what the models describe."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from stackarena.platform.core.store import Base

    url = f"sqlite:///{tmp_path / 'old.db'}"
    open_store(url).dispose()
    release_2(url)
    engine = open_store(url)
    with engine.connect() as c:
        diff = compare_metadata(MigrationContext.configure(c), Base.metadata)
    engine.dispose()
    assert diff == []


def test_the_committed_stores_of_earlier_releases_key_their_runs_as_today(tmp_path: Path) -> None:
    """Each committed study store (made by earlier releases, upgraded on open): every
    sweep's grid, as stored, gives today's run keys for exactly its stored runs, so a
    rerun of the study resumes it (nothing to train) instead of training it again."""
    from sqlalchemy.orm import Session

    from stackarena.platform.core.store import Sweep
    from stackarena.platform.experiments.grid import Grid, runs

    results = Path(__file__).resolve().parents[1] / "docs" / "results"
    checked = 0
    for committed in sorted(results.glob("*/arena.db")):
        root = tmp_path / committed.parent.name
        root.mkdir()
        shutil.copy(committed, root / "arena.db")
        engine = open_store(default_url(root))
        with Session(engine) as session:
            for sweep in session.query(Sweep):
                if sweep.grid.get("pretrain") or sweep.grid.get("exploit_of"):
                    continue  # a pre-training's or best responses' runs are no grid's
                planned = {spec.key for spec in runs(Grid.from_json(sweep.grid), sweep.name)}
                stored = {run.key for run in sweep.runs}
                assert stored <= planned, (committed.parent.name, sweep.name)
                checked += 1
        engine.dispose()
    # cartpoles (5 sweeps), fencing and hopper (2 each: λ on the mean and the summed
    # loss), solvers (6: its phases)
    assert checked == 15


def test_a_release_7_tournament_is_found_again_after_its_record_loses_the_legacy_keys(
    trained: Path, tmp_path: Path
) -> None:
    """Release 7 stored `opponent`, `role`, `forces` and `max_steps` in every tournament's
    record and hashed them into its name; migration v8 drops those a kind does not take
    and names the tournament again, so that rerunning the command plays nothing."""
    import hashlib
    import json

    import sqlalchemy as sa
    from alembic import command

    from stackarena.platform.core.store import _alembic
    from stackarena.tournaments.run import TournamentRequest, run_tournament

    root = Path(shutil.copytree(trained, tmp_path / "r7"))
    request = TournamentRequest.of("tiny", "round-robin", root, default_url(root), games=2)
    first = run_tournament(request, use_ray=False)
    engine = sa.create_engine(default_url(root))
    with engine.begin() as c:
        command.downgrade(_alembic(c), "v7")
    engine.dispose()
    with sqlite3.connect(root / "arena.db") as c:
        name, config = c.execute("select name, config from tournaments").fetchone()
        agents = sorted(
            f"{key}@{step}"
            for key, step in c.execute("select key, max(step) from runs r join checkpoints k "
                                       "on k.run_id = r.id group by r.id")
        )  # fmt: skip
    record = json.loads(config)
    assert record == {"sweep": "tiny", "kind": "round-robin", "games": 2, "settings": [],
                      "opponent": None, "role": 0, "forces": [], "max_steps": 3000}  # fmt: skip
    text = json.dumps({**record, "agents": agents}, sort_keys=True)
    assert name == f"tiny/round-robin/{hashlib.sha256(text.encode()).hexdigest()[:10]}"
    again = run_tournament(request, use_ray=False)  # opening the store upgrades it
    assert (again.tournament_id, again.name) == (first.tournament_id, first.name)
    assert (again.played, again.skipped) == (0, first.played)
    with sqlite3.connect(root / "arena.db") as c:
        assert json.loads(c.execute("select config from tournaments").fetchone()[0]) == {
            "sweep": "tiny", "kind": "round-robin", "games": 2, "settings": []
        }  # fmt: skip
