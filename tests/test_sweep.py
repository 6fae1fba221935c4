"""`platform sweep` and `platform runs` through the real CLI, the store and Ray."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import pytest
from conftest import end_processes_of, tiny_runs
from typer.testing import CliRunner

from stackarena.agents.solvers import STAT_NAMES
from stackarena.platform.cli.main import app, main
from stackarena.platform.core.store import default_url
from stackarena.platform.experiments.grid import Grid, runs
from stackarena.platform.experiments.sweep import SweepRequest, run_sweep

TINY = [
    "--set",
    "warmup_steps=100",
    "--set",
    "update_after=50",
    "--set",
    "hidden=16,16",
    "--set",
    "batch_size=16",
    "--set",
    "log_every=100",
    "--set",
    "buffer_size=5000",
]
PLATFORM = [sys.executable, "-c", "from stackarena.platform.cli.main import main; main()"]


def counts(db: Path) -> dict[str, int]:
    with sqlite3.connect(db) as c:
        return {
            t: c.execute(f"select count(*) from {t}").fetchone()[0]
            for t in ["sweeps", "runs", "checkpoints", "metrics"]
        }


def cli(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*PLATFORM, *args], capture_output=True, text=True, cwd=cwd, timeout=timeout
    )


@pytest.mark.ray
def test_tiny_sweep_through_the_cli_on_ray(tmp_path: Path) -> None:
    root = tmp_path / "arena"
    args = [
        "sweep",
        "cartpoles",
        "--algo",
        "maddpg,st-maddpg",
        "--leader",
        "0",
        "--lambda",
        "1",
        "--seeds",
        "2",
        "--steps",
        "300",
        "--set",
        "checkpoint_every=150",
        *TINY,
        "--root",
        str(root),
        "--workers",
        "2",
    ]
    done = cli(*args)
    assert done.returncode == 0, done.stderr
    assert "4 runs trained, 0 already done, 0 failed" in done.stdout
    c = counts(root / "arena.db")
    assert c["sweeps"] == 1 and c["runs"] == 4 and c["checkpoints"] == 8  # at 150 and 300
    with sqlite3.connect(root / "arena.db") as db:
        per_run = db.execute(
            "select run_id, count(*) from metrics where name='update/critic_loss' group by run_id"
        ).fetchall()
        assert [n for _, n in per_run] == [3, 3, 3, 3]  # logged at 100, 200, 300
        assert db.execute("select count(*) from runs where status='done'").fetchone()[0] == 4
    again = cli(*args)
    assert "0 runs trained, 4 already done" in again.stdout
    assert counts(root / "arena.db") == c
    listed = cli("runs", "--json", "--root", str(root))
    rows = listed_rows = json.loads(listed.stdout)
    assert {r["setting"] for r in rows} == {"maddpg", "st-maddpg-leader0-lam1"}
    assert all(r["steps_done"] == 300 for r in rows)
    other = cli(*[a if a != "300" else "400" for a in args])  # what the runs share
    assert other.returncode == 2 and "steps: 300 → 400" in other.stderr, other.stderr
    assert "--name" in other.stderr and counts(root / "arena.db") == c
    grown = cli(*[a if a != "2" else "3" for a in args])  # a third seed: two new runs
    assert "2 runs trained, 4 already done, 0 failed" in grown.stdout, grown.stderr
    rows = json.loads(cli("runs", "--json", "--root", str(root)).stdout)
    assert sorted(r["seed_index"] for r in rows) == [0, 0, 1, 1, 2, 2]
    assert {r["key"] for r in listed_rows} <= {r["key"] for r in rows}  # the first four stay


def stored_checkpoints(db: Path) -> int:
    """The checkpoint rows the store holds: 0 until the store and its schema exist (the
    driver makes them after it starts; polling must not race it)."""
    if not db.exists():
        return 0
    try:
        with sqlite3.connect(db, timeout=5) as c:
            return c.execute("select count(*) from checkpoints").fetchone()[0]
    except sqlite3.OperationalError:  # no such table yet (the schema is being made)
        return 0


@pytest.mark.ray
def test_sigkill_mid_run_then_rerun_finishes_without_lost_or_repeated_work(tmp_path: Path) -> None:
    root = tmp_path / "arena"
    args = [
        *PLATFORM,
        "sweep",
        "cartpoles",
        "--algo",
        "maddpg",
        "--seeds",
        "1",
        "--steps",
        "3000",
        "--set",
        "checkpoint_every=500",
        *TINY,
        "--root",
        str(root),
        "--workers",
        "1",
    ]
    proc = subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
    )
    db = root / "arena.db"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and stored_checkpoints(db) < 2:
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    with sqlite3.connect(db) as c:
        killed_at = c.execute("select max(step) from checkpoints").fetchone()[0]
        status = c.execute("select status from runs").fetchone()[0]
    assert 1000 <= killed_at < 3000 and status == "running", (killed_at, status)
    done = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    with sqlite3.connect(db) as c:
        runs = c.execute("select count(*), max(attempts) from runs").fetchone()
        assert runs == (1, 2), (runs, done.stderr)
        steps = [s for (s,) in c.execute("select step from checkpoints order by step")]
        assert steps == list(range(500, 3001, 500)), (steps, done.stderr)  # none twice, none lost
        logged = [
            s
            for (s,) in c.execute(
                "select step from metrics where name='update/critic_loss' order by step"
            )
        ]
        assert logged == list(range(100, 3001, 100)), logged
        # states before the last checkpoint the store had confirmed are pruned (how far the
        # confirmation lags depends on timing, so only that some were)
        state_files = sorted(p.name for p in root.glob("runs/*/*/state-*.pt"))
        assert state_files[-1] == "state-000003000.pt" and len(state_files) < len(steps)


def test_same_seed_same_final_metrics(tmp_path: Path) -> None:
    grid = Grid(
        "CompetitiveCartpoles-v0",
        ("st-maddpg",),
        (1,),
        (1.0,),
        1,
        300,
        tiny_runs(),
        {},
    )
    finals = []
    for name in ["a", "b"]:
        root = tmp_path / name
        run_sweep(SweepRequest(grid, "same", root, default_url(root)), use_ray=False)
        with sqlite3.connect(root / "arena.db") as c:
            finals.append(
                c.execute(
                    "select name, value from metrics where step=300 and "
                    "name not like 'perf/%' order by name"
                ).fetchall()
            )
    assert finals[0] == finals[1] and len(finals[0]) > 5
    assert runs(grid, "same")[0].config.seed == runs(grid, "same")[0].config.seed


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["sweep", "cartpole"], "unknown env 'cartpole'"),
        (["sweep", "cartpoles", "--lambda", "50,,x"], "empty entry"),
        (["sweep", "cartpoles", "--lambda", "50,x"], "'x' is not a non-negative number"),
        (["sweep", "cartpoles", "--lambda", "-1"], "not a non-negative number"),
        (["sweep", "cartpoles", "--lambda", "inf"], "not a non-negative number"),
        (["sweep", "cartpoles", "--lambda", "１０"], "ASCII digits"),
        (["sweep", "cartpoles", "--leader", "2"], "leaders are 0 and 1"),
        (["sweep", "cartpoles", "--seeds", "0"], "--seeds must be ≥ 1"),
        (["sweep", "cartpoles", "--set", "bogus=1"], "unknown key 'bogus'"),
        (["sweep", "cartpoles", "--set", "batch_size=x"], "not a valid int"),
        (["sweep", "cartpoles", "--env-option", "force_ratio=0"], "force_ratio must be"),
        (["sweep", "cartpoles", "--db", "nosuchdriver://x"], "database"),
        (["sweep", "cartpoles", "--db", "postgresql://u:p@127.0.0.1:1/x"], "cannot reach"),
    ],
)
def test_bad_input_one_line_exit_2_nothing_written(args, message, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, [*args, "--root", str(tmp_path / "arena")])
    if result.exit_code != 2:  # UsageError leaves through main(); run it the same way
        with pytest.raises(SystemExit) as exit_info:
            main([*args, "--root", str(tmp_path / "arena")])
        assert exit_info.value.code == 2
    assert not (tmp_path / "arena").exists()
    assert list(tmp_path.iterdir()) == []


def test_bad_input_message_is_one_line(tmp_path: Path) -> None:
    done = cli("sweep", "cartpoles", "--lambda", "50,,x", "--root", str(tmp_path / "a"))
    assert done.returncode == 2
    assert done.stderr.strip() == "error: --lambda: empty entry in '50,,x'"
    assert not (tmp_path / "a").exists()


def test_unwritable_root_is_refused(tmp_path: Path) -> None:
    locked = tmp_path / "locked"
    locked.mkdir()
    (tmp_path / "file").write_text("x")
    done = cli("sweep", "cartpoles", "--root", str(tmp_path / "file"))
    assert done.returncode == 2 and "not a directory" in done.stderr
    if os.geteuid() != 0:  # root writes anywhere
        locked.chmod(0o500)
        done = cli("sweep", "cartpoles", "--root", str(locked / "arena"))
        assert done.returncode == 2 and "not writable" in done.stderr


def test_dry_run_prints_the_paper_grid_and_writes_nothing(tmp_path: Path) -> None:
    done = cli(
        "sweep",
        "cartpoles",
        "--lambda",
        "50,500,1000",
        "--seeds",
        "10",
        "--dry-run",
        "--root",
        str(tmp_path / "a"),
    )
    assert done.returncode == 0
    assert "70 runs" in done.stdout  # MADDPG + 2 leaders × 3 λ = 7 settings × 10 seeds
    assert not (tmp_path / "a").exists()


PG_URL = os.environ.get("STACKARENA_TEST_PG_URL")


@pytest.mark.postgres
@pytest.mark.skipif(not PG_URL, reason="STACKARENA_TEST_PG_URL is not set (.ci/run starts one)")
def test_store_on_postgresql(tmp_path: Path) -> None:
    import sqlalchemy as sa

    assert PG_URL is not None
    grid = Grid(
        "CompetitiveCartpoles-v0",
        ("maddpg",),
        (0,),
        (1.0,),
        2,
        200,
        tiny_runs(checkpoint_every=100),
        {},
    )
    name = f"pg-{uuid.uuid4().hex[:12]}"  # a PostgreSQL store may outlive one test run
    request = SweepRequest(grid, name, tmp_path, PG_URL)
    first = run_sweep(request, use_ray=False)
    again = run_sweep(request, use_ray=False)
    assert (first.done, again.done, again.skipped) == (2, 0, 2)
    from stackarena.platform.core.store import open_store

    engine = open_store(PG_URL)
    with engine.connect() as c:
        sweep_id = c.execute(sa.text("select id from sweeps where name=:n"), {"n": name}).scalar()
        runs_n = c.execute(sa.text("select count(*) from runs where sweep_id=:s"), {"s": sweep_id})
        ckpt_query = sa.text(
            "select count(*) from checkpoints join runs on runs.id = checkpoints.run_id "
            "where sweep_id=:s"
        )
        ckpt_n = c.execute(ckpt_query, {"s": sweep_id})
        assert (runs_n.scalar(), ckpt_n.scalar()) == (2, 4)
    engine.dispose()


@pytest.mark.ray
def test_sweep_joins_a_running_ray_cluster(tmp_path: Path) -> None:
    ray_cli = Path(sys.executable).with_name("ray")
    port = "6388"
    session = tempfile.mkdtemp(prefix="rt", dir="/tmp")
    started = subprocess.run(
        [
            str(ray_cli),
            "start",
            "--head",
            "--node-ip-address=127.0.0.1",
            f"--port={port}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--disable-usage-stats",
            f"--temp-dir={session}",  # its own: the teardown ends this cluster only
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert started.returncode == 0, started.stderr
    try:
        root = tmp_path / "arena"
        done = cli(
            "sweep",
            "cartpoles",
            "--algo",
            "maddpg",
            "--seeds",
            "2",
            "--steps",
            "200",
            "--set",
            "checkpoint_every=200",
            *TINY,
            "--root",
            str(root),
            "--address",
            f"127.0.0.1:{port}",
        )
        assert done.returncode == 0, done.stderr
        assert "2 runs trained" in done.stdout
        status = subprocess.run(
            [str(ray_cli), "status", f"--address=127.0.0.1:{port}"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert status.returncode == 0  # the cluster outlives the sweep that joined it
        assert counts(root / "arena.db")["checkpoints"] == 2
    finally:
        end_processes_of(session, f":{port}")
        shutil.rmtree(session, ignore_errors=True)


def test_progress_shows_no_rate_before_any_run_has_reported_a_step() -> None:
    from stackarena.platform.core.progress import Progress

    progress = Progress(quiet=True)
    progress.begin(total=2, done=0, steps_per_run=100, keys=["a", "b"])
    progress.finish("a", ok=True)  # shorter than one log interval: no step was reported
    assert "| - env steps/s |" in progress.summary()
    progress.step("b", 10)
    progress.step("b", 60)
    assert "| - env steps/s |" not in progress.summary()
    assert "runs 1/2 done, 1 running, 0 failed" in progress.summary()


def _stored_runs(db: Path) -> dict:
    """Per run key: its row, its checkpoints' steps and files, its metrics."""
    with sqlite3.connect(db) as c:
        out = {}
        for run_id, key, *row in c.execute(
            "select id, key, setting, seed_index, seed, status, steps_done from runs"
        ):
            files = c.execute(
                "select step, path from checkpoints where run_id=? order by step", (run_id,)
            ).fetchall()
            metrics = c.execute(
                "select step, name, value from metrics where run_id=? and name not like "
                "'perf/%' order by step, name",
                (run_id,),
            ).fetchall()
            out[key] = (row, files, metrics)
    return out


