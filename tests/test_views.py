"""What a user watches and reads: rendered games, replay videos, TensorBoard curves,
and the run and game listings of the CLI."""

from __future__ import annotations

import json
import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_runs

from stackarena.envs import REGISTRY, make
from stackarena.platform.core.store import default_url
from stackarena.tournaments.run import TournamentRequest, run_tournament

PLATFORM = [sys.executable, "-c", "from stackarena.platform.cli.main import main; main()"]


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*PLATFORM, *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.parametrize("env_id", sorted(REGISTRY))
def test_every_game_renders_rgb_frames_of_its_scene(env_id: str) -> None:
    env = make(env_id, render_mode="rgb_array")
    assert env.metadata["render_modes"] == ["rgb_array", "human"]
    assert env.render_mode == "rgb_array" and env.metadata["render_fps"] == round(1 / env.dt)
    env.width, env.height = 160, 120
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (120, 160, 3) and first.dtype == np.uint8
    assert first.std() > 5  # a scene, not a blank frame
    for _ in range(15):
        env.step({a: env.action_space(a).high for a in env.possible_agents})
        if not env.agents:
            break
    assert np.abs(env.render().astype(int) - first).sum() > 0  # the bodies moved
    env.close()
    with pytest.raises(ValueError, match="render_mode must be one of"):
        make(env_id, render_mode="video")
    with pytest.raises(RuntimeError, match="without a render_mode"):
        make(env_id).render()


@pytest.fixture(scope="module")
def played(trained: Path, tmp_path_factory) -> Path:
    import shutil

    root = Path(shutil.copytree(trained, tmp_path_factory.mktemp("views") / "arena"))
    run_tournament(
        TournamentRequest.of("tiny", "round-robin", root, default_url(root), games=2), use_ray=False
    )
    return root


def test_replay_video_retraces_the_stored_game(played: Path, tmp_path: Path) -> None:
    import imageio.v2 as imageio

    from stackarena.tournaments.replay import load_game, replay_frames

    with sqlite3.connect(played / "arena.db") as c:
        game_id, length = c.execute(
            "select id, length from games where trajectory is not null order by id limit 1"
        ).fetchone()
    done = cli("replay", str(game_id), "--out", str(tmp_path / "g.mp4"), "--root", str(played))
    assert done.returncode == 0, done.stderr
    reader = imageio.get_reader(tmp_path / "g.mp4")
    meta = reader.get_meta_data()
    assert meta["codec"] == "h264" and meta["size"] == (480, 360)
    frames = [f for f in reader]
    # real time: 50 steps/s shown at 25 frames/s, one frame per two steps, start included
    assert len(frames) == len(range(0, length + 1, 2))
    assert cli("replay", str(game_id), "--out", str(tmp_path / "g.gif"), "--root",
               str(played)).returncode == 0  # fmt: skip
    assert imageio.get_reader(tmp_path / "g.gif").get_length() >= 2
    # A trajectory whose actions were changed no longer replays: the check catches it.
    game = load_game(default_url(played), played, game_id)
    game.arrays["act0"][:] = -game.arrays["act0"]
    from stackarena.platform.experiments.grid import ConfigError

    with pytest.raises(ConfigError, match="does not replay"):
        list(replay_frames(game, 64, 48))


def test_games_and_tournament_list_lead_to_a_replay(played: Path) -> None:
    listed = cli("tournament", "list", "--root", str(played))
    header, row = listed.stdout.splitlines()[:2]
    assert header.split()[:4] == ["id", "kind", "sweep", "games"] and "16/16" in row
    games = json.loads(cli("games", "1", "--json", "--limit", "0", "--root", str(played)).stdout)
    assert len(games) == 16 and sum(g["trajectory"] is not None for g in games) == 8
    text = cli("games", "1", "--limit", "3", "--root", str(played)).stdout.splitlines()
    assert text[0].split()[:3] == ["game", "player", "0"] and "13 more" in text[-2]
    assert text[-1].startswith("players: setting #seed role @step")
    first = next(g for g in games if g["trajectory"] is not None)
    assert first["player0"].endswith("player_0 @300") and " #" in first["player0"]
    (played / first["trajectory"]).unlink()  # a trajectory whose file is gone: not "yes"
    shown = cli("games", "1", "--limit", "0", "--root", str(played)).stdout
    assert "not kept" in shown
    bad = cli("games", "7", "--root", str(played))
    assert bad.returncode == 2 and bad.stderr.strip() == "error: no tournament 7 (tournaments: 1)"


