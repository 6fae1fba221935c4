"""Study files: validation with file, line and key; a quick study end to end through the
CLI, resumed and grown; seeds that derive from the setting, not the sweep's name."""

from __future__ import annotations

import dataclasses
import json
import sqlite3
from pathlib import Path

import pytest

from stackarena.platform.cli.main import main
from stackarena.platform.studies.study import StudyError, commands, load_study

STUDIES = Path(__file__).resolve().parent.parent / "studies"


def cli(capsys, *args: str) -> tuple[int, str, str]:
    try:
        main(list(args))
        code = 0
    except SystemExit as exit_:
        code = int(exit_.code or 0)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("name", ["cartpoles", "hopper", "fencing", "stackelberg-solvers"])
@pytest.mark.parametrize("scale", ["paper", "quick"])
def test_the_shipped_studies_validate_and_make_the_clis_commands(name, scale) -> None:
    study = load_study(STUDIES / f"{name}.toml", scale)
    lines = commands(study)
    assert lines[-1][0] == "report" and "--separate" in lines[-1]
    kinds = [line[0] for line in lines]
    assert kinds.count("sweep") == len(study.sweeps) >= 1
    if scale == "quick":
        assert all(s.name.endswith("-quick") for s in study.sweeps)
        assert all(s.steps <= 600 for s in study.sweeps)


def test_the_paper_studies_hold_the_papers_settings() -> None:
    cartpoles = load_study(STUDIES / "cartpoles.toml")
    symmetric, force30, ablation, *healthy = cartpoles.sweeps
    assert symmetric.seeds == force30.seeds == 4 and symmetric.steps >= 100_000
    assert symmetric.values["warmup_steps"] == 10_000 and force30.env == {"force_ratio": 0.3}
    assert ablation.axes == {"cg_iters": (5, 20)}
    # the reproduction again on the ablation's healthy learners: 8 paired seeds, both games
    assert [s.env for s in healthy] == [{}, {"force_ratio": 0.3}]
    for s in healthy:
        assert s.seeds == 8 and s.paired_seeds and s.steps >= 100_000
        assert s.values["warmup_steps"] == 10_000 and s.values["critic_head"] == "bounded"
        assert (s.values["solver"], s.values["cg_iters"]) == ("minres", 10)
    assert [t.options["games"] for t in cartpoles.tournaments] == [20] * 7
    hopper = load_study(STUDIES / "hopper.toml")
    assert hopper.sweeps[0].algos == ("maddpg", "st-maddpg", "ppo", "st-ppo")
    assert hopper.sweeps[0].lambdas == (5000,) and hopper.sweeps[0].seeds == 20
    disturbance = hopper.tournaments[0].options
    assert disturbance == {"forces": "0,0.1,10", "trials": 100, "max_steps": 3000}
    fencing = load_study(STUDIES / "fencing.toml")
    assert fencing.pretrains[0].rounds == 2 and fencing.sweeps[0].init == "fencing-pretrain"
    assert fencing.sweeps[0].lambdas == (50, 500, 1000) and fencing.sweeps[0].seeds == 10
    assert fencing.tournaments[0].options["games"] == 100


def test_the_solver_ablation_pairs_its_seeds_and_spans_the_remedies() -> None:
    ablation = load_study(STUDIES / "stackelberg-solvers.toml")
    assert all(s.paired_seeds and s.seeds == 8 and s.steps >= 50_000 for s in ablation.sweeps)
    remedies = [
        (s.values.get("target_clip"), s.values.get("critic_loss")) for s in ablation.sweeps[:3]
    ]
    assert remedies == [(None, None), (True, None), (None, "huber")]
    for s in ablation.sweeps:
        line = next(
            c for c in commands(ablation) if c[:4] == ["sweep", "cartpoles", "--name", s.name]
        )
        assert "--paired-seeds" in line


GOOD = """[study]
name = "s"

[[sweep]]
name = "a"
game = "cartpoles"
seeds = 2
steps = 300
set = { hidden = [16, 16], batch_size = 16 }

[[tournament]]
kind = "round-robin"
sweep = "a"
games = 2
"""