def test_a_packed_sweep_stores_what_an_unpacked_one_does(tmp_path: Path) -> None:
    """8 seeds of 2 settings trained as 2 populations of 4 on Ray, against one run at a
    time in-process: the same runs, keys, seeds, checkpoint steps and files, metric names
    and steps. Values agree to float32 rounding: a batched product of 4 members sums in
    another order than 4 products of one (bit-equal in float64, see test_population), by
    which CG's early stop may come one iteration apart in an update."""
    base = ["sweep", "cartpoles", "--algo", "maddpg,st-maddpg", "--leader", "0", "--lambda",
            "1", "--seeds", "4", "--steps", "300", "--set", "checkpoint_every=150", *TINY,
            "--name", "same"]  # fmt: skip
    packed = cli(*base, "--pack", "4", "--workers", "2", "--root", str(tmp_path / "packed"))
    assert packed.returncode == 0, packed.stderr
    alone = cli(*base, "--pack", "1", "--no-ray", "--root", str(tmp_path / "alone"))
    assert alone.returncode == 0, alone.stderr
    a, b = (
        _stored_runs(tmp_path / "packed" / "arena.db"),
        _stored_runs(tmp_path / "alone" / "arena.db"),
    )
    assert len(a) == 8 and a.keys() == b.keys()
    for key in a:
        (row_a, files_a, metrics_a), (row_b, files_b, metrics_b) = a[key], b[key]
        assert row_a == row_b and files_a == files_b
        assert [(s, n) for s, n, _ in metrics_a] == [(s, n) for s, n, _ in metrics_b]
        for (_, name, x), (_, _, y) in zip(metrics_a, metrics_b, strict=True):
            cg = name.removeprefix("update/") in STAT_NAMES  # an early stop may fall apart
            assert x == pytest.approx(y, rel=2e-3, abs=0.05 if cg else 1e-4), (key[:8], name)
        for _, path in files_a:
            assert (tmp_path / "packed" / path).is_file() and (tmp_path / "alone" / path).is_file()


