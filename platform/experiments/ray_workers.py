"""The Ray side of a sweep: the training task and the board it reports to.

Imported only when a sweep runs on Ray, never at import time of the package.
"""

from __future__ import annotations

from typing import Any

import ray

from stackarena.platform.experiments.worker import execute_pack


@ray.remote(num_cpus=0)
class Board:
    """Collects the workers' records until the driver drains them."""

    def __init__(self) -> None:
        self.records: list[tuple[str, dict[str, Any]]] = []
        self.confirmed: dict[str, int] = {}

    def report(self, kind: str, record: dict[str, Any]) -> int | None:
        """Queue a record; return the run's last checkpoint step the store confirmed."""
        self.records.append((kind, record))
        return self.confirmed.get(record["key"])

    def confirm(self, key: str, step: int) -> None:
        self.confirmed[key] = max(step, self.confirmed.get(key, 0))

    def drain(self) -> list[tuple[str, dict[str, Any]]]:
        out, self.records = self.records, []
        return out


def make_board() -> Any:
    """The board, on the driver's node: the records (and checkpoint files) that the
    workers send travel once, to the driver that writes them."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    here = ray.get_runtime_context().get_node_id()
    return Board.options(  # type: ignore[attr-defined]
        scheduling_strategy=NodeAffinitySchedulingStrategy(here, soft=False)
    ).remote()


@ray.remote(num_cpus=1, max_retries=0)
def train_task(jobs: list[dict[str, Any]], board: Any) -> list[dict]:
    """Train a pack of runs of one setting as one population (`execute_pack`)."""

    def report(kind: str, record: dict[str, Any]) -> int | None:
        ref = board.report.remote(kind, record)
        if kind == "checkpoint":  # raises once the driver is gone: the run stops
            return ray.get(ref)
        return None

    return execute_pack(jobs, report)
