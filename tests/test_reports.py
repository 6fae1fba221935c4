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
import pandas as pd
import pytest
from conftest import tiny_runs
from scipy import stats

from stackarena.platform.core.store import default_url, open_store
from stackarena.reports.build import build, make_report
from stackarena.reports.data import load
from stackarena.tournaments.run import TournamentRequest, run_tournament

PLATFORM = [sys.executable, "-c", "from stackarena.platform.cli.main import main; main()"]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PDFTOPPM = shutil.which("pdftoppm")


@pytest.fixture(scope="module")
def reported(trained: Path, tmp_path_factory) -> Path:
    root = Path(shutil.copytree(trained, tmp_path_factory.mktemp("rep") / "arena"))
    run_tournament(
        TournamentRequest.of("tiny", "round-robin", root, default_url(root), games=5), use_ray=False
    )
    return root


def sections_of(root: Path, unit: str = "seed"):
    engine = open_store(default_url(root))
    data = load(engine, "tiny")
    engine.dispose()
    return data, build(data, unit)


def u_table_of(section, unit: str = "game"):
    (found,) = [(c, t, q) for c, t, q in section.tables if c.startswith(f"Per {unit} (")]
    return found


def test_u_table_numbers_equal_scipy_on_the_stored_rows(reported: Path) -> None:
    _, sections = sections_of(reported)
    (tournament,) = [s for s in sections if s.title.startswith("Tournament")]
    caption, table, sql = u_table_of(tournament)
    _, by_seed, _ = u_table_of(tournament, "seed")
    assert "Mann-Whitney" in caption and "FROM games" in sql
    with sqlite3.connect(reported / "arena.db") as c:
        rows = c.execute("select setting, p0, score from games").fetchall()
    scores = {s: np.array([v for k, _, v in rows if k == s]) for s in {k for k, _, _ in rows}}
    seeds = {
        s: np.array([np.mean([v for k, a, v in rows if k == s and a == agent]) for agent in agents])
        for s in scores
        for agents in [sorted({a for k, a, _ in rows if k == s})]
    }
    for row, seed_row in zip(table.to_dict("records"), by_seed.to_dict("records"), strict=True):
        a, b = row["a"], row["b"]
        ref = stats.mannwhitneyu(scores[a], scores[b], alternative="two-sided")
        assert ref.statistic == row["U"] and row["p"] == pytest.approx(ref.pvalue)
        assert pytest.approx(ref.statistic / (len(scores[a]) * len(scores[b]))) == row["A12"]
        assert row["games (a / b)"] == f"{2 * 2 * 5} / {2 * 2 * 5}"
        # per seed: one mean per agent, 2 vs 2 without ties: scipy's exact test
        assert (seed_row["a"], seed_row["b"]) == (a, b)
        ref = stats.mannwhitneyu(seeds[a], seeds[b], alternative="two-sided", method="exact")
        assert ref.statistic == seed_row["U"] and seed_row["p"] == pytest.approx(ref.pvalue)
        assert seed_row["seeds (a / b)"] == "2 / 2" and seed_row["can reach p < 0.05"] == "no"


def test_headline_comes_first_and_judges_per_seed(reported: Path) -> None:
    _, sections = sections_of(reported)
    assert sections[0].title == "Headline"
    assert sections[-1].title == "Provenance"
    (caption, table, _) = sections[0].tables[0]
    (row,) = table.to_dict("records")
    assert row["higher"] in ("maddpg", "st-maddpg-leader0-lam1") and row["by (mean, per seed)"] >= 0
    assert "95% CI (per seed)" in row and "A12 (per seed)" in row  # each labelled with its unit
    assert row["per seed: verdict"] == "not significant (cannot reach 0.05)"
    assert "per seed" in caption
    # the first screen answers the question in a sentence, per seed first, with the CI
    (verdict,) = [n for n in sections[0].notes if n.startswith("Tournament ")]
    assert f"{row['higher']} scores higher than {row['than']} by" in verdict
    assert "95% CI" in verdict and verdict.index("per seed p") < verdict.index("per game p")
    assert "cannot be significant at these sizes" in verdict and "2 v 2" in verdict
    (figure_caption, _) = sections[0].figures[0]
    assert figure_caption.startswith("Score by setting")


def test_per_seed_unit_has_one_value_per_agent_and_warns(reported: Path) -> None:
    _, sections = sections_of(reported, unit="seed")
    (tournament,) = [s for s in sections if s.title.startswith("Tournament")]
    table = u_table_of(tournament, "seed")[1]
    assert list(table["seeds (a / b)"]) == ["2 / 2"]
    assert any("cannot reach p < 0.05" in n for n in tournament.notes)


