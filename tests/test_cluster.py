"""Beyond one machine: a Ray cluster whose worker node cannot see the driver's files.

The head node (the driver's, no CPUs for tasks) and a worker node are started with
`ray start` on this machine; the worker node runs in its own mount namespace with an
empty tmpfs over the driver's root, and every task asks for the `worker_node` resource
only it has. Checkpoints, the state a run resumes from and tournament trajectories all
travel through Ray; the driver writes every file under its root.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import pytest
from conftest import TINY_SET, TINY_SWEEP, end_processes_of

pytestmark = pytest.mark.ray  # every test here starts a `ray start` head

PLATFORM = [sys.executable, "-c", "from stackarena.platform.cli.main import main; main()"]
RAY = str(Path(sys.executable).with_name("ray"))
TINY, SWEEP = TINY_SET, TINY_SWEEP
PG_URL = os.environ.get("STACKARENA_TEST_PG_URL")


def namespaces_allowed() -> str | None:
    if os.geteuid() != 0:
        return "mount namespaces need root"
    probe = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "true"], capture_output=True
    )
    return None if probe.returncode == 0 else f"unshare -m: {probe.stderr.decode().strip()}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli(args: list[str], root: Path, failpoint: str = "", **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "STACKARENA_FAILPOINT": failpoint}
    return subprocess.run(
        [*PLATFORM, *args, "--root", str(root)], capture_output=True, text=True, env=env, **kw
    )


@pytest.fixture
def cluster(tmp_path: Path):
    reason = namespaces_allowed()
    if reason:
        pytest.skip(reason)
    root = tmp_path / "arena"
    root.mkdir()
    port = free_port()
    # a session folder of its own (short: Ray's socket paths are bounded), so that the
    # teardown ends this cluster's processes only, never another Ray on the machine
    session = tempfile.mkdtemp(prefix="rt", dir="/tmp")
    head = subprocess.run(
        [RAY, "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1", "--num-cpus=0",
         '--resources={"driver_node": 1}', "--include-dashboard=false", "--disable-usage-stats",
         f"--temp-dir={session}"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert head.returncode == 0, head.stderr
    hidden = (
        f"mount -t tmpfs tmpfs {root} && exec {RAY} start --address=127.0.0.1:{port} "
        "--node-ip-address=127.0.0.1 --num-cpus=2 --resources='{\"worker_node\": 100}' --block"
    )
    worker = subprocess.Popen(
        ["unshare", "-m", "--propagation", "private", "sh", "-c", hidden],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    count = (
        f"import ray; ray.init(address='127.0.0.1:{port}', logging_level='ERROR'); "
        "print(sum(n['Alive'] for n in ray.nodes()))"
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        alive = subprocess.run([sys.executable, "-c", count], capture_output=True, text=True)
        if alive.stdout.strip() == "2":
            break
        time.sleep(1)
    else:
        pytest.fail("the worker node did not join")
    try:
        yield root, f"127.0.0.1:{port}"
    finally:
        os.killpg(worker.pid, signal.SIGTERM)
        worker.wait(timeout=60)
        end_processes_of(session, f":{port}")
        shutil.rmtree(session, ignore_errors=True)


def stored_files_match(root: Path) -> int:
    """Every checkpoint and trajectory the store names is under the root, sha256 intact."""
    with sqlite3.connect(root / "arena.db") as c:
        files = c.execute("select path, sha256 from checkpoints").fetchall()
        files += c.execute(
            "select trajectory, sha256 from games where trajectory is not null"
        ).fetchall()
    for path, sha in files:
        assert hashlib.sha256((root / path).read_bytes()).hexdigest() == sha, path
    return len(files)


@pytest.mark.slow
def test_a_cluster_whose_worker_cannot_see_the_root(cluster, tmp_path: Path) -> None:
    root, address = cluster
    on_worker = [f"--address={address}", "--task-resource=worker_node=1"]
    # the reference: the same sweep, in-process
    reference = tmp_path / "reference"
    assert cli([*SWEEP, "--no-ray"], reference).returncode == 0
    # killed just after its first checkpoint is stored, then resumed on the worker node
    killed = cli([*SWEEP, *on_worker], root, failpoint="sweep:committed@1")
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    with sqlite3.connect(root / "arena.db") as c:
        assert c.execute("select count(*) from checkpoints").fetchone()[0] == 1
    done = cli([*SWEEP, *on_worker], root)
    assert done.returncode == 0, done.stderr
    played = cli(["tournament", "round-robin", "k", "--games", "2", *on_worker], root)
    assert played.returncode == 0, played.stderr
    report = cli(["report", "k", "--format", "html"], root)
    assert report.returncode == 0, report.stderr
    assert stored_files_match(root) == 6 + 2  # 3 checkpoints × 2 runs, a trajectory a pairing
    with sqlite3.connect(root / "arena.db") as c, sqlite3.connect(reference / "arena.db") as r:
        query = "select r.key, m.step, m.name, m.value from metrics m join runs r on " \
                "r.id = m.run_id where m.name not like 'perf/%' order by 1, 2, 3, m.id"  # fmt: skip
        assert c.execute(query).fetchall() == r.execute(query).fetchall()
        query = "select r.key, c.step, c.sha256 from checkpoints c join runs r on r.id = c.run_id"
        assert sorted(c.execute(query)) == sorted(r.execute(query))


@pytest.mark.slow
def test_a_node_with_other_code_is_refused(cluster, tmp_path: Path) -> None:
    from stackarena.platform.core.ray_session import RayStartError, code_fingerprint, probe_cluster

    root, address = cluster
    probe_cluster(address)  # the same code everywhere: accepted
    other = ("0.0.0-other", "0" * 64)  # a driver whose code differs from the nodes'
    with pytest.raises(RayStartError, match="install the same StackArena on every node"):
        probe_cluster(address, expected=other)
    from importlib.metadata import version

    assert code_fingerprint()[0] == version("stackarena")
    gpu = cli([*SWEEP, f"--address={address}", "--device=cuda"], root)
    assert gpu.returncode == 2 and "no GPU is visible to the Ray cluster" in gpu.stderr
    assert not (root / "arena.db").exists()  # refused before anything was written


@pytest.mark.postgres
@pytest.mark.skipif(not PG_URL, reason="STACKARENA_TEST_PG_URL is not set (.ci/run starts one)")
def test_two_drivers_write_one_postgresql_store_at_once(tmp_path: Path) -> None:
    import sqlalchemy as sa

    assert PG_URL is not None
    run = uuid.uuid4().hex[:12]  # a PostgreSQL store may outlive one test run
    names = [f"pg-a-{run}", f"pg-b-{run}"]
    drivers = [
        subprocess.Popen(
            [
                *PLATFORM,
                *SWEEP[:3],
                name,
                *SWEEP[4:],
                "--no-ray",
                "--db",
                PG_URL,
                "--root",
                str(tmp_path / name),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name in names
    ]
    outputs = [d.communicate(timeout=600) for d in drivers]
    assert [d.returncode for d in drivers] == [0, 0], outputs
    from stackarena.platform.core.store import open_store

    engine = open_store(PG_URL)
    with engine.connect() as c:
        for name in names:
            runs = c.execute(
                sa.text(
                    "select count(*) from runs join sweeps on sweeps.id = runs.sweep_id where "
                    "sweeps.name = :n and runs.status = 'done'"
                ),
                {"n": name},
            ).scalar()
            assert runs == 2
        assert c.execute(sa.text("select count(*) from leases")).scalar() == 0  # given back
    engine.dispose()