def test_a_new_sweep_adopts_the_finished_runs_it_shares_with_another(copy_trained) -> None:
    """A new sweep whose MADDPG runs have the keys of finished runs in another sweep of the
    store (its new axes are keys MADDPG never reads) takes them as they are: done, with
    their checkpoints and metrics; only its new ST-MADDPG setting trains."""
    root = copy_trained("adopt")
    grid = Grid("CompetitiveCartpoles-v0", ("maddpg", "st-maddpg"), (0,), (1.0,), 2, 300,
                tiny_runs(checkpoint_every=300), {},
                {"lam_unit": ("sum",), "solver": ("cg-reference",)})  # fmt: skip
    outcome = run_sweep(SweepRequest(grid, "tiny-sum", root, default_url(root)), use_ray=False)
    assert (outcome.done, outcome.skipped) == (2, 2)  # 2 trained, 2 adopted
    with sqlite3.connect(root / "arena.db") as c:
        rows = c.execute(
            "select s.name, r.algo, r.key, r.status, r.setting, "
            "(select group_concat(path) from checkpoints k where k.run_id = r.id), "
            "(select count(*) from metrics m where m.run_id = r.id) "
            "from runs r join sweeps s on s.id = r.sweep_id order by r.id"
        ).fetchall()
    old = {(algo, key): (paths, n) for name, algo, key, _, _, paths, n in rows if name == "tiny"}
    new = [r for r in rows if r[0] == "tiny-sum"]
    assert len(new) == 4 and all(r[3] == "done" for r in new)
    adopted = [r for r in new if r[1] == "maddpg"]
    assert len(adopted) == 2
    for _, algo, key, _, _, paths, n in adopted:
        assert (paths, n) == old[(algo, key)] and n > 0  # the same files and every metric
    trained = [r for r in new if r[1] == "st-maddpg"]
    assert all("lam_unitsum-solvercg-reference" in r[4] for r in trained)
    assert all(r[5].startswith("runs/tiny-sum/") for r in trained)


def test_platform_sweeps_lists_every_sweep_with_its_runs_and_tournaments(copy_trained) -> None:
    from stackarena.tournaments.run import TournamentRequest, run_tournament

    root = copy_trained("index")
    run_tournament(TournamentRequest.of("tiny", "round-robin", root, default_url(root), games=1),
                   use_ray=False)  # fmt: skip
    done = subprocess.run(
        [sys.executable, "-m", "stackarena", "sweeps", "--json", "--root", str(root)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    (row,) = json.loads(done.stdout)
    assert (row["sweep"], row["env_id"], row["runs"], row["status"]) == (
        "tiny",
        "CompetitiveCartpoles-v0",
        4,
        {"done": 4},
    )
    assert row["settings"] == ["maddpg", "st-maddpg-leader0-lam1"] and row["seeds"] == 2
    (t,) = row["tournaments"]
    assert t["kind"] == "round-robin" and t["stored"] == t["expected"] == 8