@pytest.mark.parametrize(
    ("change", "line", "message"),
    [
        (("seeds = 2", 'seeds = "two"'), 7, "sweep[0].seeds: expected an integer"),
        (("steps = 300", "steps = 300\nstep = 5"), 9, "sweep[0].step: unknown key"),
        (("batch_size = 16", "batch_size = -3"), 9, "sweep[0].set.batch_size: --set batch_size=-3"),
        (("batch_size = 16", "lr = [0.001, -1]"), 9, "sweep[0].set.lr: --axis lr"),
        (('game = "cartpoles"', 'game = "chess"'), 6, "sweep[0].game: unknown"),
        (('sweep = "a"', 'sweep = "b"'), 13, "tournament[0].sweep: no sweep named 'b'"),
        (("games = 2", 'games = 2\nopponent = "x"'), 15, "tournament[0].opponent: round-robin"),
        (('kind = "round-robin"', 'kind = "melee"'), 12, "tournament[0].kind: unknown kind"),
        (('name = "a"', 'name = "../a"'), 5, "sweep[0].name:"),
        (('[study]\nname = "s"', '[study]\ntitle = "t"'), 1, "study.name: missing"),
        (("[[tournament]]", "[[tournament]"), 0, "not valid TOML"),
    ],
)
def test_a_bad_study_file_names_its_file_line_and_key(tmp_path, change, line, message) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(GOOD.replace(*change))
    with pytest.raises(StudyError) as error:
        load_study(path)
    text = str(error.value)
    assert text.startswith(f"{path}:{line}: " if line else f"{path}: "), text
    assert message in text and "\n" not in text


SCALED = (
    GOOD
    + """
[scale.quick]
steps = 200
set = { hidden = [8, 8], warmup_step = 50 }
"""
)


def test_a_mistake_in_a_scale_is_named_at_its_line_by_check_at_any_scale(tmp_path, capsys) -> None:
    path = tmp_path / "scaled.toml"
    path.write_text(SCALED)
    with pytest.raises(StudyError) as error:
        load_study(path, "quick")
    assert str(error.value).startswith(f"{path}:18: scale.quick.set.warmup_step: "), error.value
    load_study(path)  # the paper scale does not use the quick table
    code, _, err = cli(capsys, "study", "check", str(path))  # every scale checked
    assert code == 2 and "scale.quick.set.warmup_step" in err


def test_a_quick_study_runs_resumes_and_grows_through_the_cli(tmp_path, capsys) -> None:
    root = tmp_path / "arena"
    study = STUDIES / "cartpoles.toml"
    code, out, err = cli(capsys, "study", "run", str(study), "--scale", "quick", "--no-ray",
                         "--root", str(root))  # fmt: skip
    assert code == 0, err
    assert "all 13 steps done" in out
    report = root / "reports" / "report-cartpoles-quick.html"
    assert report.is_file() and (root / "reports" / "report-cartpoles-quick.pdf").is_file()
    page = report.read_text()
    body = page[page.index("</nav>") :]  # (after the table of contents)
    assert "<nav class='toc'><h2>Contents</h2>" in page
    top = body[body.index("The experiment") : body.index("cartpoles-symmetric-quick: Runs")]
    assert "cartpoles-symmetric-quick: Tournament 1 (round-robin): " in top  # verdicts,
    assert "scores higher than" in top and "<img" in top  # and the score by setting
    with sqlite3.connect(root / "arena.db") as c:
        counts = [c.execute(f"select count(*) from {t}").fetchone()[0] for t in
                  ("runs", "checkpoints", "metrics", "games")]  # fmt: skip
        # 5 sweeps of 2 settings × 2 seeds; 5 round-robins of 2 settings × 2 × 2 seeds × 2
        # games, 2 cross-setting tournaments of 2 pairings × 2 seeds × 2 games
        assert counts[0] == 20 and counts[3] == 5 * 2 * 2 * 2 * 2 + 2 * 2 * 2 * 2
    code, out, err = cli(capsys, "study", "run", str(study), "--scale", "quick", "--no-ray",
                         "--root", str(root))  # fmt: skip
    assert code == 0 and "0 runs trained, 4 already done" in out
    with sqlite3.connect(root / "arena.db") as c:
        again = [c.execute(f"select count(*) from {t}").fetchone()[0] for t in
                 ("runs", "checkpoints", "metrics", "games")]  # fmt: skip
    assert again == counts  # nothing twice
    code, out, _ = cli(capsys, "study", "status", str(study), "--scale", "quick",
                       "--root", str(root))  # fmt: skip
    assert code == 0 and out.count("done") >= 7 and "to do" not in out
    # at the scale that was not run: every step to do, no "0/0", and where to look
    code, out, err = cli(capsys, "study", "status", str(study), "--root", str(root))
    assert code == 0 and "done" not in out and "0/0" not in out
    assert f"platform study status {study} --scale quick" in err

    # a third seed: the sweep grows by one run per setting, the others stay as they are
    grown = tmp_path / "grown.toml"
    text = study.read_text().replace("seeds = 2\ngames = 2", "seeds = 3\ngames = 2")
    grown.write_text(text)
    code, out, err = cli(capsys, "study", "run", str(grown), "--scale", "quick", "--no-ray",
                         "--root", str(root))  # fmt: skip
    assert code == 0, err
    assert "2 runs trained, 4 already done" in out
    # a change to what the runs share is refused with the difference, storing nothing
    changed = tmp_path / "changed.toml"
    changed.write_text(study.read_text().replace("steps = 600", "steps = 700"))
    code, _, err = cli(capsys, "study", "run", str(changed), "--scale", "quick", "--no-ray",
                       "--root", str(root))  # fmt: skip
    assert code == 2 and "steps: 600 → 700" in err


