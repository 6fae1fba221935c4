"""Everything read back is checked before use: paths from the store stay under the root
(no absolute path, no `..`, no symlink out of it), and a trajectory whose bytes were
rewritten together with its stored sha256 is refused in one line, not drawn."""

from __future__ import annotations

import hashlib
import io
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stackarena.platform.core.store import default_url
from stackarena.tournaments.run import TournamentRequest, run_tournament

PLATFORM = [sys.executable, "-c", "from stackarena.platform.cli.main import main; main()"]


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*PLATFORM, *args], capture_output=True, text=True, timeout=300)


def one_line_refusal(done: subprocess.CompletedProcess, *words: str) -> None:
    assert done.returncode == 2, (done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), done.stderr
    for word in words:
        assert word in lines[0], lines[0]


@pytest.fixture
def played(copy_trained) -> Path:
    """A copy of the trained root with a round-robin whose first games keep trajectories."""
    root = copy_trained("played")
    request = TournamentRequest.of(
        "tiny", "round-robin", root, default_url(root), games=1, trajectories="1"
    )
    run_tournament(request, use_ray=False)
    return root


def _first_game(root: Path) -> tuple[int, Path]:
    with sqlite3.connect(root / "arena.db") as c:
        game_id, trajectory = c.execute(
            "select id, trajectory from games where trajectory is not null order by id limit 1"
        ).fetchone()
    return game_id, root / trajectory


def _rewrite(root: Path, game_id: int, path: Path, arrays: dict, **savez) -> None:
    """Replace a trajectory's bytes and its stored sha256 and size, as an adversary with
    write access to the root would."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays, **savez)
    path.write_bytes(buffer.getvalue())
    with sqlite3.connect(root / "arena.db") as c:
        c.execute(
            "update games set sha256 = ?, bytes = ? where id = ?",
            (hashlib.sha256(buffer.getvalue()).hexdigest(), len(buffer.getvalue()), game_id),
        )


@pytest.mark.parametrize(
    "damage, words",
    [
        ("object", ["no trajectory file"]),
        ("missing", ["lacks state"]),
        ("shape", ["act0 has shape"]),
        ("nan", ["state holds values that are not finite"]),
        ("ints", ["reward holds int64"]),
        ("short", ["state has shape", "expected"]),  # T is the rewards' length
    ],
)
def test_a_rewritten_trajectory_is_refused_in_one_line(
    played: Path, tmp_path: Path, damage: str, words: list[str]
) -> None:
    game_id, path = _first_game(played)
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    savez = {}
    if damage == "object":
        arrays["state"] = np.array([{"a": 1}, None], dtype=object)
        savez = {"allow_pickle": True}
    elif damage == "missing":
        del arrays["state"]
    elif damage == "shape":
        arrays["act0"] = arrays["act0"][:, :0]
    elif damage == "nan":
        arrays["state"][3, 0] = np.nan
    elif damage == "ints":
        arrays["reward"] = arrays["reward"].astype(np.int64)
    elif damage == "short":
        arrays["reward"] = arrays["reward"][:-1]
    _rewrite(played, game_id, path, arrays, **savez)
    out = tmp_path / "game.png"
    done = cli("replay", str(game_id), "--out", str(out), "--root", str(played))
    one_line_refusal(done, str(path.name), *words)
    assert not out.exists()


def test_a_stored_path_out_of_the_root_is_refused(played: Path, tmp_path: Path) -> None:
    """An absolute or `..` trajectory path is refused even when its file and hash match;
    a checkpoint path that leaves the root skips that agent's pairings, not the store."""
    game_id, path = _first_game(played)
    outside = tmp_path / "outside.npz"
    outside.write_bytes(path.read_bytes())
    for stored in (str(outside), "../" + outside.name):
        with sqlite3.connect(played / "arena.db") as c:
            c.execute("update games set trajectory = ? where id = ?", (stored, game_id))
        done = cli("replay", str(game_id), "--out", str(tmp_path / "g.png"), "--root", str(played))
        one_line_refusal(done, "leaves the root")
    assert not (tmp_path / "g.png").exists()


def test_a_checkpoint_path_out_of_the_root_skips_its_pairings(copy_trained, tmp_path: Path) -> None:
    """The actors file is a true copy (its hash matches), but the stored path leaves
    the root: that agent's pairings are skipped, with the reason, and the rest play."""
    root = copy_trained("escaped")
    with sqlite3.connect(root / "arena.db") as c:
        checkpoint_id, actors = c.execute(
            "select c.id, c.path from checkpoints c join runs r on r.id = c.run_id "
            "where r.setting = 'maddpg' and r.seed_index = 0 order by c.step desc limit 1"
        ).fetchone()
        copy = tmp_path / "actors.pt"
        copy.write_bytes((root / actors).read_bytes())
        c.execute("update checkpoints set path = ? where id = ?", (str(copy), checkpoint_id))
    done = cli("tournament", "round-robin", "tiny", "--games", "2", "--no-ray", "--root", str(root))
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert done.returncode == 1 and len(errors) == 1, done.stderr
    assert "leaves the root" in errors[0]
    with sqlite3.connect(root / "arena.db") as c:
        per_setting = dict(c.execute("select setting, count(*) from games group by setting"))
    assert per_setting == {"maddpg": 2, "st-maddpg-leader0-lam1": 8}


