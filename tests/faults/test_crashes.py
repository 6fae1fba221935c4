"""The fault campaign as tests: kills at named points, a killed Ray worker, corrupt
files, a second driver, a full disk. After each fault, rerunning the same command ends
with what an uninterrupted run stores: the same metric values, checkpoints (the actors
files' bytes, which decide every game they play) and final states; after a tournament
fault, the same games.

Kills use fail points (`STACKARENA_FAILPOINT`, see `agents/failpoints.py`): the process
SIGKILLs itself at a named place, as `kill -9` or a crash would.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import TINY_SET, TINY_SWEEP

PLATFORM = [sys.executable, "-c", "from stackarena.platform.cli.main import main; main()"]
TINY, SWEEP = TINY_SET, TINY_SWEEP


def cli(args: list[str], root: Path, failpoint: str | None = None, signal_: str = "", **kw):
    env = {
        **os.environ,
        "STACKARENA_FAILPOINT": failpoint or "",
        "STACKARENA_FAILPOINT_SIGNAL": signal_,
    }
    return subprocess.run(
        [*PLATFORM, *args, "--root", str(root)], capture_output=True, text=True, env=env, **kw
    )


def stored(root: Path, db: Path | None = None) -> dict:
    """What a sweep and its tournaments stored, keyed by run key: comparable across roots."""
    with sqlite3.connect(db or root / "arena.db") as c:
        assert c.execute("pragma integrity_check").fetchone()[0] == "ok"
        dup = c.execute(
            "select count(*) - count(distinct run_id || '/' || step || '/' || name) from metrics"
        ).fetchone()[0]
        assert dup == 0
        out: dict = {}
        for run_id, key, status in c.execute("select id, key, status from runs order by key"):
            out[key] = {
                "status": status,
                "metrics": c.execute(
                    "select step, name, value from metrics where run_id=? and name not like "
                    "'perf/%' order by step, name, id",
                    (run_id,),
                ).fetchall(),
                # the actors files' bytes; the states' contents (their pickled bytes may
                # differ after a resume: the same tensors, laid out in another order)
                "checkpoints": c.execute(
                    "select step, sha256 from checkpoints where run_id=? order by step",
                    (run_id,),
                ).fetchall(),
                "final state": _content(root / "runs" / "k" / key[:16]),
            }
        # agents by run key and step (checkpoint row ids depend on the store's history)
        names = {
            f"checkpoint:{i}": f"{key[:12]}@{step}"
            for i, key, step in c.execute(
                "select c.id, r.key, c.step from checkpoints c join runs r on r.id = c.run_id"
            )
        }
        out["games"] = sorted(
            (names.get(p0, p0), names.get(p1, p1), *rest)
            for p0, p1, *rest in c.execute(
                "select p0, p1, game_index, seed, score, length, outcome from games"
            )
        )
    return out


@pytest.fixture(scope="module")
def reference_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ref")
    assert cli([*SWEEP, "--no-ray"], root).returncode == 0
    return root


@pytest.fixture(scope="module")
def reference(reference_root: Path) -> dict:
    """What the uninterrupted sweep stores: its metrics, checkpoints (the actors files'
    sha256) and final states. Equal actors files play equal games, so the sweep faults
    compare these; the tournament faults compare games (`played_reference`)."""
    return stored(reference_root)


@pytest.fixture(scope="module")
def played_reference(reference_root: Path, tmp_path_factory) -> dict:
    root = Path(shutil.copytree(reference_root, tmp_path_factory.mktemp("played") / "r"))
    done = cli(["tournament", "round-robin", "k", "--games", "3", "--no-ray"], root)
    assert done.returncode == 0, done.stderr
    return stored(root)


@pytest.mark.parametrize(
    "point",
    [
        "sweep:registered",  # start-up: rows written, nothing trained
        "train:metrics@4",  # mid-training, between checkpoints
        "checkpoint:written@2",  # during a checkpoint: the state file's temp is whole
        "sweep:committed@1",  # just after the first checkpoint's transaction
        "sweep:committed@3",  # the first run's last checkpoint: its finish not recorded
        "sweep:end",  # everything stored, the driver dies before it exits
    ],
)
def test_a_killed_sweep_resumes_to_the_uninterrupted_numbers(
    point: str, reference: dict, tmp_path: Path
) -> None:
    killed = cli([*SWEEP, "--no-ray"], tmp_path, failpoint=point)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert cli([*SWEEP, "--no-ray"], tmp_path).returncode == 0
    assert stored(tmp_path) == reference  # values, not only counts


def test_a_killed_tournament_resumes_to_the_same_games(
    played_reference: dict, tmp_path: Path
) -> None:
    assert cli([*SWEEP, "--no-ray"], tmp_path).returncode == 0
    play = ["tournament", "round-robin", "k", "--games", "3", "--no-ray"]
    assert cli(play, tmp_path, failpoint="tournament:stored@1").returncode == -signal.SIGKILL
    with sqlite3.connect(tmp_path / "arena.db") as c:
        stored_games = c.execute("select count(*) from games").fetchone()[0]
        assert 0 < stored_games < len(played_reference["games"])
    assert cli(play, tmp_path).returncode == 0
    assert stored(tmp_path) == played_reference


def _content(run_dir: Path) -> str | None:
    """A digest of what the run's newest state file holds (tensors by value)."""
    import hashlib

    states = sorted(run_dir.glob("state-*.pt"))
    if not states:
        return None
    digest = hashlib.sha256()

    def walk(x: object, path: str) -> None:
        if isinstance(x, dict):
            for k in sorted(x, key=str):
                walk(x[k], f"{path}/{k}")
        elif isinstance(x, list | tuple):
            for i, v in enumerate(x):
                walk(v, f"{path}[{i}]")
        elif isinstance(x, torch.Tensor):
            digest.update(path.encode() + x.detach().cpu().contiguous().numpy().tobytes())
        else:
            digest.update(f"{path}={x!r}".encode())

    walk(torch.load(states[-1], weights_only=True), "")
    return digest.hexdigest()


