"""One driver per sweep or tournament: a lease row in the store, kept by a heartbeat.

A driver takes the lease of its resource (`sweep:<name>`, `tournament:<name>`) before
it writes anything else and gives it back at the end. A second driver for the same
resource is refused in one line that names the owner. A lease whose owner is gone (a
dead process on this host, or no heartbeat for `STALE_AFTER` seconds from another
host) is taken over, so a killed driver never blocks the rerun.
"""

from __future__ import annotations

import datetime as dt
import os
import secrets
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import delete, update
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from stackarena.platform.core.store import Lease, StoreError, utcnow

HEARTBEAT = 10.0  # seconds between heartbeats
STALE_AFTER = 60.0  # a lease without a heartbeat for this long is taken over


class LeaseError(StoreError):
    """Another live driver holds the lease (one line for the user)."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _aware(t: dt.datetime) -> dt.datetime:
    return t if t.tzinfo is not None else t.replace(tzinfo=dt.timezone.utc)


def _stale(lease: Lease, now: dt.datetime) -> bool:
    if lease.host == socket.gethostname() and not _alive(lease.pid):
        return True
    return (now - _aware(lease.heartbeat)).total_seconds() > STALE_AFTER


def acquire(engine: Engine, resource: str, what: str) -> str:
    """Take the lease of `resource` and return the owner token; LeaseError if held."""
    host, pid = socket.gethostname(), os.getpid()
    owner = f"{host}:{pid}:{secrets.token_hex(4)}"
    for _ in range(3):
        now = utcnow()
        try:
            with Session(engine) as session, session.begin():
                row = Lease(resource=resource, owner=owner, host=host, pid=pid, heartbeat=now)
                session.add(row)
            return owner
        except IntegrityError:
            pass
        with Session(engine) as session, session.begin():
            held = session.get(Lease, resource)
            if held is None:
                continue  # given back meanwhile: try again
            if not _stale(held, now):
                age = (now - _aware(held.heartbeat)).total_seconds()
                raise LeaseError(
                    f"{what} is being run by another driver (host {held.host}, pid "
                    f"{held.pid}, last heartbeat {age:.0f}s ago); wait for it or stop it"
                )
            taken: Any = session.execute(
                update(Lease)
                .where(Lease.resource == resource, Lease.owner == held.owner)
                .values(owner=owner, host=host, pid=pid, heartbeat=now)
            )
            if taken.rowcount == 1:
                return owner
    raise LeaseError(f"{what}: could not take its lease (other drivers keep starting)")


def check_free(engine: Engine, resource: str, what: str) -> None:
    """Refuse now (reading only) if a live driver holds `resource`: a command can say so
    before it prints or writes anything."""
    with Session(engine) as session:
        held = session.get(Lease, resource)
    now = utcnow()
    if held is not None and not _stale(held, now):
        age = (now - _aware(held.heartbeat)).total_seconds()
        raise LeaseError(
            f"{what} is being run by another driver (host {held.host}, pid {held.pid}, "
            f"last heartbeat {age:.0f}s ago); wait for it or stop it"
        )


def release(engine: Engine, resource: str, owner: str) -> None:
    with Session(engine) as session, session.begin():
        session.execute(delete(Lease).where(Lease.resource == resource, Lease.owner == owner))


@contextmanager
def lease(engine: Engine, resource: str, what: str) -> Iterator[str]:
    """Hold the lease of `resource` for the block, with a heartbeat thread."""
    owner = acquire(engine, resource, what)
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(HEARTBEAT):
            try:
                with Session(engine) as session, session.begin():
                    session.execute(
                        update(Lease)
                        .where(Lease.resource == resource, Lease.owner == owner)
                        .values(heartbeat=utcnow())
                    )
            except Exception:  # a busy store: the next beat tries again
                continue

    thread = threading.Thread(target=beat, name=f"lease {resource}", daemon=True)
    thread.start()
    try:
        yield owner
    finally:
        stop.set()
        thread.join(timeout=5)
        release(engine, resource, owner)
