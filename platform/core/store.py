"""The experiment store: SQLAlchemy 2.0 models and how a store is opened.

Default: a SQLite file (WAL, foreign keys on, busy timeout) under the run root; any
SQLAlchemy URL otherwise (PostgreSQL for many machines). The driver is the only
writer; workers send their records to it. The schema's version is its Alembic
revision (`platform/core/migrations`); the driver creates or upgrades it once, when it
opens the store.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    String,
    Text,
    UniqueConstraint,
    create_engine,
    event,
    inspect,
)
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import ArgumentError, DatabaseError, NoSuchModuleError, OperationalError
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from stackarena.platform.core.errors import ArtifactError, NoStoreError, StoreError, regular_file

# The schema's Alembic revisions, oldest first (one module each in migrations/versions;
# a test checks the two agree): v2 sweeps, runs, checkpoints, metrics, tournaments,
# games; v3 + checkpoints.state_sha256, leases; v4 + games' checkpoint ids; v5 +
# runs.pack; v6 explicit grids; v7 no schema_info; v8 tournament records of their own
# kind's parameters. Named here so that opening a store reads one row, not the
# migration scripts.
REVISIONS = ("v2", "v3", "v4", "v5", "v6", "v7", "v8")
HEAD = REVISIONS[-1]
# Before migrations shipped, a store numbered its schema in `schema_info` (version N is
# revision vN); v7 drops that table.
LEGACY_TABLE = "schema_info"


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


class Base(DeclarativeBase):
    type_annotation_map: ClassVar = {dict[str, Any]: JSON, list[Any]: JSON}


class Sweep(Base):
    __tablename__ = "sweeps"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    env_id: Mapped[str] = mapped_column(String(100))  # versioned, e.g. CompetitiveCartpoles-v0
    grid: Mapped[dict[str, Any]]
    command: Mapped[str] = mapped_column(Text, default="")
    code_version: Mapped[str] = mapped_column(String(50))
    created: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    runs: Mapped[list[Run]] = relationship(back_populates="sweep", order_by="Run.id")


class Run(Base):
    __tablename__ = "runs"
    __table_args__ = (UniqueConstraint("sweep_id", "key"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    sweep_id: Mapped[int] = mapped_column(ForeignKey("sweeps.id", ondelete="CASCADE"))
    key: Mapped[str] = mapped_column(String(64))  # sha256 of the resolved config
    setting: Mapped[str] = mapped_column(String(100))
    algo: Mapped[str] = mapped_column(String(30))
    leader: Mapped[int | None] = mapped_column(Integer, nullable=True)
    lam: Mapped[float | None] = mapped_column(Float, nullable=True)
    seed_index: Mapped[int]
    seed: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(20), default="pending")
    config: Mapped[dict[str, Any]]
    steps_done: Mapped[int] = mapped_column(Integer, default=0)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    seconds: Mapped[float] = mapped_column(Float, default=0.0)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    # the id of the first run of the pack it trains in, fixed at its first plan
    pack: Mapped[int | None] = mapped_column(Integer, nullable=True)
    started: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    sweep: Mapped[Sweep] = relationship(back_populates="runs")
    checkpoints: Mapped[list[Checkpoint]] = relationship(order_by="Checkpoint.step")


class Checkpoint(Base):
    __tablename__ = "checkpoints"
    __table_args__ = (UniqueConstraint("run_id", "step"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    step: Mapped[int]
    path: Mapped[str] = mapped_column(Text)  # relative to the run root
    sha256: Mapped[str] = mapped_column(String(64))
    state_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)  # resumable state
    roles: Mapped[list[Any]]  # the agent of each player index in the file


class Metric(Base):
    __tablename__ = "metrics"
    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    step: Mapped[int]
    name: Mapped[str] = mapped_column(String(100))
    value: Mapped[float]


class Tournament(Base):
    __tablename__ = "tournaments"
    id: Mapped[int] = mapped_column(primary_key=True)
    sweep_id: Mapped[int] = mapped_column(ForeignKey("sweeps.id", ondelete="CASCADE"))
    name: Mapped[str] = mapped_column(String(200), unique=True)
    kind: Mapped[str] = mapped_column(String(30))  # a registered kind (tournaments.kinds.KINDS)
    config: Mapped[dict[str, Any]]
    env_id: Mapped[str] = mapped_column(String(100))
    games_expected: Mapped[int]
    command: Mapped[str] = mapped_column(Text, default="")
    created: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    sweep: Mapped[Sweep] = relationship()


class Game(Base):
    __tablename__ = "games"
    __table_args__ = (UniqueConstraint("tournament_id", "p0", "p1", "game_index"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    tournament_id: Mapped[int] = mapped_column(
        ForeignKey("tournaments.id", ondelete="CASCADE"), index=True
    )
    p0: Mapped[str] = mapped_column(String(100))  # AgentRef label of player 0
    p1: Mapped[str] = mapped_column(String(100))
    # the trained agents (None: a scripted player), as keys of their checkpoints
    p0_checkpoint_id: Mapped[int | None] = mapped_column(
        ForeignKey("checkpoints.id", ondelete="SET NULL", name="fk_games_p0_checkpoint_id"),
        nullable=True,
    )
    p1_checkpoint_id: Mapped[int | None] = mapped_column(
        ForeignKey("checkpoints.id", ondelete="SET NULL", name="fk_games_p1_checkpoint_id"),
        nullable=True,
    )
    setting: Mapped[str] = mapped_column(String(200))
    game_index: Mapped[int]
    seed: Mapped[int]
    env_id: Mapped[str] = mapped_column(String(100))
    score: Mapped[float]  # player 0's return
    length: Mapped[int]
    outcome: Mapped[str] = mapped_column(String(30))
    returns: Mapped[dict[str, Any]]
    stats: Mapped[dict[str, Any]]
    trajectory: Mapped[str | None] = mapped_column(Text, nullable=True)  # relative to the root
    sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    bytes: Mapped[int] = mapped_column(Integer, default=0)
    tournament: Mapped[Tournament] = relationship()


class Lease(Base):
    """Who drives a sweep or tournament now: one driver per resource (`sweep:<name>`,
    `tournament:<name>`), kept alive by a heartbeat; a dead or silent owner's lease is
    taken over."""

    __tablename__ = "leases"
    resource: Mapped[str] = mapped_column(String(250), primary_key=True)
    owner: Mapped[str] = mapped_column(String(250))  # host:pid:random
    host: Mapped[str] = mapped_column(String(200))
    pid: Mapped[int]
    heartbeat: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))


def default_url(root: Path) -> str:
    """The root's own SQLite store, `ROOT/arena.db` (refused if a symlink leads it out)."""
    return f"sqlite:///{confined(root, 'arena.db').resolve()}"