def _still_running(processes: list[list[int]]) -> list[int]:
    from stackarena.platform.core.ray_session import _alive

    return [pid for pid, started in processes if _alive(pid, started)]


@pytest.mark.ray
@pytest.mark.slow
def test_a_killed_ray_worker_fails_its_run_and_the_rerun_completes_it(
    reference: dict, tmp_path: Path
) -> None:
    crashed = cli(SWEEP, tmp_path, failpoint="train:metrics@4")  # in every Ray worker
    assert crashed.returncode == 1
    with sqlite3.connect(tmp_path / "arena.db") as c:
        errors = [e for (e,) in c.execute("select error from runs where status='failed'")]
    assert len(errors) == 2 and all("died" in e or "Worker" in e for e in errors), errors
    assert cli(SWEEP, tmp_path).returncode == 0
    assert stored(tmp_path) == reference


@pytest.mark.ray
@pytest.mark.slow
def test_a_killed_ray_driver_leaves_no_cluster_behind(reference: dict, tmp_path: Path) -> None:
    """Ray's agents outlive a killed driver until a later command of the root: any
    command (here one that starts no Ray: a rerun with nothing to train never would),
    and the rerun that trains what is left ends with the uninterrupted numbers."""
    from stackarena.platform.core.ray_session import SESSIONS

    before = set(SESSIONS.glob("*.json")) if SESSIONS.is_dir() else set()
    killed = cli(SWEEP, tmp_path, failpoint="sweep:committed@1")
    assert killed.returncode == -signal.SIGKILL
    (record,) = set(SESSIONS.glob("*.json")) - before
    processes = json.loads(record.read_text())["processes"]
    assert processes  # (a test's command on another xdist worker may reap them first)
    assert cli(["runs", "k"], tmp_path).returncode == 0
    assert _still_running(processes) == [] and not record.exists()
    assert cli(SWEEP, tmp_path).returncode == 0
    assert stored(tmp_path) == reference