def test_diagnostics_are_flagged_in_words_past_a_threshold(reported: Path) -> None:
    import pandas as pd

    from stackarena.reports.health import solve_health

    rows = [  # st-a as an earlier release stored cg's stats; st-b as today
        (1, "st-a", 0, 1000, "update/cg_residual", 0.01),
        (1, "st-a", 0, 2000, "update/cg_residual", 0.49),
        (1, "st-a", 0, 1000, "update/cg_nonpositive", 0.2),
        (1, "st-a", 0, 2000, "update/cg_nonpositive", 0.1),
        (2, "st-b", 0, 2000, "update/solver_iterations", 5.0),
        (2, "st-b", 0, 2000, "update/truncated", 0.0),
        (2, "st-b", 0, 2000, "update/residual_own", 0.3),
        (3, "st-b", 1, 2000, "update/residual_own", 0.01),
        (3, "st-b", 1, 2000, "update/truncated", 0.02),
    ]
    metrics = pd.DataFrame(
        rows, columns=["run_id", "setting", "seed_index", "step", "name", "value"]
    )
    table, warnings = solve_health(metrics)
    assert list(table["setting"]) == ["st-a", "st-b"]
    truncated = "updates truncated at non-positive curvature"
    assert table[truncated].tolist() == pytest.approx([0.15, 0.01])
    assert table["residual, own system"].tolist()[1] == pytest.approx(0.155)  # median of runs
    first, second = warnings
    assert first.startswith("Warning, st-a:") and f"{truncated} 0.15 (above 0.05)" in first
    assert second.startswith("Warning, st-b:") and "residual, own system 0.155" in second
    within = "log intervals with residual, own system ≤ 0.1"
    assert table[within].tolist()[1] == 0.5  # st-b: one interval of two; st-a stored none
    assert f"{within}: 50% (below 95%)" in second


def test_a_critic_past_its_return_bound_is_flagged_with_its_step() -> None:
    import pandas as pd

    from stackarena.reports.health import critic_health

    runs = pd.DataFrame(
        {"id": [1, 2], "seed_index": [0, 1], "config": [{"gamma": 0.99}, {"gamma": 0.99}]}
    )
    rows = [
        (1, "a", 0, 1000, "update/q_min", -50.0), (1, "a", 0, 1000, "update/q_max", 90.0),
        (1, "a", 0, 2000, "update/q_min", -80.0), (1, "a", 0, 2000, "update/q_max", 109.0),
        (2, "a", 1, 1000, "update/q_min", -30.0), (2, "a", 1, 1000, "update/q_max", 20.0),
        (2, "a", 1, 2000, "update/q_min", -250.0), (2, "a", 1, 2000, "update/q_max", 20.0),
        (2, "a", 1, 3000, "update/q_min", -300.0), (2, "a", 1, 3000, "update/q_max", 20.0),
    ]  # fmt: skip
    metrics = pd.DataFrame(
        rows, columns=["run_id", "setting", "seed_index", "step", "name", "value"]
    )
    table, warnings, notes = critic_health(metrics, runs, "CompetitiveCartpoles-v0")
    assert table["critic left the bound (runs)"].tolist() == [1]  # 109 is within 10%
    assert table["largest |Q| / bound (median over runs)"].tolist() == pytest.approx([2.045])
    (warning,) = warnings
    assert warning.startswith("Warning, a: the critics of 1 of 2 runs left the return bound")
    (note,) = notes
    assert note.startswith("a seed 1:") and "from step 2000" in note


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
    # which code trained and reported, wherever it was installed from: its own hash
    assert re.search(r"trained with stackarena \S+ code [0-9a-f]{12}", html)
    assert re.search(r"UTC by stackarena \S+ code [0-9a-f]{12}", html)
    # the SQL is written once, in the appendix; each table links to its query there
    body, appendix = html.split("<h2>Appendix: the queries</h2>")
    assert "FROM games" not in body and "FROM games" in appendix
    links = set(re.findall(r"href='#(query-\d+)'", body))
    assert links and links == set(re.findall(r"id='(query-\d+)'", appendix))
    bad = subprocess.run(
        [*PLATFORM, "report", "nosuch", "--root", str(reported), "--out", str(tmp_path / "no")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "no sweep named 'nosuch'" in bad.stderr
    assert not (tmp_path / "no").exists()


def test_a_failed_run_is_named_with_its_reason(
    trained: Path, reported: Path, tmp_path: Path
) -> None:
    """A run that failed (here: a diverged one, its traceback stored) is named in the
    report with the last line of its traceback, and said to be in no comparison."""
    error = "Traceback (most recent call last):\n  File x\nDivergedError: diverged at env step 120"
    for name, games in (("unplayed", False), ("played", True)):
        root = Path(shutil.copytree(trained if not games else reported, tmp_path / name))
        with sqlite3.connect(root / "arena.db") as c:
            c.execute("update runs set status = 'failed', error = ? where id = 2", (error,))
        _, sections = sections_of(root)
        notes = [n for s in sections for n in s.notes if n.startswith("Run 2 ")]
        assert len(notes) == 1 and "DivergedError: diverged at env step 120" in notes[0], notes
        assert "Traceback" not in notes[0]
        # its setting's round-robin: 2 × 2 seed pairs × 5 games, 3 of the pairs its own
        said = "15 games of its agents, played before it failed" if games else "no comparison"
        assert said in notes[0], notes[0]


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
            "--window-size=1000,8000",
            f"--screenshot={shot}",
            html.as_uri(),
        ],
        capture_output=True,
        timeout=120,
    )
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)
    assert pixels.shape[:2] == (8000, 1000)
    colored = (pixels[..., :3].max(axis=2) - pixels[..., :3].min(axis=2)) > 0.3
    assert colored.sum() > 3000  # the plots' colored lines and dots are on the page