ROOT_LAYOUT = ("arena.db", "runs", "tournaments", "reports", "tensorboard")  # under a root


def confined(root: Path, stored: str | Path) -> Path:
    """The path `stored` (read from the store or named by the layout) under `root`,
    refused unless it stays there: no absolute path, no `..`, and no symlink inside the
    root that leads out of it (one line, `ArtifactError`)."""
    relative = Path(stored)
    if relative.is_absolute() or ".." in relative.parts:
        raise ArtifactError(f"the stored path {str(stored)!r} leaves the root {root}")
    path = root / relative
    home = root.resolve()
    if not path.resolve().is_relative_to(home):
        raise ArtifactError(f"{path} leads outside the root {root} (a symlink)")
    return path


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.close()


def normalize_url(url: str) -> str:
    """`postgresql://` means the psycopg (3) driver, which StackArena installs."""
    try:
        parsed = make_url(url)
    except ArgumentError:
        raise StoreError(f"cannot parse the database URL {url!r}") from None
    if parsed.drivername == "postgresql":
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed.render_as_string(hide_password=False)


def can_create_in(path: Path) -> bool:
    """Whether `path` exists as a writable folder or can be made as one."""
    existing = path
    while not existing.exists():
        existing = existing.parent
    return existing.is_dir() and os.access(existing, os.W_OK | os.X_OK)