def test_a_runs_seed_and_key_follow_its_setting_not_its_sweeps_name(tmp_path, capsys) -> None:
    root = tmp_path / "arena"
    base = ["sweep", "cartpoles", "--algo", "maddpg", "--seeds", "2", "--steps", "200",
            "--dry-run", "--root", str(root), "--set=hidden=8,8"]  # fmt: skip
    _, first, _ = cli(capsys, *base, "--name", "one")
    _, second, _ = cli(capsys, *base, "--name", "two")
    seeds = [line.split()[1:] for line in first.splitlines()[1:]]
    assert seeds and seeds == [line.split()[1:] for line in second.splitlines()[1:]]


def test_an_axis_spans_config_keys_and_game_options(tmp_path, capsys) -> None:
    code, out, err = cli(capsys, "sweep", "cartpoles", "--algo", "st-maddpg", "--leader", "0",
                         "--lambda", "1", "--seeds", "1", "--steps", "100", "--dry-run",
                         "--axis", "cg_iters=5,20", "--axis", "env.force_ratio=1,0.3",
                         "--root", str(tmp_path))  # fmt: skip
    assert code == 0, err
    settings = [line.split()[0] for line in out.splitlines()[1:]]
    assert settings == [
        "st-maddpg-leader0-lam1-cg_iters5-force_ratio1",
        "st-maddpg-leader0-lam1-cg_iters5-force_ratio0.3",
        "st-maddpg-leader0-lam1-cg_iters20-force_ratio1",
        "st-maddpg-leader0-lam1-cg_iters20-force_ratio0.3",
    ]
    code, _, err = cli(capsys, "sweep", "cartpoles", "--axis", "cg_iters=5,5", "--dry-run",
                       "--root", str(tmp_path))  # fmt: skip
    assert code == 2 and "give each value once" in err
    # one value is an axis a sweep can grow along later
    code, out, _ = cli(capsys, "sweep", "cartpoles", "--algo", "st-maddpg", "--leader", "0",
                       "--axis", "cg_iters=5", "--dry-run", "--root", str(tmp_path))  # fmt: skip
    assert code == 0 and "st-maddpg-leader0-lam1-cg_iters5 " in out


def test_an_earlier_releases_sweep_keeps_its_seeds(tmp_path) -> None:
    """A grid stored without a seed scheme or axes (release 3) is made to name them by
    the store's migration when the store is opened: its seeds derive from its name, as
    that release derived them, and it grows (more seeds) along them."""
    import sqlalchemy as sa
    from alembic import command
    from sqlalchemy.orm import Session

    from stackarena.platform.core.store import Sweep, _alembic, default_url, open_store
    from stackarena.platform.experiments.grid import Grid, derive_seed, merge_grids, runs

    url = default_url(tmp_path)
    open_store(url).dispose()
    engine = sa.create_engine(url)
    with engine.begin() as c:  # the store as release 5 left it, with a release-3 grid
        command.downgrade(_alembic(c), "v5")
    grid = Grid("CompetitiveCartpoles-v0", ("maddpg",), (0,), (1.0,), 2, 100, {}, {})
    old = {k: v for k, v in grid.to_json().items() if k not in ("axes", "seed_scheme")}
    with Session(engine) as session, session.begin():
        session.add(Sweep(name="old", env_id=grid.env_id, grid=old, code_version="3"))
    engine.dispose()
    engine = open_store(url)
    with Session(engine) as session:
        stored = session.scalar(sa.select(Sweep.grid).where(Sweep.name == "old"))
    engine.dispose()
    assert stored["seed_scheme"] == "sweep" and stored["axes"] == {}
    merged = merge_grids(stored, dataclasses.replace(grid, seeds=3))
    assert merged.seed_scheme == "sweep" and merged.seeds == 3
    assert [r.config.seed for r in runs(merged, "old")] == [
        derive_seed("old", "maddpg", i) for i in range(3)
    ]
    assert json.dumps(merged.to_json()["axes"]) == "{}"


