"""One way into Ray for the driver: join a cluster, or start a local one."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

# Local clusters this platform started, one file per driver: {driver pid, session dir}.
SESSIONS = Path(tempfile.gettempdir()) / "stackarena-ray"


class RayStartError(RuntimeError):
    """Ray could not be started or joined (one line for the user)."""


def check_address(address: str | None, timeout: float = 5.0) -> None:
    """Refuse a cluster address whose head cannot be reached, within `timeout` seconds
    (before anything is written; Ray itself would retry for minutes)."""
    if address is None or address == "auto":
        return
    host_port = address.removeprefix("ray://")
    host, sep, port = host_port.rpartition(":")
    if not sep or not port.isdigit():
        raise RayStartError(f"--address: expected HOST:PORT, got {address!r}")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except OSError as error:
        raise RayStartError(
            f"--address: cannot reach a Ray cluster at {address} ({error.strerror or error})"
        ) from None


@contextmanager
def ray_session(address: str | None, workers: int) -> Iterator[None]:
    """Join the Ray cluster at `address`, or start a local one of `workers` CPUs; shut
    down only what this started (an already initialized Ray is used as it is)."""
    import ray

    owns_ray = not ray.is_initialized()
    record: Path | None = None
    if owns_ray:
        check_address(address)
        if address is None:
            reap_stale_sessions()
        try:
            ray.init(
                address=address,
                num_cpus=None if address else workers,
                include_dashboard=False,
                logging_level=logging.ERROR,
                log_to_driver=False,
            )
        except Exception as error:  # Ray raises several kinds; the user needs one line
            lines = str(error).strip().splitlines()
            reason = lines[0] if lines else type(error).__name__
            where = f"join the Ray cluster at {address}" if address else "start a local Ray"
            raise RayStartError(f"could not {where}: {reason}") from None
        if address is None:
            record = _record_session()
    try:
        yield
    finally:
        if owns_ray:
            ray.shutdown()
        if record is not None:
            record.unlink(missing_ok=True)


def _record_session() -> Path | None:
    """Note the processes of this driver's local cluster (its descendants, with their
    start times), so that a rerun after a kill can end them."""
    try:
        SESSIONS.mkdir(parents=True, exist_ok=True)
        path = SESSIONS / f"{os.getpid()}.json"
        processes = [[pid, _start_time(pid)] for pid in _descendants(os.getpid())]
        path.write_text(json.dumps({"driver": os.getpid(), "processes": processes}))
        return path
    except OSError:  # no /proc, or no room: nothing to clean up later, nothing lost
        return None


def _stat(pid: int) -> list[str]:
    text = Path(f"/proc/{pid}/stat").read_text()
    return text[text.rindex(")") + 2 :].split()  # the fields after the command name


def _start_time(pid: int) -> int:
    return int(_stat(pid)[19])  # field 22 of /proc/PID/stat: start time in clock ticks


def _descendants(root: int) -> list[int]:
    parents: dict[int, int] = {}
    for proc in Path("/proc").glob("[0-9]*"):
        with contextlib.suppress(OSError, ValueError, IndexError):
            parents[int(proc.name)] = int(_stat(int(proc.name))[1])
    found, frontier = [], [root]
    while frontier:
        parent = frontier.pop()
        children = [pid for pid, ppid in parents.items() if ppid == parent]
        found += children
        frontier += children
    return found


def reap_stale_sessions() -> int:
    """End the processes of local clusters whose driver died (a SIGKILL leaves Ray's
    agents running for minutes); return how many were ended."""
    ended = 0
    for path in SESSIONS.glob("*.json") if SESSIONS.is_dir() else []:
        try:
            info = json.loads(path.read_text())
            driver, processes = int(info["driver"]), info["processes"]
        except (OSError, ValueError, KeyError, TypeError):
            path.unlink(missing_ok=True)
            continue
        if Path(f"/proc/{driver}").exists():
            continue  # that driver still runs: its cluster is its own
        for pid, started in processes:
            with contextlib.suppress(OSError, ValueError, IndexError):
                if _start_time(pid) == started:  # the same process, not a reused pid
                    os.kill(pid, signal.SIGKILL)
                    ended += 1
        path.unlink(missing_ok=True)
    return ended
