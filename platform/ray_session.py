"""One way into Ray for the driver: join a cluster, or start a local one."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def ray_session(address: str | None, workers: int) -> Iterator[None]:
    """Join the Ray cluster at `address`, or start a local one of `workers` CPUs; shut
    down only what this started (an already initialized Ray is used as it is)."""
    import ray

    owns_ray = not ray.is_initialized()
    if owns_ray:
        ray.init(
            address=address,
            num_cpus=None if address else workers,
            include_dashboard=False,
            logging_level=logging.ERROR,
            log_to_driver=False,
        )
    try:
        yield
    finally:
        if owns_ray:
            ray.shutdown()