@pytest.mark.parametrize("name", ["hopper", "fencing"])
def test_the_other_studies_run_at_their_quick_scale(name, tmp_path, capsys) -> None:
    study = STUDIES / f"{name}.toml"
    root = tmp_path / "arena"
    code, out, err = cli(capsys, "study", "run", str(study), "--scale", "quick", "--no-ray",
                         "--root", str(root))  # fmt: skip
    assert code == 0, err
    assert (root / "reports" / f"report-{name}-quick.html").is_file()
    code, out, _ = cli(capsys, "study", "status", str(study), "--scale", "quick",
                       "--root", str(root))  # fmt: skip
    assert code == 0 and "to do" not in out and "partly" not in out


@pytest.mark.parametrize("name", ["hopper", "fencing"])
def test_the_machine_scale_is_the_issues_size(name) -> None:
    study = load_study(STUDIES / f"{name}.toml", "machine")
    assert all(s.name.endswith("-machine") for s in study.sweeps + study.pretrains)
    mean, summed = study.sweeps  # the paper's λ on the mean loss, then on the summed loss
    assert summed.name == mean.name.replace("-machine", "-sum-machine")
    assert summed.axes == {"lam_unit": ("sum",), "solver": ("cg-reference",)}
    for sweep in study.sweeps:
        assert sweep.seeds == mean.seeds and sweep.steps == mean.steps
        if name == "hopper":
            assert sweep.seeds == 8 and sweep.steps >= 200_000
            assert sweep.algos == ("maddpg", "st-maddpg")  # PPO does not fit 2.5 h beside them
            assert study.tournaments[0].options["trials"] >= 20
        else:
            assert sweep.seeds >= 4 and len(study.pretrains) == 1
            assert sweep.lambdas == (50, 500, 1000) and sweep.leaders == (0, 1)
            assert study.tournaments[0].options["games"] == 100


def test_a_dry_run_estimates_the_training_time_from_a_measured_probe(capsys) -> None:
    from stackarena.platform.studies.estimate import _makespan, estimate_sweep

    assert _makespan([5.0, 3.0, 3.0, 1.0], 2) == 6.0 and _makespan([4.0], 3) == 4.0
    study = load_study(STUDIES / "cartpoles.toml", "quick")
    estimate = estimate_sweep(study.sweeps[0], workers=2)
    assert set(estimate.rates) == {"maddpg", "st-maddpg"} and min(estimate.rates.values()) > 0
    # 2 settings × 2 seeds in packs of 2 on 2 workers: the slower setting's one task
    slowest = study.sweeps[0].steps / min(estimate.rates.values())
    assert estimate.packs == [2] and estimate.seconds == pytest.approx(slowest)
    code, out, _ = cli(capsys, "study", "run", str(STUDIES / "cartpoles.toml"), "--scale",
                         "quick", "--dry-run", "--workers", "2")  # fmt: skip
    assert code == 0 and "training about" in out and "measured env steps/s" in out


@pytest.mark.parametrize("name", ["cartpoles", "hopper", "stackelberg-solvers"])
def test_a_studys_sweeps_are_the_grids_their_shown_command_lines_make(name, tmp_path, capsys):
    """A study builds its grids from the file's typed values, not from command lines;
    the lines `study check` shows must still make the same runs (the same keys)."""
    from stackarena.platform.experiments.grid import runs
    from stackarena.platform.studies.study import command_line, grid_of

    study = load_study(STUDIES / f"{name}.toml", "quick")
    for step in study.sweeps:
        code, out, err = cli(capsys, *command_line(step), "--dry-run", "--root", str(tmp_path))
        assert code == 0, err
        shown = [line.rsplit("key=", 1)[1] for line in out.splitlines()[1:]]
        assert shown == [r.key[:12] for r in runs(grid_of(step), step.name)]