def test_runs_lists_ids_scores_actors_and_failure_reasons(played: Path, tmp_path: Path) -> None:
    rows = json.loads(cli("runs", "tiny", "--json", "--root", str(played)).stdout)
    assert len(rows) == 4 and all(r["status"] == "done" for r in rows)
    for r in rows:
        assert r["actors"].startswith("runs/tiny/") and (played / r["actors"]).is_file()
        assert r["steps_done"] == 300 and r["seconds"] > 0 and r["steps_per_s"] > 0
        assert r["score_last10"] is not None
    with sqlite3.connect(played / "arena.db") as c:  # last 10 episodes, by hand
        c.execute(
            "update runs set status='failed', error=? where id=1", ("Traceback\nValueError: boom",)
        )
        values = [v for (v,) in c.execute(
            "select value from metrics where run_id=2 and name='episode/score' "
            "order by step desc, id desc limit 10"
        )]  # fmt: skip
    rows = json.loads(cli("runs", "tiny", "--json", "--root", str(played)).stdout)
    assert rows[1]["score_last10"] == pytest.approx(np.mean(values))
    assert rows[0]["error"] == "ValueError: boom" and rows[0]["actors"] is None
    table = cli("runs", "tiny", "--root", str(played)).stdout
    assert "ValueError: boom" in table and "score_last10" in table
    assert "time" in table and "|Q| max" in table  # each run's training time, its critic's |Q|
    assert re.search(r"\b\d+m\d\ds\b", table)
    csv = tmp_path / "runs.csv"
    assert cli("runs", "tiny", "--export", str(csv), "--root", str(played)).returncode == 0
    import pandas as pd

    frame = pd.read_csv(csv)
    assert "last/update/critic_loss" in frame.columns and "last_metrics" not in frame.columns
    assert cli("runs", "tiny", "--export", str(tmp_path / "r.parquet"), "--root",
               str(played)).returncode == 0  # fmt: skip
    assert pd.read_parquet(tmp_path / "r.parquet").shape == frame.shape


def test_a_sweep_mirrors_its_stored_metrics_to_tensorboard(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from stackarena.platform.experiments.grid import Grid
    from stackarena.platform.experiments.sweep import SweepRequest, run_sweep

    root = tmp_path / "arena"
    grid = Grid("CompetitiveCartpoles-v0", ("st-maddpg",), (0,), (1.0,), 1, 300,
                tiny_runs(checkpoint_every=150), {})  # fmt: skip
    assert run_sweep(SweepRequest(grid, "tb", root, default_url(root)), use_ray=False).done == 1
    events = EventAccumulator(str(root / "tensorboard" / "tb" / "st-maddpg-leader0-lam1" / "seed0"))
    events.Reload()
    with sqlite3.connect(root / "arena.db") as c:
        stored = c.execute(
            "select step, value from metrics where name='update/residual_estimate' order by step"
        ).fetchall()
    mirrored = [(e.step, e.value) for e in events.Scalars("update/residual_estimate")]
    assert len(stored) == 3 and [s for s, _ in mirrored] == [s for s, _ in stored]
    assert [v for _, v in mirrored] == pytest.approx([v for _, v in stored], rel=1e-6)  # float32
    # the run's config as its hyperparameters, in the same event file
    from tensorboard.plugins.hparams import plugin_data_pb2

    content = events.SummaryMetadata("_hparams_/session_start_info").plugin_data.content
    start = plugin_data_pb2.HParamsPluginData.FromString(content).session_start_info.hparams
    assert start["lam"].number_value == 1.0 and start["leader"].number_value == 0
    assert start["setting"].string_value == "st-maddpg-leader0-lam1"


def test_no_ray_sweep_and_tournament_from_the_cli(tmp_path: Path) -> None:
    sets = [f"--set={k}={','.join(map(str, v)) if isinstance(v, tuple) else v}"
            for k, v in tiny_runs(checkpoint_every=200).items()]  # fmt: skip
    done = cli("sweep", "cartpoles", "--seeds", "1", "--steps", "200", "--leader", "0",
               "--no-ray", "--root", str(tmp_path), *sets)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "2 runs trained" in done.stdout
    done = cli("tournament", "round-robin", "cartpoles", "--games", "1", "--no-ray",
               "--root", str(tmp_path))  # fmt: skip
    assert done.returncode == 0 and "2 games played" in done.stdout, done.stderr


def test_a_tournament_that_stores_nothing_leaves_no_row(copy_trained, monkeypatch) -> None:
    import stackarena.tournaments.run as run

    root = copy_trained("norow")

    def broken(job):
        raise RuntimeError("the chunk could not be played")

    monkeypatch.setattr(run, "play_job", broken)
    request = TournamentRequest.of("tiny", "round-robin", root, default_url(root), games=2)
    outcome = run_tournament(request, use_ray=False)
    assert outcome.played == 0 and len(outcome.problems) == 2  # one per setting's chunk
    assert all("could not be played" in p for p in outcome.problems)
    with sqlite3.connect(root / "arena.db") as c:
        assert c.execute("select count(*) from tournaments").fetchone()[0] == 0


def test_the_cli_answers_help_without_torch_ray_or_mujoco() -> None:
    """`platform --help` and every command's help stay fast: nothing heavy is imported."""
    probe = (
        "import sys\n"
        "from stackarena.platform.cli.main import main\n"
        "for argv in (['--help'], ['sweep', '--help'], ['tournament', 'ladder', '--help']):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "print(sorted(m for m in ('torch', 'ray', 'mujoco') if m in sys.modules))\n"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]"


def test_a_replay_plays_at_real_time_at_every_game_rate() -> None:
    from stackarena.envs import REGISTRY, make
    from stackarena.tournaments.replay import video_rate

    assert video_rate(50.0) == (2, 25.0)  # cartpoles: not 30 fps of every second step
    assert video_rate(50.0, 50.0) == (1, 50.0) and video_rate(125.0, 60.0) == (2, 62.5)
    for env_id in REGISTRY:
        step_fps = 1.0 / make(env_id).dt
        every, fps = video_rate(step_fps)
        assert fps <= 30.0 and every * fps == step_fps  # a second of frames: a second of game