@pytest.mark.parametrize("link", ["runs", "reports", "arena.db"])
def test_a_symlink_out_of_the_root_is_refused(copy_trained, tmp_path: Path, link: str) -> None:
    """A folder or file of the root's layout that is a symlink to somewhere else: every
    command that would read or write through it refuses it in one line."""
    root = copy_trained("linked")
    elsewhere = tmp_path / "elsewhere"
    if (root / link).exists():
        os.replace(root / link, elsewhere)
    else:
        elsewhere.mkdir()
    (root / link).symlink_to(elsewhere)
    before = sorted(p.name for p in elsewhere.iterdir()) if elsewhere.is_dir() else None
    if link == "reports":
        done = cli("report", "tiny", "--root", str(root))
    elif link == "runs":
        sweep = ["sweep", "cartpoles", "--name", "tiny2", "--seeds", "1", "--steps", "50"]
        done = cli(
            *sweep, "--algo", "maddpg", "--set", "hidden=8,8", "--no-ray", "--root", str(root)
        )
    else:
        done = cli("runs", "tiny", "--root", str(root))
    one_line_refusal(done, "outside the root")
    if before is not None:
        assert sorted(p.name for p in elsewhere.iterdir()) == before  # nothing written there


def _final_actors(root: Path) -> Path:
    with sqlite3.connect(root / "arena.db") as c:
        (path,) = c.execute(
            "select k.path from checkpoints k join runs r on r.id = k.run_id "
            "where r.algo = 'maddpg' and r.seed_index = 0 order by k.step desc limit 1"
        ).fetchone()
    return root / path


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["fifo", "folder"])
def test_an_actors_file_that_is_not_a_file_is_refused_not_read(copy_trained, kind) -> None:
    """A FIFO (whose read would block forever) or a folder where a run's actors file
    should be: the Python API refuses it in one line and a tournament skips its pairings,
    naming the file, instead of hanging."""
    import stackarena
    from stackarena.platform.core.errors import ArtifactError

    root = copy_trained(f"not-a-file-{kind}")
    actors = _final_actors(root)
    actors.unlink()
    os.mkfifo(actors) if kind == "fifo" else actors.mkdir()
    with pytest.raises(ArtifactError, match="not a regular file") as refused:
        stackarena.load_policy(root, "tiny", "maddpg", seed=0)
    assert "\n" not in str(refused.value)
    done = cli("tournament", "round-robin", "tiny", "--games", "1", "--no-ray",
               "--root", str(root))  # fmt: skip
    assert done.returncode == 1, done.stderr  # the others' games played, these skipped
    assert "not a regular file): 3 pairings, 3 games not played" in done.stderr


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["fifo", "folder", "empty"])
def test_a_store_that_is_not_a_file_or_is_empty_is_refused_in_one_line(tmp_path, kind) -> None:
    root = tmp_path / kind
    root.mkdir()
    db = root / "arena.db"
    {"fifo": lambda: os.mkfifo(db), "folder": db.mkdir, "empty": db.touch}[kind]()
    for argv in (["runs", "tiny"], ["sweep", "cartpoles", "--seeds", "1", "--steps", "50",
                                    "--algo", "maddpg", "--no-ray"]):  # fmt: skip
        done = cli(*argv, "--root", str(root))
        words = "an empty file" if kind == "empty" else "not a regular file"
        one_line_refusal(done, words)
    made = sorted(p.name for p in root.iterdir() if p.name != "arena.db.lock")  # (its lock)
    assert made == ["arena.db"] and (kind != "empty" or db.stat().st_size == 0)


@pytest.mark.timeout(120)
def test_a_study_file_that_is_a_fifo_is_refused(tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    os.mkfifo(study)
    one_line_refusal(cli("study", "check", str(study)), "is a FIFO, not a regular file")


def test_a_lock_symlinked_out_of_the_root_is_never_followed(copy_trained, tmp_path) -> None:
    """A dangling symlink at ROOT/arena.db.lock to a path outside the root: a reader and a
    writer refuse it in one line and nothing is created where it points."""
    root = copy_trained("locked")
    target = tmp_path / "outside" / "made.lock"
    target.parent.mkdir()
    lock = root / "arena.db.lock"
    lock.unlink(missing_ok=True)
    lock.symlink_to(target)
    one_line_refusal(cli("runs", "tiny", "--root", str(root)), "is a symlink")
    one_line_refusal(cli("tournament", "round-robin", "tiny", "--games", "1", "--no-ray",
                         "--root", str(root)), "is a symlink")  # fmt: skip
    assert not target.exists() and list(target.parent.iterdir()) == []


def test_a_trajectory_of_another_size_or_observation_width_is_refused(played, tmp_path) -> None:
    game_id, path = _first_game(played)
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    wide = {**arrays, "obs0": np.zeros((len(arrays["reward"]), 20), np.float32)}
    _rewrite(played, game_id, path, wide)
    out = tmp_path / "g.png"
    one_line_refusal(cli("replay", str(game_id), "--out", str(out), "--root", str(played)),
                     "obs0 has shape")  # fmt: skip
    assert not out.exists()
    with sqlite3.connect(played / "arena.db") as c:
        c.execute("update games set bytes = bytes + 1 where id = ?", (game_id,))
    one_line_refusal(cli("replay", str(game_id), "--out", str(out), "--root", str(played)),
                     "bytes, not the")  # fmt: skip
