"""Judging equilibria: ratings over all games, ladders across training time, and
exploitability by trained best responses."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import tiny_runs

from stackarena.platform.core.store import default_url, open_store
from stackarena.platform.experiments.grid import Grid
from stackarena.platform.experiments.sweep import SweepRequest, run_sweep
from stackarena.reports.data import load
from stackarena.reports.ratings import ELO, ratings
from stackarena.reports.sections import exploit_section
from stackarena.tournaments.run import TournamentRequest, run_tournament

PLATFORM = [sys.executable, "-c", "from stackarena.platform.cli.main import main; main()"]


def simulate(theta: np.ndarray, nu: float, games: int, seed: int) -> pd.DataFrame:
    """Games drawn from Davidson's Bradley–Terry model with known strengths."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(games):
        i, j = rng.choice(len(theta), 2, replace=False)
        pi, pj = np.exp(theta[i]), np.exp(theta[j])
        tie = nu * np.sqrt(pi * pj)
        u = rng.random() * (pi + pj + tie)
        rows.append((f"a{i}", f"a{j}", 1 if u < pi else (0 if u < pi + tie else -1)))
    return pd.DataFrame(rows, columns=["first", "second", "score"])


def test_ratings_recover_known_strengths_within_their_intervals() -> None:
    theta = np.array([-1.0, -0.5, 0.0, 0.3, 0.8, 1.5])
    table = ratings(simulate(theta, 0.4, 3000, seed=1))
    truth = dict(zip([f"a{k}" for k in range(6)], 1500 + ELO * (theta - theta.mean()), strict=True))
    table["truth"] = table["agent"].map(truth)
    assert ((table["ci95_low"] <= table["truth"]) & (table["truth"] <= table["ci95_high"])).all()
    assert list(table["agent"]) == [f"a{k}" for k in (5, 4, 3, 2, 1, 0)]  # the order too
    assert table["rating"].mean() == pytest.approx(1500)


def test_ratings_centre_each_pool_and_count_games() -> None:
    games = simulate(np.array([0.0, 1.0, 2.0, 3.0]), 0.0, 400, seed=2)
    pools = {"a0": "x", "a1": "x", "a2": "y", "a3": "y"}
    table = ratings(games, pools, resamples=20)
    assert table.groupby("pool")["rating"].mean().to_dict() == pytest.approx({"x": 1500, "y": 1500})
    counts = pd.concat([games["first"], games["second"]]).value_counts()
    assert dict(zip(table["agent"], table["games"], strict=True)) == counts.to_dict()


def test_agents_of_equal_rating_keep_one_order_whatever_the_order_of_the_games() -> None:
    """b and c have the same record against a (and draw each other): equal ratings, which
    the order of the games moves in the last digits; the table orders them by name."""
    rows = [("b", "a", 1), ("c", "a", 1), ("a", "b", -1), ("a", "c", -1), ("b", "c", 0)] * 6
    rows += [("a", "b", 1), ("a", "c", 1)]
    games = pd.DataFrame(rows, columns=["first", "second", "score"])
    orders = set()
    for seed in range(40):  # (the float order of b and c flips in 5 of the first 40)
        shuffled = games.sample(frac=1.0, random_state=seed).reset_index(drop=True)
        table = ratings(shuffled, resamples=2)
        assert table["rating"].iloc[0] == pytest.approx(table["rating"].iloc[1], abs=1e-3)
        orders.add(tuple(table["agent"]))
    assert orders == {("b", "c", "a")}


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory) -> Path:
    """One run with three checkpoints (200, 400, 600 steps)."""
    root = tmp_path_factory.mktemp("ladder")
    grid = Grid("CompetitiveCartpoles-v0", ("maddpg",), (), (), 1, 600,
                tiny_runs(checkpoint_every=200), {})  # fmt: skip
    assert run_sweep(SweepRequest(grid, "lad", root, default_url(root)), use_ray=False).done == 1
    return root


def test_a_ladder_plays_every_pair_of_checkpoints_and_resumes(checkpointed: Path) -> None:
    request = TournamentRequest.of(
        "lad", "ladder", checkpointed, default_url(checkpointed), games=2
    )
    first = run_tournament(request, use_ray=False)
    assert (first.expected, first.played) == (3 * 3 * 2, 18)
    assert run_tournament(request, use_ray=False).played == 0  # resumable, nothing twice
    thinned = TournamentRequest.of(
        "lad", "ladder", checkpointed, default_url(checkpointed), games=2, every=400
    )
    assert run_tournament(thinned, use_ray=False).expected == 2 * 2 * 2  # steps 400 and 600
    with sqlite3.connect(checkpointed / "arena.db") as c:
        pairs = set(
            c.execute(
                "select a.step, b.step from games g join tournaments t on t.id = g.tournament_id "
                "join checkpoints a on 'checkpoint:' || a.id = g.p0 "
                "join checkpoints b on 'checkpoint:' || b.id = g.p1 where t.kind = 'ladder'"
            )
        )
    assert pairs == {(i, j) for i in (200, 400, 600) for j in (200, 400, 600)}


def test_all_pairs_is_the_full_cross_play_matrix(copy_trained) -> None:
    root = copy_trained("all-pairs")
    outcome = run_tournament(
        TournamentRequest.of("tiny", "all-pairs", root, default_url(root), games=1), use_ray=False
    )
    assert outcome.expected == 4 * 4  # 2 settings × 2 seeds, each p0 against each p1


