"""One way into Ray for the driver: join a cluster, or start a local one."""

from __future__ import annotations

import logging
import socket
from collections.abc import Iterator
from contextlib import contextmanager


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
    if owns_ray:
        check_address(address)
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
    try:
        yield
    finally:
        if owns_ray:
            ray.shutdown()
