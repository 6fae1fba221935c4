"""The committed results (docs/results/*/): each root holds the final actors its store
names, byte for byte, and its tournaments rerun with no game left to play, so `platform
tournament …`, `platform replay` and `platform report` work from a fresh clone."""

from __future__ import annotations

import hashlib
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from stackarena.platform.core.store import Checkpoint, Run, Sweep, default_url, open_store

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "docs" / "results"
ROOTS = sorted(p.parent.name for p in RESULTS.glob("*/arena.db"))


def _copy_store(name: str, tmp_path: Path) -> Path:
    root = tmp_path / name
    root.mkdir()
    shutil.copy(RESULTS / name / "arena.db", root / "arena.db")
    return root


@pytest.mark.parametrize("name", ROOTS)
def test_a_committed_root_holds_each_finished_runs_final_actors(name: str, tmp_path) -> None:
    engine = open_store(default_url(_copy_store(name, tmp_path)), create=False)
    with Session(engine) as session:
        last = (
            select(Checkpoint.run_id, func.max(Checkpoint.step).label("step"))
            .group_by(Checkpoint.run_id)
            .subquery()
        )
        finals = session.execute(
            select(Sweep.name, Checkpoint.path, Checkpoint.sha256)
            .join(last, (last.c.run_id == Checkpoint.run_id) & (last.c.step == Checkpoint.step))
            .join(Run, Run.id == Checkpoint.run_id)
            .join(Sweep, Sweep.id == Run.sweep_id)
            .where(Run.status == "done")
        ).all()
    engine.dispose()
    assert finals, name
    for sweep, path, sha in finals:
        stored = RESULTS / name / path
        assert stored.is_file(), (sweep, path)
        assert hashlib.sha256(stored.read_bytes()).hexdigest() == sha, (sweep, path)


def _lines(prefix: str) -> list[tuple[str, str]]:
    """(result page, command line) of every line of the results pages that starts with
    `prefix`, without its trailing comment."""
    return [
        (page.stem, line.split("   #")[0].strip())
        for page in sorted(RESULTS.glob("*.md"))
        for line in page.read_text(encoding="utf-8").splitlines()
        if line.startswith(prefix)
    ]


def _documented(command: str) -> list[tuple[str, str]]:
    """Every `platform <command>` line of the results pages' shell blocks."""
    return _lines(f"platform {command} ")


def _on_a_copy(line: str, tmp_path: Path) -> tuple[str, Path, list[str]]:
    """The root a documented line names (docs/results/NAME), copied under `tmp_path`, and
    the line's arguments after its program, pointed at the copy."""
    name = line.split("--root docs/results/")[1].split()[0]
    root = Path(shutil.copytree(RESULTS / name, tmp_path / name))
    argv = shlex.split(line)[1:]
    return name, root, [str(root) if a == f"docs/results/{name}" else a for a in argv]


def _run_here(argv: list[str], capsys) -> tuple[int, str]:
    from stackarena.platform.cli.main import main

    try:
        main(argv)
        code = 0
    except SystemExit as exit_:
        code = int(exit_.code or 0)
    printed = capsys.readouterr()
    return code, printed.out + printed.err


@pytest.mark.parametrize(("page", "line"), _documented("tournament"))
def test_a_documented_tournament_has_no_game_left_to_play(page, line, tmp_path, capsys) -> None:
    code, printed = _run_here(_on_a_copy(line, tmp_path)[2], capsys)
    assert code == 0, printed
    assert " 0 games played" in printed, printed


@pytest.mark.parametrize(("page", "line"), _documented("replay") + _documented("runs"))
def test_a_documented_listing_or_replay_runs_on_the_committed_root(
    page, line, tmp_path, capsys
) -> None:
    line = line.replace("--out game.mp4", f"--out {tmp_path / 'game.png'}")
    code, printed = _run_here(_on_a_copy(line, tmp_path)[2], capsys)
    assert code == 0, printed
    if "replay" in line:
        assert (tmp_path / "game.png").stat().st_size > 0


@pytest.mark.parametrize(("page", "line"), _lines("python tools/"))
def test_a_documented_tool_line_runs_on_the_committed_root_and_gives_the_pages_numbers(
    page, line, tmp_path
) -> None:
    """The results pages quote `tools/study_table.py` (tables) and draw with
    `tools/sweep_figures.py` (figures): each line runs on a copy of its committed root;
    its tables name every sweep asked for and the page states every mean score they
    print, and its figures are the files the page shows."""
    name, root, argv = _on_a_copy(line, tmp_path)
    out = tmp_path / "figures"
    if "--out" in argv:
        argv[argv.index("--out") + 1] = str(out)
    done = subprocess.run(
        [sys.executable, *argv], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    text = (RESULTS / f"{page}.md").read_text(encoding="utf-8")
    if argv[0] == "tools/sweep_figures.py":
        suffix = argv[-1]
        drawn = sorted(p.name for p in out.glob("*.png"))
        assert drawn == [f"{kind}-{suffix}.png" for kind in ("critic", "diagnostics",
                                                             "scores", "training")]  # fmt: skip
        for png in drawn:
            assert (out / png).stat().st_size > 10_000, png
            assert f"{name}/{png}" in text, png
        return
    printed = done.stdout.splitlines()
    sweeps = [a for a in argv[1:] if not a.startswith("--") and a != str(root)]
    for sweep in sweeps:
        assert any(line.startswith(f"| {sweep} |") for line in printed), sweep
    # the first table (scores per setting): every mean it prints is on the page
    page_text = text.replace("\u2212", "-")
    for row in printed:
        if row.startswith("| ") and row.split(" | ")[0][2:] in sweeps:
            mean = row.split(" | ")[3]
            assert mean in page_text, (row, "its mean is not on the page")


def test_the_findings_page_is_what_the_committed_stores_say(tmp_path: Path) -> None:
    """`docs/results/README.md` is `tools/findings.py`'s output over the committed stores,
    and the tool writes nothing beside them."""
    before = sorted(p.name for p in RESULTS.rglob("*") if p.name.endswith(("-wal", "-shm")))
    out = tmp_path / "README.md"
    done = subprocess.run([sys.executable, "tools/findings.py", "--out", str(out)], cwd=REPO,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    committed = (RESULTS / "README.md").read_text(encoding="utf-8")
    assert out.read_text(encoding="utf-8") == committed, "run python tools/findings.py"
    after = sorted(p.name for p in RESULTS.rglob("*") if p.name.endswith(("-wal", "-shm")))
    assert after == before
    for row in committed.splitlines():
        if row.startswith("| Cartpoles") or row.startswith("| Hopper"):
            assert row.count("|") == 11, row  # ten columns