def test_the_report_draws_ladders_and_ratings(checkpointed: Path, tmp_path: Path) -> None:
    from stackarena.reports.build import make_report

    request = TournamentRequest.of(
        "lad", "ladder", checkpointed, default_url(checkpointed), games=2
    )
    run_tournament(request, use_ray=False)  # played already if the ladder test ran first
    (html,) = make_report(default_url(checkpointed), "lad", tmp_path, ("html",))
    text = html.read_text()
    assert "Ladder matrix" in text and "Spearman ρ" in text
    assert "<h2>Ratings</h2>" in text and "Bradley–Terry" in text
    ratings = text.split("<h2>Ratings</h2>")[1].split("<h2>")[0]
    assert "<th>rating</th>" in ratings and "<th>pool</th>" not in ratings  # one scale
    ratings_out = subprocess.run(
        [*PLATFORM, "ratings", "lad", "--json", "--root", str(checkpointed)],
        capture_output=True,
        text=True,
    )
    rows = json.loads(ratings_out.stdout)
    assert {r["step"] for r in rows} == {"200", "400", "600"} and all(r["games"] > 0 for r in rows)
    # each run's final agent apart from its ladder's earlier checkpoints
    assert {r["step"] for r in rows if r["final"]} == {"600"}
    assert "final agents; earlier checkpoints (a ladder" in ratings
    # a report over two sweeps of one game (an ablation) draws the ladder of each
    grid = Grid("CompetitiveCartpoles-v0", ("maddpg",), (), (), 1, 400,
                tiny_runs(checkpoint_every=200), {})  # fmt: skip
    url = default_url(checkpointed)
    assert run_sweep(SweepRequest(grid, "lad2", checkpointed, url), use_ray=False).done == 1
    run_tournament(
        TournamentRequest.of("lad2", "ladder", checkpointed, url, games=1), use_ray=False
    )
    (both,) = make_report(url, ["lad", "lad2"], tmp_path / "both", ("html",))
    assert both.read_text().count("<figcaption>Ladder matrix") >= 2  # one per sweep at least
    # ... and rates the agents of both sweeps in one pool, each named with its sweep
    from stackarena.platform.core.store import open_store
    from stackarena.reports.data import load_many

    data = load_many(open_store(url, create=False), ["lad", "lad2"])
    assert data.rated is not None and data.rated_agents is not None
    settings = set(data.rated_agents["setting"].dropna())
    assert settings == {"lad:maddpg", "lad2:maddpg"}
    assert "<h2>Ratings</h2>" in both.read_text()


def _zero_the_actor(root: Path, player: int) -> None:
    """Make a run's final player-`player` actor the zero-action player (a frozen
    scripted opponent, stored as a trained agent)."""
    from stackarena.agents.checkpoint import load_checkpoint, save_checkpoint

    with sqlite3.connect(root / "arena.db") as c:
        cid, path = c.execute("select id, path from checkpoints order by step desc").fetchone()
    payload = load_checkpoint(root / path)
    actor = payload["learner"]["actors"][player]
    out = max(int(k.split(".")[1]) for k in actor if k.endswith("weight"))
    for k in actor:
        if k.startswith(f"net.{out}."):
            actor[k] = torch.zeros_like(actor[k])
    payload.pop("format")
    sha = save_checkpoint(root / path, payload)
    with sqlite3.connect(root / "arena.db") as c:
        c.execute("update checkpoints set sha256 = ? where id = ?", (sha, cid))


@pytest.mark.slow
def test_a_best_response_beats_a_frozen_zero_action_player(tmp_path: Path) -> None:
    from stackarena.platform.cli.exploit import exploitability_table
    from stackarena.platform.experiments.exploit import train_best_responses

    grid = Grid("CompetitiveCartpoles-v0", ("maddpg",), (), (), 1, 300,
                tiny_runs(checkpoint_every=300), {})  # fmt: skip
    url = default_url(tmp_path)
    assert run_sweep(SweepRequest(grid, "z", tmp_path, url), use_ray=False).done == 1
    _zero_the_actor(tmp_path, 0)
    before = run_tournament(
        TournamentRequest.of("z", "self", tmp_path, url, games=10), use_ray=False
    )
    assert before.played == 10
    with sqlite3.connect(tmp_path / "arena.db") as c:
        start = -c.execute("select avg(score) from games").fetchone()[0]  # player 1's view
    outcome = train_best_responses(url, tmp_path, "z", 0, 10_000, {}, use_ray=False)
    assert outcome.done == 1
    run_tournament(
        TournamentRequest.of("z-exploit0", "self", tmp_path, url, games=10), use_ray=False
    )
    (row,) = exploitability_table(url, "z", 0)
    assert row["mean"] > 0 and row["mean"] > start + 10  # it learned to outlast the zero player
    # the co-trained partner's score against the agent is the baseline it had to beat
    assert row["partner"] == pytest.approx(start) and row["undertrained"] == 0
    again = train_best_responses(url, tmp_path, "z", 0, 10_000, {}, use_ray=False)
    assert (again.done, again.skipped) == (0, 1)  # stored and resumable like any run

    # A best response that scores below the partner is flagged, and so is the comparison.
    with sqlite3.connect(tmp_path / "arena.db") as c:
        c.execute(
            "update games set score = 1000 where tournament_id in (select t.id from "
            "tournaments t join sweeps s on s.id = t.sweep_id where s.name = 'z-exploit0')"
        )
    (row,) = exploitability_table(url, "z", 0)
    assert row["mean"] == -1000 and row["undertrained"] == 1
    engine = open_store(url)
    section = exploit_section(load(engine, "z"), "maddpg")
    engine.dispose()
    assert section is not None
    assert any("undertrained" in n and "lower bounds only" in n for n in section.notes)
