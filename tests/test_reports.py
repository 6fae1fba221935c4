"""Reports from the store: numbers against scipy, HTML in Chromium, PDF pages."""

from __future__ import annotations

import json
import re
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_runs
from scipy import stats

from stackarena.platform.store import default_url, open_store
from stackarena.reports.build import build, make_report
from stackarena.reports.data import load
from stackarena.tournaments.run import TournamentRequest, run_tournament

PLATFORM = [sys.executable, "-c", "from stackarena.platform.cli import main; main()"]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PDFTOPPM = shutil.which("pdftoppm")


@pytest.fixture(scope="module")
def reported(trained: Path, tmp_path_factory) -> Path:
    root = Path(shutil.copytree(trained, tmp_path_factory.mktemp("rep") / "arena"))
    run_tournament(
        TournamentRequest("tiny", "round-robin", root, default_url(root), games=5), use_ray=False
    )
    return root


def sections_of(root: Path, unit: str = "game"):
    engine = open_store(default_url(root))
    data = load(engine, "tiny")
    engine.dispose()
    return data, build(data, unit)


def test_u_table_numbers_equal_scipy_on_the_stored_rows(reported: Path) -> None:
    _, sections = sections_of(reported)
    (tournament,) = [s for s in sections if s.title.startswith("Tournament")]
    caption, table, sql = tournament.tables[1]
    assert caption.startswith("Mann-Whitney") and "FROM games" in sql
    with sqlite3.connect(reported / "arena.db") as c:
        rows = c.execute("select setting, score from games").fetchall()
    scores = {s: np.array([v for k, v in rows if k == s]) for s in {k for k, _ in rows}}
    for row in table.itertuples():
        ref = stats.mannwhitneyu(scores[row.a], scores[row.b], alternative="two-sided")
        assert ref.statistic == row.U and row.p == pytest.approx(ref.pvalue, rel=1e-12)
        assert pytest.approx(ref.statistic / (len(scores[row.a]) * len(scores[row.b]))) == row.A12
        assert row.n_a == len(scores[row.a]) == 2 * 2 * 5


def test_per_seed_unit_has_one_value_per_agent_and_warns(reported: Path) -> None:
    _, sections = sections_of(reported, unit="seed")
    (tournament,) = [s for s in sections if s.title.startswith("Tournament")]
    table = tournament.tables[1][1]
    assert list(table["n_a"]) == [2] and "per seed" in tournament.tables[1][0]
    assert any("cannot reach p < 0.05" in n for n in tournament.notes)


def test_empty_and_half_finished_tournaments_say_so(reported: Path, tmp_path: Path) -> None:
    root = Path(shutil.copytree(reported, tmp_path / "half"))
    with sqlite3.connect(root / "arena.db") as c:
        c.execute("delete from games where id > 30")
    _, sections = sections_of(root)
    notes = [n for s in sections for n in s.notes]
    assert any("Half-finished: 30 of 40 games stored" in n for n in notes)
    with sqlite3.connect(root / "arena.db") as c:
        c.execute("delete from games")
    paths = make_report(default_url(root), "tiny", tmp_path / "out")
    text = paths[0].read_text()
    assert "No games stored yet (0 of 40)" in text
    assert not re.search(r"\bnan\b", text, re.IGNORECASE)


def test_report_cli_writes_html_and_pdf(reported: Path, tmp_path: Path) -> None:
    done = subprocess.run(
        [*PLATFORM, "report", "tiny", "--root", str(reported), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    html = (tmp_path / "report-tiny.html").read_text()
    assert html.count("data:image/png;base64,") >= 3  # training, diagnostics, distributions
    assert "http://" not in html and "https://" not in html  # self-contained
    assert "Provenance" in html and "FROM games" in html and "torch " in html
    bad = subprocess.run(
        [*PLATFORM, "report", "nosuch", "--root", str(reported), "--out", str(tmp_path / "no")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "no sweep named 'nosuch'" in bad.stderr
    assert not (tmp_path / "no").exists()


@pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run installs it)"
)
def test_html_report_renders_in_headless_chromium(reported: Path, tmp_path: Path) -> None:
    (html,) = make_report(default_url(reported), "tiny", tmp_path, ("html",))
    shot = tmp_path / "shot.png"
    subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            f"--user-data-dir={tmp_path / 'profile'}",
            "--window-size=1000,3000",
            f"--screenshot={shot}",
            html.as_uri(),
        ],
        capture_output=True,
        timeout=120,
    )
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)
    assert pixels.shape[:2] == (3000, 1000)
    colored = (pixels[..., :3].max(axis=2) - pixels[..., :3].min(axis=2)) > 0.3
    assert colored.mean() > 0.002  # the plots' colored lines and dots are on the page


@pytest.mark.skipif(PDFTOPPM is None, reason="poppler-utils is not installed (.ci/run installs it)")
def test_pdf_report_turns_into_png_pages(reported: Path, tmp_path: Path) -> None:
    (pdf,) = make_report(default_url(reported), "tiny", tmp_path, ("pdf",))
    subprocess.run([PDFTOPPM, "-r", "30", "-png", str(pdf), str(tmp_path / "page")], check=True)
    pages = sorted(tmp_path.glob("page-*.png"))
    assert len(pages) >= 5  # provenance, runs, 2 figure pages, tournament tables, distribution


def test_fencing_heuristic_report_has_the_aggressiveness_figure(tmp_path: Path) -> None:
    from stackarena.platform.grid import Grid
    from stackarena.platform.sweep import SweepRequest, run_sweep

    root = tmp_path / "arena"
    grid = Grid(
        "Fencing-v0",
        ("maddpg", "st-maddpg"),
        (1,),
        (50.0,),
        2,
        200,
        tiny_runs(checkpoint_every=200),
        {"max_steps": 200},
    )
    assert run_sweep(SweepRequest(grid, "fence", root, default_url(root)), use_ray=False).done == 4
    request = TournamentRequest(
        "fence",
        "heuristic",
        root,
        default_url(root),
        games=2,
        role=1,
        opponent="heuristic-protector",
        trajectories="none",
    )
    assert run_tournament(request, use_ray=False).played == 8
    with sqlite3.connect(root / "arena.db") as c:
        stats = [json.loads(s) for (s,) in c.execute("select stats from games")]
    assert all(isinstance(s["attacks"], int) for s in stats)
    engine = open_store(default_url(root))
    sections = build(load(engine, "fence"))
    engine.dispose()
    (section,) = [s for s in sections if s.title.startswith("Tournament")]
    assert section.title == "Tournament 1: heuristic against heuristic-protector"
    captions = [c for c, _ in section.figures]
    assert any(c.startswith("Score against aggressiveness") for c in captions)
    (top,) = [t for c, t, _ in section.tables if c.startswith("The five best")]
    assert len(top) == 4 and set(top["seed_index"]) == {0, 1}