def check_url(url: str, must_exist: bool = False) -> None:
    """Refuse a URL that cannot be opened, before anything is written. With
    `must_exist`, a SQLite file's folder must exist already (a URL given by hand is
    never a reason to create folders)."""
    parsed = make_url(normalize_url(url))
    if parsed.get_backend_name() == "sqlite":
        database = parsed.database
        if database and database != ":memory:":
            parent = Path(database).resolve().parent
            if must_exist and not parent.is_dir():
                raise StoreError(f"--db: the folder {parent} of the SQLite database does not exist")
            if not can_create_in(parent):
                raise StoreError(f"cannot write the SQLite database under {parent}")
        return
    try:
        engine = create_engine(parsed, connect_args=_connect_timeout(parsed.get_backend_name()))
        with engine.connect():
            pass
        engine.dispose()
    except (OperationalError, ArgumentError, ImportError) as error:
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise StoreError(
            f"cannot reach the database {parsed.render_as_string()}: {reason}"
        ) from None


def _connect_timeout(backend: str) -> dict[str, Any]:
    return {"connect_timeout": 5} if backend == "postgresql" else {}


def open_store(url: str, create: bool = True) -> Engine:
    """Open the store at `url` and return its engine.

    `create=True` (writers: sweeps, tournaments) creates or upgrades the schema;
    `create=False` (readers: lists, reports, replays) refuses a database without one;
    it writes nothing but the migrations of a store made by an earlier release."""
    url = normalize_url(url)
    parsed = make_url(url)
    backend = parsed.get_backend_name()
    database = parsed.database or ""
    in_file = backend == "sqlite" and database not in ("", ":memory:")
    if in_file:
        _check_database_file(Path(database), create)
    if not create and in_file and not Path(database).is_file():  # (a connection would
        raise NoStoreError(  # leave an empty file behind)
            f"no StackArena store at {parsed.render_as_string()} (run a sweep first)"
        )
    try:
        engine = create_engine(url, connect_args=_connect_timeout(backend))
    except (ArgumentError, NoSuchModuleError) as error:
        raise StoreError(f"cannot open the store {parsed.render_as_string()}: {error}") from None
    if backend == "sqlite":
        event.listen(engine, "connect", _sqlite_pragmas)
    # A SQLite file is opened under an exclusive lock on `<db>.lock` beside it, from
    # the first connection on: that connection turns the file to WAL, which SQLite does
    # without waiting for a busy file, and the schema step must see what a concurrent
    # opener made. PostgreSQL takes an advisory lock around the schema step instead.
    guard = _file_lock(Path(database + ".lock")) if in_file else contextlib.nullcontext()
    try:
        with guard:
            if in_file:
                _refuse_empty(Path(database))
            tables = set(inspect(engine).get_table_names())
            if not create:
                if not tables & {"alembic_version", LEGACY_TABLE}:
                    engine.dispose()
                    raise NoStoreError(
                        f"no StackArena store at {parsed.render_as_string()} (run a sweep first)"
                    )
                if _revision(engine, tables) != HEAD:  # an earlier release's (or a newer's:
                    with _schema_lock(engine, backend) as bind:  # refused there)
                        _create_or_upgrade(bind)
                return engine
            with _schema_lock(engine, backend) as bind:
                _create_or_upgrade(bind)
    except DatabaseError as error:  # not a database, locked, unreachable: one line
        engine.dispose()
        first = str(getattr(error, "orig", None) or error).strip().splitlines()[0]
        raise StoreError(f"cannot open the store {parsed.render_as_string()}: {first}") from None
    return engine