def _corrupt(path: Path, how: str, marker: Path) -> None:
    data = path.read_bytes() if path.exists() else b""
    if how == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif how == "flip":
        flipped = bytearray(data)
        flipped[len(data) // 2] ^= 0x01
        path.write_bytes(bytes(flipped))
    elif how == "zero":
        path.write_bytes(b"")
    elif how == "pickle":  # a torch file whose unpickling would run code
        torch.save({"format": 1, "x": Exploit(str(marker))}, path)


class Exploit:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


@pytest.mark.parametrize("how", ["truncate", "flip", "zero", "pickle"])
def test_a_corrupt_actors_file_skips_its_pairings_and_plays_the_rest(
    how: str, copy_trained, tmp_path: Path
) -> None:
    root = copy_trained(f"corrupt-{how}")
    with sqlite3.connect(root / "arena.db") as c:
        (bad,) = c.execute(
            "select c.path from checkpoints c join runs r on r.id = c.run_id where "
            "r.setting = 'maddpg' and r.seed_index = 0 order by c.step desc limit 1"
        ).fetchone()
    marker = tmp_path / "executed"
    _corrupt(root / bad, how, marker)
    done = cli(["tournament", "round-robin", "tiny", "--games", "2", "--no-ray"], root)
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert done.returncode == 1 and len(errors) == 1 and bad in errors[0], done.stderr
    assert not marker.exists()  # nothing of the file was executed
    with sqlite3.connect(root / "arena.db") as c:
        per_setting = dict(c.execute("select setting, count(*) from games group by setting"))
    # maddpg: of its 2 × 2 pairings, the 3 that involve the bad agent are skipped
    assert per_setting == {"maddpg": 2, "st-maddpg-leader0-lam1": 8}


def test_a_foreign_pickle_is_refused_without_running_it(tmp_path: Path) -> None:
    from stackarena.agents.checkpoint import CorruptCheckpointError, load_checkpoint

    marker, path = tmp_path / "executed", tmp_path / "actors.pt"
    _corrupt(path, "pickle", marker)
    with pytest.raises(CorruptCheckpointError):
        load_checkpoint(path)  # even with no sha256 to check against
    assert not marker.exists()


def _killed_after_two_checkpoints(root: Path) -> tuple[Path, int]:
    """The sweep killed just after its second checkpoint commit: its last state file
    and that checkpoint's step."""
    killed = cli([*SWEEP, "--no-ray"], root, failpoint="sweep:committed@2")
    assert killed.returncode == -signal.SIGKILL
    with sqlite3.connect(root / "arena.db") as c:
        key, step = c.execute(
            "select r.key, max(c.step) from runs r join checkpoints c on c.run_id = r.id"
        ).fetchone()
    return root / "runs" / "k" / key[:16] / f"state-{step:09d}.pt", step


def _resumes_to(reference: dict, root: Path) -> None:
    """The rerun completes, and its store equals the uninterrupted one."""
    assert cli([*SWEEP, "--no-ray"], root).returncode == 0
    assert stored(root) == reference


@pytest.mark.parametrize("point", ["train:metrics@4", "tournament:stored@1"])
def test_ctrl_c_stops_in_one_line_and_the_rerun_resumes(
    point: str, reference: dict, played_reference: dict, reference_root: Path, tmp_path: Path
) -> None:
    """SIGINT, as Ctrl-C sends it, mid-training or mid-tournament: exit code 130 and one
    line saying how to resume, the lease released; the rerun ends with what the
    uninterrupted command stores."""
    if point.startswith("train"):
        root, command, expected = tmp_path, [*SWEEP, "--no-ray"], reference
    else:
        root = Path(shutil.copytree(reference_root, tmp_path / "r"))
        command = ["tournament", "round-robin", "k", "--games", "3", "--no-ray"]
        expected = played_reference
    stopped = cli(command, root, failpoint=point, signal_="INT")
    assert stopped.returncode == 130, stopped.stderr
    assert stopped.stderr.strip().splitlines()[-1] == (
        "error: interrupted; rerun the same command to resume"
    )
    with sqlite3.connect(root / "arena.db") as c:
        assert c.execute("select count(*) from leases").fetchone()[0] == 0
        statuses = {s for (s,) in c.execute("select status from runs")}
    if point.startswith("train"):  # the stopped driver's runs are marked, not left running
        assert "running" not in statuses and "interrupted" in statuses, statuses
    again = cli(command, root)
    assert again.returncode == 0, again.stderr
    assert stored(root) == expected


def test_a_corrupt_state_file_fails_its_run_then_resumes_from_a_good_state(
    reference: dict, tmp_path: Path
) -> None:
    state, _ = _killed_after_two_checkpoints(tmp_path)
    _corrupt(state, "flip", tmp_path / "marker")
    failed = cli([*SWEEP, "--no-ray"], tmp_path)
    assert failed.returncode == 1 and "does not match its sha256" in failed.stderr
    _resumes_to(reference, tmp_path)


def test_a_state_file_whose_hash_matches_but_will_not_load_is_dropped_too(
    reference: dict, tmp_path: Path
) -> None:
    """A state file rewritten with bytes that weights_only refuses, its stored sha256
    rewritten to match: the run fails once in one line, the rerun falls back to the
    previous good state and ends with the uninterrupted numbers."""
    import hashlib

    state, step = _killed_after_two_checkpoints(tmp_path)
    _corrupt(state, "pickle", tmp_path / "marker")
    with sqlite3.connect(tmp_path / "arena.db") as c:
        c.execute(
            "update checkpoints set state_sha256 = ? where step = ?",
            (hashlib.sha256(state.read_bytes()).hexdigest(), step),
        )
    failed = cli([*SWEEP, "--no-ray"], tmp_path)
    reasons = [line for line in failed.stderr.splitlines() if "cannot be read" in line]
    assert failed.returncode == 1 and len(reasons) == 1, failed.stderr
    assert not (tmp_path / "marker").exists()  # the pickle never ran
    _resumes_to(reference, tmp_path)


def test_a_second_driver_is_refused_and_a_tournament_runs_beside_it(copy_trained) -> None:
    root = copy_trained("two-drivers")
    long = [*SWEEP[: -len(TINY)], *TINY]
    long[long.index("--steps") + 1] = "20000"
    first = subprocess.Popen(
        [*PLATFORM, *long, "--no-ray", "--root", str(root)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with sqlite3.connect(root / "arena.db") as c:
                if c.execute("select count(*) from leases").fetchone()[0]:
                    break
            time.sleep(0.2)
        second = cli([*long, "--no-ray"], root)
        lines = second.stderr.strip().splitlines()
        assert second.returncode == 2 and len(lines) == 1, second.stderr
        assert f"pid {first.pid}" in lines[0] and "another driver" in lines[0]
        beside = cli(["tournament", "round-robin", "tiny", "--games", "1", "--no-ray"], root)
        assert beside.returncode == 0, beside.stderr
    finally:
        first.kill()
        first.wait()
    # The killed driver's lease is stale (its pid is dead): the rerun takes it over.
    short = [*long]
    done = cli([*short, "--no-ray"], root, failpoint="sweep:registered")
    assert done.returncode == -signal.SIGKILL  # it got past the lease


def test_a_full_disk_fails_cleanly_and_the_run_resumes_after_space_is_freed(
    reference: dict, tmp_path: Path
) -> None:
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(disk)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        filler = disk / "filler"
        filler.write_bytes(b"\0" * (4 * 2**20 - 250_000))  # room for a checkpoint or two
        db = tmp_path / "arena.db"  # the store stays on a disk with room
        full = cli([*SWEEP, "--no-ray", "--db", f"sqlite:///{db}"], disk)
        assert full.returncode == 1 and "no space left on device" in full.stderr, full.stderr
        with sqlite3.connect(db) as c:
            assert c.execute("pragma integrity_check").fetchone()[0] == "ok"
            statuses = {s for (s,) in c.execute("select status from runs")}
        assert "running" not in statuses  # failed or interrupted: none left running
        filler.unlink()
        assert cli([*SWEEP, "--no-ray", "--db", f"sqlite:///{db}"], disk).returncode == 0
        assert stored(disk, db) == reference
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


PACKED = [*[a if a != "1" else "2" for a in SWEEP], "--pack", "2"]  # 2 settings × 2 seeds


@pytest.fixture(scope="module")
def packed_reference(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("packed")
    done = cli([*PACKED, "--no-ray"], root)
    assert done.returncode == 0, done.stderr
    return stored(root)


@pytest.mark.parametrize(
    "point",
    [
        "train:metrics@7",  # mid-training, between checkpoints
        "sweep:committed@3",  # between the members' commits of one checkpoint
    ],
)
def test_a_killed_packed_sweep_resumes_to_the_uninterrupted_numbers(
    point: str, packed_reference: dict, tmp_path: Path
) -> None:
    """Killed between two members' commits, the member ahead goes back to the other's
    step, so the pack resumes whole and ends with the numbers of an uninterrupted one."""
    killed = cli([*PACKED, "--no-ray"], tmp_path, failpoint=point)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert cli([*PACKED, "--no-ray"], tmp_path).returncode == 0
    assert stored(tmp_path) == packed_reference


@pytest.mark.parametrize("point", ["train:metrics@7", "sweep:committed@3"])
def test_a_resumed_sweep_keeps_its_packs_whatever_the_workers(
    point: str, packed_reference: dict, tmp_path: Path
) -> None:
    """The automatic pack follows the workers (1 worker: the 2 seeds of a setting in one
    pack, as PACKED; 4 workers: one run a pack). A sweep killed under 1 worker and
    resumed under 4 trains on in the packs of its first plan, to the same numbers."""
    automatic = PACKED[: PACKED.index("--pack")]
    killed = cli([*automatic, "--workers", "1", "--no-ray"], tmp_path, failpoint=point)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert cli([*automatic, "--workers", "4", "--no-ray"], tmp_path).returncode == 0
    assert stored(tmp_path) == packed_reference
    with sqlite3.connect(tmp_path / "arena.db") as c:
        packs = c.execute("select pack, count(*) from runs group by pack").fetchall()
    assert [n for _, n in packs] == [2, 2]


def test_a_diverged_member_of_a_pack_fails_alone(tmp_path: Path) -> None:
    done = cli([*PACKED, "--no-ray"], tmp_path, failpoint="train:nan@30")
    assert done.returncode == 1
    assert "3 runs trained, 0 already done, 1 failed" in done.stdout
    assert "diverged at env step" in done.stderr and "critic_loss" in done.stderr
    with sqlite3.connect(tmp_path / "arena.db") as c:
        rows = c.execute("select status, steps_done, error from runs order by id").fetchall()
    assert sorted(status for status, _, _ in rows) == ["done", "done", "done", "failed"]
    assert all(steps == 600 for status, steps, _ in rows if status == "done")
    assert cli([*PACKED, "--no-ray"], tmp_path).returncode == 0  # a rerun trains it again
