"""The Ray side of a tournament; imported only when one runs on Ray."""

from __future__ import annotations

from typing import Any

import ray

from stackarena.tournaments.play import play_job


@ray.remote(num_cpus=1, max_retries=0)
def play_task(job: dict[str, Any]) -> list[dict[str, Any]]:
    return play_job(job)
