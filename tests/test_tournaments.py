"""Tournaments: schedules, the batched runner, the store, resume after SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_runs

from stackarena.platform.core.errors import ConfigError
from stackarena.platform.core.store import default_url
from stackarena.tournaments import schedule as sched
from stackarena.tournaments.kinds import KINDS, Kind, Params, option
from stackarena.tournaments.play import checkpoint_loader, play_chunk
from stackarena.tournaments.run import TournamentRequest, run_tournament

PLATFORM = [sys.executable, "-c", "from stackarena.platform.cli.main import main; main()"]


def agents(n_settings: int = 2, seeds: int = 4) -> list[sched.TrainedAgent]:
    return [
        sched.TrainedAgent(10 * s + i, f"s{s}", i) for s in range(n_settings) for i in range(seeds)
    ]


def test_schedule_counts_seeds_and_order() -> None:
    rr = sched.cross_seed_round_robin("t", agents(), games=20)
    assert len(rr) == 2 * 4 * 4 * 20  # the paper's 320 games per setting
    assert rr == sched.cross_seed_round_robin("t", list(reversed(agents())), games=20)
    assert len({m.key for m in rr}) == len(rr)
    assert len({m.seed for m in rr}) == len(rr)  # every game its own seed
    assert rr[0].seed != sched.cross_seed_round_robin("u", agents(), 20)[0].seed
    assert len(sched.cross_seed_round_robin("t", agents(), 20, settings=["s1"])) == 320
    h = sched.heuristic_opponent("t", agents(), "balancer", role=1, games=100)
    assert len(h) == 8 * 100 and all(m.p0.label == "scripted:balancer" for m in h)
    cross = sched.cross_setting_matrix("t", agents(), games=5)
    assert len(cross) == 2 * 4 * 5  # s0 vs s1 and s1 vs s0, seed by seed


def test_round_robin_stores_settings_x_seeds_x_seeds_x_games(copy_trained) -> None:
    root = copy_trained("a")
    request = TournamentRequest.of(
        "tiny", "round-robin", root, default_url(root), games=3, trajectories="1"
    )
    first = run_tournament(request, use_ray=False)
    assert (first.expected, first.played) == (2 * 2 * 2 * 3, 24)
    again = run_tournament(request, use_ray=False)
    assert (again.played, again.skipped) == (0, 24)
    with sqlite3.connect(root / "arena.db") as c:
        assert c.execute("select count(*) from games").fetchone()[0] == 24
        rows = c.execute(
            "select game_index, trajectory, length, score, env_id from games"
        ).fetchall()
    for game_index, trajectory, length, score, env_id in rows:
        assert env_id == "CompetitiveCartpoles-v0" and abs(score) <= length
        assert (trajectory is not None) == (game_index < 1)
        if trajectory:
            with np.load(root / trajectory) as t:
                assert t["state"].shape == (length, 10) and t["reward"].sum() == score


@pytest.mark.ray
def test_sigkill_mid_tournament_then_rerun_gives_the_uninterrupted_scores(copy_trained):
    straight = copy_trained("straight")
    killed = copy_trained("killed")
    args = [
        "tournament",
        "round-robin",
        "tiny",
        "--games",
        "150",
        "--workers",
        "1",
        "--trajectories",
        "none",
    ]
    proc = subprocess.Popen(
        [*PLATFORM, *args, "--root", str(killed)],
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 240
    stored = 0
    while time.monotonic() < deadline and stored < 150:
        time.sleep(0.3)
        with sqlite3.connect(killed / "arena.db") as c:
            tables = {r[0] for r in c.execute("select name from sqlite_master")}
            if "games" in tables:
                stored = c.execute("select count(*) from games").fetchone()[0]
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 150 <= stored < 1200, stored
    for root in (killed, straight):
        done = subprocess.run(
            [*PLATFORM, *args, "--root", str(root)], capture_output=True, text=True, timeout=600
        )
        assert done.returncode == 0, done.stderr
    scores = []
    for root in (killed, straight):
        with sqlite3.connect(root / "arena.db") as c:
            rows = c.execute(
                "select p0, p1, game_index, score, length from games order by p0, p1, game_index"
            ).fetchall()
            assert len(rows) == 2 * 2 * 2 * 150 == len(set(r[:3] for r in rows))
            scores.append(rows)
    assert scores[0] == scores[1]
    listed = subprocess.run(
        [*PLATFORM, "tournament", "list", "--json", "--root", str(killed)],
        capture_output=True,
        text=True,
    )
    (row,) = json.loads(listed.stdout)
    assert row["games_expected"] == row["games_stored"] == 1200


def test_trained_and_scripted_players_are_interchangeable(trained: Path) -> None:
    with sqlite3.connect(trained / "arena.db") as c:
        cid, path, sha = c.execute("select id, path, sha256 from checkpoints limit 1").fetchone()
    trained_ref = sched.AgentRef("checkpoint", str(cid))
    loader = checkpoint_loader({trained_ref.label: (str(trained / path), sha)})
    players = [trained_ref] + [
        sched.AgentRef("scripted", n) for n in ("random", "zero", "balancer")
    ]
    for p0 in players:
        for p1 in players:
            matches = [sched.Match(p0, p1, g, 100 + g, "x") for g in range(2)]
            results = play_chunk(
                "CompetitiveCartpoles-v0", {}, matches, loader, [False, False], None
            )
            for r in results:
                assert r.returns["player_0"] == -r.returns["player_1"] == r.score
                assert r.outcome in ("player_0", "player_1", "draw")
    # a batch of games gives each game the result it has alone
    many = [sched.Match(trained_ref, players[1], g, 7 + g, "x") for g in range(4)]
    together = play_chunk("CompetitiveCartpoles-v0", {}, many, loader, [False] * 4, None)
    alone = [play_chunk("CompetitiveCartpoles-v0", {}, [m], loader, [False], None)[0] for m in many]
    assert [r.score for r in together] == [r.score for r in alone]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["tournament", "round-robin", "nosuch"], "no sweep named 'nosuch'"),
        (["tournament", "heuristic", "tiny", "--opponent", "ghost"], "unknown opponent 'ghost'"),
        (["tournament", "round-robin", "tiny", "--trajectories", "x"], "--trajectories"),
        (["tournament", "round-robin", "tiny", "--games", "0"], "--games must be ≥ 1"),
        (["tournament", "round-robin", "tiny", "--setting", "bogus"], "not a finished setting"),
        (["replay", "999", "--out", "x.png"], "no game 999"),
    ],
)
def test_bad_input_one_line_exit_2_nothing_written(copy_trained, tmp_path, args, message) -> None:
    root = copy_trained("r")
    with sqlite3.connect(root / "arena.db") as c:
        before = (
            c.execute("select count(*) from tournaments").fetchone()[0]
            if c.execute("select count(*) from sqlite_master where name='tournaments'").fetchone()[
                0
            ]
            else 0
        )
    done = subprocess.run(
        [*PLATFORM, *args, "--root", str(root)], capture_output=True, text=True, cwd=tmp_path
    )
    assert done.returncode == 2 and message in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    with sqlite3.connect(root / "arena.db") as c:
        assert c.execute("select count(*) from tournaments").fetchone()[0] == before
    assert not (tmp_path / "x.png").exists()
    missing = subprocess.run(
        [*PLATFORM, "tournament", "list", "--root", str(tmp_path / "none")],
        capture_output=True,
        text=True,
    )
    assert missing.returncode == 2 and "no store" in missing.stderr
    assert not (tmp_path / "none").exists()


def test_disturbance_evaluation_on_the_hopper(tmp_path: Path) -> None:
    from stackarena.platform.experiments.grid import Grid
    from stackarena.platform.experiments.sweep import SweepRequest, run_sweep

    root = tmp_path / "arena"
    grid = Grid(
        "HopperAdversary-v0",
        ("maddpg",),
        (0,),
        (1.0,),
        2,
        200,
        tiny_runs(checkpoint_every=200),
        {},
    )
    assert run_sweep(SweepRequest(grid, "hop", root, default_url(root)), use_ray=False).done == 2
    request = TournamentRequest.of(
        "hop",
        "disturbance",
        root,
        default_url(root),
        games=3,
        forces=(0.0, 10.0),
        max_steps=50,
        trajectories="none",
    )
    outcome = run_tournament(request, use_ray=False)
    assert (outcome.expected, outcome.played) == (2 * 2 * 3, 12)
    with sqlite3.connect(root / "arena.db") as c:
        rows = c.execute("select p1, stats, length from games").fetchall()
    assert {p1 for p1, _, _ in rows} == {"scripted:random@0N", "scripted:random@10N"}
    assert all(0 < length <= 50 for _, _, length in rows)
    assert {json.loads(s)["max_force"] for _, s, _ in rows} == {0.0, 10.0}
    again = run_tournament(request, use_ray=False)
    assert again.played == 0
    from stackarena.platform.core.store import open_store
    from stackarena.reports.build import build
    from stackarena.reports.data import load

    engine = open_store(default_url(root))
    sections = build(load(engine, "hop"))
    engine.dispose()
    (section,) = [s for s in sections if s.title.startswith("Tournament")]
    caption, layout, _ = section.tables[0]
    assert "paper's layout" in caption and list(layout.columns) == ["setting", "0 N", "10 N"]
    assert list(layout["setting"]) == ["maddpg"]


# A kind added the way the README says: one class and its KINDS entry, nothing else.
@dataclass(frozen=True, kw_only=True)
class GauntletParams(Params):
    against: str = option(help="The setting whose player-1 agents every player 0 meets.")
    games: int = option(2, "Games per pairing.")


class Gauntlet(Kind):
    name = "gauntlet"
    help = "Every trained player 0 against each player-1 agent of one setting."
    parameters = GauntletParams

    def check(self, params, sweep):
        if params.against not in {r.setting for r in sweep.runs}:
            raise ConfigError(f"--against: no setting {params.against!r} in {sweep.name}")

    def schedule(self, name, params, players):
        panel = [b for b in players if b.setting == params.against]
        return [
            m
            for a in players
            for b in panel
            for m in sched.pairing(name, a.ref(), b.ref(), params.games, a.setting)
        ]

    def report(self, view):
        view.note(f"Every player 0 met the player-1 agents of {view.params.against}.")


def test_a_new_kind_is_one_class_and_one_entry(copy_trained, monkeypatch, tmp_path) -> None:
    import typer
    from typer.testing import CliRunner

    from stackarena.platform.cli.tournament import kind_command
    from stackarena.platform.studies.study import commands, load_study
    from stackarena.reports.build import make_report

    monkeypatch.setitem(KINDS, "gauntlet", Gauntlet())
    root = copy_trained("gauntlet")
    app = typer.Typer()
    app.callback()(lambda: None)  # a group, so that the command goes by its name
    app.command("gauntlet")(kind_command(KINDS["gauntlet"]))
    run = CliRunner().invoke
    assert "--against" in run(app, ["gauntlet", "--help"]).output
    bad = run(app, ["gauntlet", "tiny", "--against", "nosuch", "--no-ray", "--root", str(root)])
    assert str(bad.exception) == "--against: no setting 'nosuch' in tiny"  # main() prints it
    good = run(app, ["gauntlet", "tiny", "--against", "maddpg", "--no-ray", "--root", str(root)])
    assert good.exit_code == 0, good.output
    assert "16 games played" in good.output  # 4 players 0 × 2 players 1 of maddpg × 2 games
    again = run(app, ["gauntlet", "tiny", "--against", "maddpg", "--no-ray", "--root", str(root)])
    assert "0 games played, 16 already stored" in again.output
    with sqlite3.connect(root / "arena.db") as c:
        kind, config = c.execute("select kind, config from tournaments").fetchone()
        panel = c.execute(
            "select distinct r.setting from games g join checkpoints k on k.id = "
            "g.p1_checkpoint_id join runs r on r.id = k.run_id"
        ).fetchall()
    assert kind == "gauntlet" and json.loads(config)["against"] == "maddpg"
    assert panel == [("maddpg",)]
    (html,) = make_report(default_url(root), "tiny", tmp_path / "report", ("html",))
    text = html.read_text()
    assert "Tournament 1: gauntlet" in text
    assert "Every player 0 met the player-1 agents of maddpg." in text
    study = tmp_path / "s.toml"
    study.write_text(
        '[study]\nname = "s"\n\n[[sweep]]\nname = "a"\ngame = "cartpoles"\n\n'
        '[[tournament]]\nkind = "gauntlet"\nsweep = "a"\nagainst = "maddpg"\n'
    )
    assert ["tournament", "gauntlet", "a", "--against=maddpg"] in commands(load_study(study))


def test_a_tournament_never_adds_its_games_to_another_of_the_same_name(copy_trained) -> None:
    """A stored round-robin renamed to the name a heuristic tournament would take: the
    heuristic tournament is refused in one line and the round-robin keeps its games."""
    root = copy_trained("collide")
    url = default_url(root)
    heuristic = TournamentRequest.of("tiny", "heuristic", root, url, games=1, opponent="zero")
    named = run_tournament(heuristic, use_ray=False).name
    rr = run_tournament(TournamentRequest.of("tiny", "round-robin", root, url, games=1),
                        use_ray=False)  # fmt: skip
    with sqlite3.connect(root / "arena.db") as c:
        c.execute("delete from games where tournament_id = "
                  "(select id from tournaments where name = ?)", (named,))  # fmt: skip
        c.execute("delete from tournaments where name = ?", (named,))
        c.execute("update tournaments set name = ? where name = ?", (named, rr.name))
        before = c.execute("select count(*) from games").fetchone()[0]
    with pytest.raises(ConfigError) as refused:
        run_tournament(heuristic, use_ray=False)
    assert "is another (round-robin of its own record)" in str(refused.value)
    assert "\n" not in str(refused.value)
    with sqlite3.connect(root / "arena.db") as c:
        assert c.execute("select count(*) from games").fetchone()[0] == before
        kinds = c.execute("select kind from tournaments where name = ?", (named,)).fetchall()
    assert kinds == [("round-robin",)]