@pytest.mark.skipif(PDFTOPPM is None, reason="poppler-utils is not installed (.ci/run installs it)")
def test_pdf_report_turns_into_png_pages(reported: Path, tmp_path: Path) -> None:
    (pdf,) = make_report(default_url(reported), "tiny", tmp_path, ("pdf",))
    subprocess.run([PDFTOPPM, "-r", "30", "-png", str(pdf), str(tmp_path / "page")], check=True)
    pages = sorted(tmp_path.glob("page-*.png"))
    assert len(pages) >= 2  # laid out from the HTML: headline and runs, then the rest
    import matplotlib.image

    height, width = matplotlib.image.imread(pages[0]).shape[:2]
    assert height / width == pytest.approx(297 / 210, rel=0.02)  # A4 portrait
    text = subprocess.run(["pdftotext", str(pdf), "-"], capture_output=True, text=True).stdout
    assert text.index("Headline") < text.index("Runs") < text.index("Provenance")


def test_fencing_heuristic_report_has_the_aggressiveness_figure(tmp_path: Path) -> None:
    from stackarena.platform.experiments.grid import Grid
    from stackarena.platform.experiments.sweep import SweepRequest, run_sweep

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
    request = TournamentRequest.of(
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


def _overflow(page_html: str) -> float:
    """How far any table, cell or line of text reaches past the right edge of its page's
    content box in the PDF layout (0: nothing overflows)."""
    import weasyprint
    from weasyprint.formatting_structure import boxes

    worst = 0.0
    for page in weasyprint.HTML(string=page_html).render().pages:
        box = page._page_box
        right = box.margin_width() - box.margin_right
        for b in box.descendants():
            if isinstance(b, (boxes.TableBox, boxes.TableCellBox, boxes.LineBox, boxes.TextBox)):
                worst = max(worst, b.position_x + b.margin_width() - right)
    return worst


def test_no_table_overflows_its_pdf_page(reported: Path) -> None:
    """Wide tables wrap inside the page (the U-test tables used to lose every column
    after the sixth at the edge of an A4 page)."""
    from stackarena.reports.parts import Section
    from stackarena.reports.render import to_html

    wide = pd.DataFrame(
        [
            {
                f"comparison {i}: p (Holm)": "st-maddpg-leader0-lam1-solvergauss-newton"
                for i in range(14)
            }
        ]
    )
    assert _overflow(to_html("wide", [Section("Headline", [], [("wide", wide, "q")])])) <= 0.5
    _, sections = sections_of(reported)
    assert _overflow(to_html("report", sections)) <= 0.5


def test_numbers_are_shown_at_three_significant_digits() -> None:
    from stackarena.reports.parts import fmt

    shown = [fmt(x) for x in (12.397, 0.00056, 1.68e-21, 883711.0, -0.0, float("nan"), 0.5391)]
    assert shown == ["12.4", "0.00056", "1.68e-21", "883711", "0", "–", "0.539"]


def test_the_headline_compares_each_setting_with_the_baseline_at_each_level(tmp_path) -> None:
    """A disturbance tournament's groups are `setting @ F N`: the headline holds each
    setting against the baseline at the same strength (the paper's hopper table)."""

    committed = Path(__file__).resolve().parents[1] / "docs" / "results" / "hopper" / "arena.db"
    shutil.copy(committed, tmp_path / "arena.db")
    engine = open_store(default_url(tmp_path), create=False)
    data = load(engine, "hopper-machine")
    engine.dispose()
    (headline, *_) = build(data)
    verdicts = [n for n in headline.notes if n.startswith("Tournament ")]
    for force in ("0", "0.1", "10"):
        assert sum(f"maddpg @ {force} N" in v for v in verdicts) == 1, verdicts
    assert len(verdicts) == 4  # and the round-robin against the trained adversaries


def test_a_rating_outside_its_bootstrap_interval_is_still_drawn() -> None:
    """With few games a percentile interval need not hold the fitted rating (an agent
    that won its only game): the ratings figure draws it as it is (it used to raise)."""
    import pandas as pd

    from stackarena.reports.figures import ratings_plot

    table = pd.DataFrame(
        {"pool": ["", ""], "setting": ["a", "a"], "rating": [1700.0, 1300.0],
         "ci95_low": [1500.0, 1200.0], "ci95_high": [1650.0, 1400.0]}
    )  # fmt: skip
    figure = ratings_plot(table, "two agents")
    (ax,) = figure.axes
    lows = sorted(y for line in ax.collections for (_, y), _ in line.get_segments())
    assert lows == [1200.0, 1500.0]


def test_a_grown_sweeps_headline_reads_its_round_robin_over_all_settings(tmp_path) -> None:
    """The solver ablation's target-clip sweep grew twice, and a round-robin was played at
    each size: every comparison with the baseline has as many games in each, and the
    headline judges all of them on the latest, the one over all nine settings (as the
    docs' tables do), not each on the first tournament it appeared in."""
    committed = Path(__file__).resolve().parents[1] / "docs" / "results" / "solvers" / "arena.db"
    shutil.copy(committed, tmp_path / "arena.db")
    engine = open_store(default_url(tmp_path), create=False)
    data = load(engine, "solvers-critic-clip")
    engine.dispose()
    round_robins = [t for t in data.tournaments if t.kind == "round-robin"]
    assert len(round_robins) >= 3
    latest = max(round_robins, key=lambda t: len(t.games))
    assert latest.id == max(t.id for t in round_robins)
    (headline, *_) = build(data)
    verdicts = [n for n in headline.notes if n.startswith("Tournament ")]
    assert len(verdicts) == 8, verdicts  # each ST setting against MADDPG, once
    assert all(v.startswith(f"Tournament {latest.id} (round-robin)") for v in verdicts), verdicts


def test_the_headline_figure_shows_the_trained_roles_score_on_the_means_range() -> None:
    """A heuristic tournament's trained player 1 (fencing's attacker): the figure plots its
    score (player 0's negated), grouped by its agents, on an axis that spans the per-seed
    means and their intervals, not the single games far outside them."""
    import pandas as pd

    from stackarena.reports.figures import headline

    rows = []
    for setting, base in (("maddpg", -40.0), ("st", -10.0)):
        for seed in range(4):
            for g in range(10):
                score = base + seed + (500.0 if g == 0 else 0.0)  # one far-out game each
                rows.append({"p0": "scripted:heuristic-protector", "p1": f"{setting}{seed}",
                             "setting": setting, "p1_setting": setting, "p1_seed": seed,
                             "score": -score})  # fmt: skip
    fig = headline(pd.DataFrame(rows), role=1, role_name="attacker")
    ax = fig.axes[0]
    low, high = ax.get_ylim()
    assert ax.get_ylabel() == "attacker's score (return per game)"
    assert -40 < high < 100 and low > -100  # the means (−36 … 43) set it, not the 500s
    points = [c.get_offsets()[:, 1] for c in ax.collections if len(c.get_offsets()) == 4]
    assert sorted(points[0]) == pytest.approx([-40 + s + 50 for s in range(4)])


def test_a_mean_interval_that_the_rank_test_does_not_back_is_said(reported: Path) -> None:
    """Where the per-seed 95% interval of the mean difference excludes 0 but the U test is
    not significant (a few large scores), the headline says so in words."""
    from stackarena.reports.sections import Finding
    from stackarena.reports.stats import u_test

    # 3 v 3 seeds far apart: the interval excludes 0, but a U test of 3 v 3 cannot go
    # below p = 0.1
    t = u_test("a", np.array([10.0, 11.0, 12.0]), "b", np.array([0.0, 1.0, 2.0]))
    assert t.ci_low > 0 and t.p >= 0.1
    assert Finding("1 (round-robin)", "a", "b", t, t).interval_and_test_disagree
    plain = np.arange(8.0)
    agreeing = u_test("a", plain + 10, "b", plain)
    assert not Finding("1 (round-robin)", "a", "b", agreeing, agreeing).interval_and_test_disagree


def test_training_curve_bands_are_t_intervals_of_the_mean_over_runs() -> None:
    import pandas as pd
    from scipy import stats

    from stackarena.reports.figures import mean_interval

    values = np.array([1.0, 2.0, 4.0, 7.0])
    half = mean_interval(pd.Series([values.std(ddof=1), 0.0]), pd.Series([4, 1]))
    low, high = stats.t.interval(0.95, 3, loc=values.mean(), scale=stats.sem(values))
    assert half[0] == pytest.approx((high - low) / 2) and half[1] == 0.0