def test_typed_values_are_checked_as_typed_not_as_text() -> None:
    """A study's (TOML's) values: an integer where a number is asked for is a number, a
    list of integers a layer size; text, booleans and NaN are refused where a number is."""
    from stackarena.platform.core.errors import ConfigError
    from stackarena.platform.experiments.grid import check_axes, check_overrides

    checked = check_overrides({"lr": 1, "hidden": [8, 8], "target_clip": True}, ("maddpg",))
    assert checked == {"lr": 1.0, "hidden": (8, 8), "target_clip": True}
    assert isinstance(checked["lr"], float)
    for bad in [{"lr": "0.001"}, {"lr": True}, {"lr": float("nan")}, {"hidden": [8, "8"]},
                {"target_clip": 1}, {"batch_size": 2.5}]:  # fmt: skip
        with pytest.raises(ConfigError) as error:
            check_overrides(bad, ("maddpg",))
        assert error.value.field == next(iter(bad))
    assert check_axes({"cg_iters": (5, 20)}, ("st-maddpg",)) == {"cg_iters": (5, 20)}
    with pytest.raises(ConfigError, match="give each value once"):
        check_axes({"cg_iters": (5, 5)}, ("st-maddpg",))


def test_a_refused_step_ends_the_study_in_one_line(copy_trained, tmp_path, capsys) -> None:
    """A study whose first sweep differs from a stored sweep of its name: the study stops
    there with one error line, the step's own reason, saying where it stopped."""
    root = copy_trained("refused")
    study = tmp_path / "clash.toml"
    study.write_text('[study]\nname = "clash"\n[[sweep]]\nname = "tiny"\ngame = "cartpoles"\n'
                     'algos = ["maddpg"]\nseeds = 1\nsteps = 999\n')  # fmt: skip
    code, _, err = cli(capsys, "study", "run", str(study), "--no-ray", "--root", str(root))
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert code == 2 and len(errors) == 1, err
    assert "differs in what its runs share" in errors[0]
    assert "study clash, step 1 (sweep); rerun the study once fixed" in errors[0]


@pytest.mark.timeout(60)
def test_checking_a_study_of_a_million_seeds_takes_the_time_of_its_settings(tmp_path, capsys):
    study = tmp_path / "big.toml"
    study.write_text('[study]\nname = "big"\n[[sweep]]\nname = "a"\ngame = "cartpoles"\n'
                     "seeds = 1000000\n")  # fmt: skip
    code, out, err = cli(capsys, "study", "check", str(study))
    assert code == 0, err
    assert "--seeds 1000000" in out


@pytest.mark.ray
def test_a_study_starts_ray_once_for_all_its_steps(tmp_path, capsys, monkeypatch) -> None:
    """Two sweeps and a tournament on Ray: one local Ray session for the whole study (it
    cost 15–25 s a step before), shut down at its end."""
    import ray

    started = []
    init = ray.init
    monkeypatch.setattr(ray, "init", lambda *a, **k: (started.append(1), init(*a, **k))[1])
    tiny = ("set = { hidden = [8, 8], warmup_steps = 50, update_after = 50, batch_size = 16, "
            "buffer_size = 2000, log_every = 100, checkpoint_every = 0 }\n")  # fmt: skip
    study = tmp_path / "two.toml"
    study.write_text(
        '[study]\nname = "two"\n'
        + "".join(f'[[sweep]]\nname = "s{i}"\ngame = "cartpoles"\nalgos = ["maddpg"]\n'
                  f"seeds = 1\nsteps = 120\n{tiny}" for i in (1, 2))
        + '[[tournament]]\nkind = "round-robin"\nsweep = "s1"\ngames = 1\n'
        + '[report]\nformat = "html"\n'
    )  # fmt: skip
    code, _, err = cli(capsys, "study", "run", str(study), "--root", str(tmp_path / "r"))
    assert code == 0, err
    assert len(started) == 1 and not ray.is_initialized()


def test_a_quick_scale_report_says_it_is_a_smoke_test() -> None:
    quick = load_study(STUDIES / "cartpoles.toml", "quick").reports[0]
    paper = load_study(STUDIES / "cartpoles.toml").reports[0]
    assert quick.title.startswith("Smoke test, not a result: ")
    assert not paper.title.startswith("Smoke test")
