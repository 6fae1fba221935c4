"""One way into Ray for the driver: join a cluster, or start a local one."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stackarena.platform.core.version import code_fingerprint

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


@dataclass(frozen=True)
class Placement:
    """What each training or tournament task asks Ray for: a CPU, a share of a GPU
    (`--gpus-per-task`, fractional: 0.25 packs four tasks on one GPU, and Ray sets
    CUDA_VISIBLE_DEVICES), and custom resources (`--task-resource worker_node=1` keeps
    tasks on the nodes started with that resource)."""

    gpus: float = 0.0
    resources: tuple[tuple[str, float], ...] = ()

    def options(self) -> dict[str, Any]:
        out: dict[str, Any] = {"num_cpus": 1, "num_gpus": self.gpus}
        if self.resources:
            out["resources"] = dict(self.resources)
        return out


def check_cluster(need_gpu: bool = False, expected: tuple[str, str] | None = None) -> None:
    """On a joined cluster: refuse nodes that run other StackArena code than the driver
    (`expected`, default: this process's `code_fingerprint()`), and `--device cuda`
    where Ray sees no GPU (one line each)."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    if need_gpu and ray.cluster_resources().get("GPU", 0) <= 0:
        raise RayStartError("--device cuda: no GPU is visible to the Ray cluster")
    mine = expected or code_fingerprint()
    probe = ray.remote(num_cpus=0)(code_fingerprint.__wrapped__)  # each node's own
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    refs = [
        probe.options(
            scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
        ).remote()
        for n in nodes
    ]
    for node, theirs in zip(nodes, ray.get(refs, timeout=120), strict=True):
        if tuple(theirs) != mine:
            raise RayStartError(
                f"node {node.get('NodeManagerAddress')} runs stackarena {theirs[0]} (code "
                f"{theirs[1][:12]}), the driver {mine[0]} (code {mine[1][:12]}): install the "
                "same StackArena on every node"
            )


def probe_cluster(
    address: str,
    need_gpu: bool = False,
    expected: tuple[str, str] | None = None,
    stay: bool = False,
) -> None:
    """Join the cluster at `address` and check it (`check_cluster`): done by the CLI
    before it writes anything. With `stay`, the connection is kept for the work that
    follows in this process (the CLI: joining the same cluster twice in one process
    is what Ray does least reliably); otherwise it is left."""
    import ray

    if not stay:
        with ray_session(address, 1, check=False):
            check_cluster(need_gpu, expected)
        return
    check_address(address)
    try:
        ray.init(address=address, logging_level=logging.ERROR, log_to_driver=False)
    except Exception as error:
        lines = str(error).strip().splitlines()
        raise RayStartError(
            f"could not join the Ray cluster at {address}: {lines[0] if lines else error}"
        ) from None
    try:
        check_cluster(need_gpu, expected)
    except BaseException:
        ray.shutdown()
        raise


_SHARED: list[Path | None] = []  # inside `shared_ray`: the local session's record, once one started


@contextmanager
def shared_ray() -> Iterator[None]:
    """One Ray session for the block's commands (a study's steps): the first
    `ray_session` that starts a local Ray keeps it for the next, and it is shut down at
    the block's end. A step with nothing to do still starts no Ray."""
    _SHARED.append(None)
    try:
        yield
    finally:
        record = _SHARED.pop()
        ray = sys.modules.get("ray")
        if ray is not None and ray.is_initialized() and not _SHARED:
            ray.shutdown()
        if record is not None:
            record.unlink(missing_ok=True)


@contextmanager
def ray_session(address: str | None, workers: int, check: bool = False) -> Iterator[None]:
    """Join the Ray cluster at `address`, or start a local one of `workers` CPUs; shut
    down only what this started (an already initialized Ray is used as it is), and not
    that inside `shared_ray`."""
    import ray

    owns_ray = not ray.is_initialized()
    record: Path | None = None
    if owns_ray:
        check_address(address)
        if address is None:
            reap_stale_sessions()
        try:
            ray.init(  # "local": a Ray of its own, never one `ray start` left running here
                address=address or "local",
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
        if check and address is not None:
            check_cluster()
        yield
    finally:
        if owns_ray and _SHARED:  # kept for the next command of the block
            _SHARED[-1] = record
        elif owns_ray:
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


def reap_stale_sessions(wait: float = 5.0) -> int:
    """End the processes of local clusters whose driver died (a SIGKILL leaves Ray's
    agents running for minutes), waiting up to `wait` seconds for them to be gone;
    return how many were ended."""
    ended: list[tuple[int, int]] = []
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
                    ended.append((pid, started))
        path.unlink(missing_ok=True)
    deadline = time.monotonic() + wait
    while any(_alive(pid, started) for pid, started in ended) and time.monotonic() < deadline:
        time.sleep(0.05)
    return len(ended)


def _alive(pid: int, started: int) -> bool:
    """Whether process `pid`, started at `started`, still runs (a zombie does not)."""
    try:
        return _start_time(pid) == started and _stat(pid)[0] != "Z"
    except (OSError, ValueError, IndexError):
        return False