def _check_database_file(path: Path, create: bool) -> None:
    """A SQLite store is a regular file (a FIFO or a folder there would hang or fail the
    driver)."""
    try:
        regular_file(path, "the store")
    except ArtifactError as error:
        raise StoreError(str(error)) from None


def _refuse_empty(path: Path) -> None:
    """Under the store's file lock (a concurrent opener has made its schema by then): an
    empty file is not one StackArena made, and is not made a store."""
    if path.is_file() and path.stat().st_size == 0:
        raise StoreError(
            f"the store {path} is an empty file, not a StackArena store: remove it to start "
            "a new store there"
        )


SCHEMA_LOCK = 0x57AC4A  # the PostgreSQL advisory lock that serializes schema changes


@contextlib.contextmanager
def _schema_lock(engine: Engine, backend: str) -> Iterator[Any]:
    """One connection holding the right to create or upgrade the schema: drivers that
    open a new PostgreSQL store at the same moment take turns on an advisory lock (a
    SQLite file's openers already hold the file lock of `open_store`)."""
    with engine.connect() as connection:
        if backend == "postgresql":
            connection.exec_driver_sql(f"SELECT pg_advisory_lock({SCHEMA_LOCK})")
            try:
                yield connection
                connection.commit()
            finally:
                connection.exec_driver_sql(f"SELECT pg_advisory_unlock({SCHEMA_LOCK})")
                connection.commit()
        else:
            yield connection
            connection.commit()


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    """An exclusive advisory lock on `path` (made if missing), held for the block. Where
    the lock file cannot be made (a reader of a store in a read-only folder), the block
    runs unlocked: nothing there can create a schema."""
    import fcntl

    if path.is_symlink():  # never followed: it could lead the lock (a file made) elsewhere
        raise StoreError(f"the store's lock {path} is a symlink; remove it")
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
    except OSError as error:
        if error.errno == errno.ELOOP:
            raise StoreError(f"the store's lock {path} is a symlink; remove it") from None
        fd = -1
    if fd >= 0 and not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise StoreError(f"the store's lock {path} is not a regular file; remove it")
    handle = os.fdopen(fd, "a+b") if fd >= 0 else None
    if handle is None:
        yield
        return
    with handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _revision(bind: Any, tables: set[str]) -> str:
    """The store's schema revision (a store of release 2, which had none: its
    `schema_info` version's); a revision this StackArena does not know is a newer
    release's, and refused."""
    if "alembic_version" in tables:
        revision = _scalar(bind, "SELECT version_num FROM alembic_version")
    else:
        revision = f"v{_scalar(bind, f'SELECT version FROM {LEGACY_TABLE}') or 2}"
    if revision not in REVISIONS:
        raise StoreError(
            f"the store has schema revision {revision}, newer than this StackArena's "
            f"{HEAD}; upgrade StackArena"
        )
    return str(revision)


def _scalar(bind: Any, sql: str) -> Any:
    """The first column of the first row of `sql` on an engine or a connection."""
    if isinstance(bind, Engine):
        with bind.connect() as connection:
            return connection.exec_driver_sql(sql).scalar()
    return bind.exec_driver_sql(sql).scalar()


MIGRATIONS = Path(__file__).resolve().parent / "migrations"


def _alembic(bind: Any) -> Any:
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.attributes["connection"] = bind
    return config


def _create_or_upgrade(bind: Any) -> None:
    """A new store: every table, stamped with the newest revision. A store of an earlier
    release: its Alembic migrations, from its revision (release 2's: stamped first)."""
    from alembic import command

    tables = set(inspect(bind).get_table_names())
    if not tables & {"alembic_version", LEGACY_TABLE}:
        Base.metadata.create_all(bind)
        command.stamp(_alembic(bind), HEAD)
        return
    revision = _revision(bind, tables)
    if "alembic_version" not in tables:  # made before migrations shipped
        command.stamp(_alembic(bind), revision)
    if revision != HEAD:
        command.upgrade(_alembic(bind), HEAD)
