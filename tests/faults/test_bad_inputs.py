"""The bad-input table: each command line exits 2 with exactly one line on stderr and
changes nothing (the files under the root and every table's row count).

They run through `platform`'s entry point, `main(argv)`, in this process (the console
script calls the same function), on a copy of a store that holds a finished sweep
`tiny` (cartpoles) and one round-robin tournament.
"""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
from pathlib import Path

import pytest

from stackarena.platform.cli.main import main
from stackarena.platform.core.store import default_url
from stackarena.tournaments.run import TournamentRequest, run_tournament

S = ["sweep", "cartpoles", "--dry-run"]  # a sweep that would only print, if accepted
W = ["sweep", "cartpoles"]  # one that would train, if accepted

CASES: list[list[str]] = [
    ["sweep", "cartpole"],
    [*S, "--lambda", "50,,x"],
    [*S, "--lambda", "50,x"],
    [*S, "--lambda", "-1"],
    [*S, "--lambda", "inf"],
    [*S, "--lambda", "１０"],
    [*S, "--lambda", ""],
    [*S, "--lambda", "1,1"],
    [*S, "--leader", "2"],
    [*S, "--leader", "0.5"],
    [*S, "--leader", ""],
    [*S, "--seeds", "0"],
    [*S, "--seeds", "abc"],
    [*S, "--steps", "0"],
    [*S, "--workers", "0"],
    [*S, "--algo", "bogus"],
    [*S, "--algo", ""],
    [*S, "--set", "bogus=1"],
    [*S, "--set", "batch_size=x"],
    [*S, "--set", "batch_size="],
    [*S, "--set", "activation=bogus"],
    [*S, "--set", "critic_activation=bogus"],
    [*S, "--set", "init=/etc/passwd"],
    [*S, "--set", "tau=0"],
    [*S, "--set", "gamma=2"],
    [*S, "--set", "hidden=0"],
    [*S, "--set", "hidden=a,b"],
    [*S, "--set", "lr=nan"],
    [*S, "--set", "noequals"],
    [*S, "--set", "steps=5"],
    [*S, "--algo", "ppo", "--set", "batch_size=7"],
    [*S, "--algo", "ppo", "--init", "pretrain-cartpoles"],
    [*S, "--env-option", "force_ratio=0"],
    [*S, "--env-option", "bogus=1"],
    [*S, "--env-option", "noequals"],
    [*S, "--device", "tpu"],
    [*S, "--device", "cuda"],
    [*S, "--name", "../../x"],
    [*S, "--name", ""],
    [*S, "--name", "x" * 10_000],
    [*S, "--name", "a/b"],
    [*S, "--bogus-flag"],
    ["sweep"],
    [*W, "--db", "nosuchdriver://x"],
    [*W, "--db", "postgresql://u:p@127.0.0.1:1/x"],
    [*W, "--db", "sqlite:////nonexistent/dir/x.db"],
    [*W, "--address", "127.0.0.1:1"],
    [*W, "--address", "notaport"],
    [*W, "--checkpoint-minutes", "-1"],
    [*W, "--init", "nosuch"],
    [*W, "--name", "tiny", "--seeds", "5"],
    ["pretrain", "cartpole"],
    ["pretrain", "fencing", "--rounds", "0"],
    ["pretrain", "fencing", "--steps", "0"],
    ["pretrain", "fencing", "--name", "../x"],
    ["pretrain", "fencing", "--set", "bogus=1"],
    ["tournament", "round-robin", "nosuch"],
    ["tournament", "round-robin", "tiny", "--games", "0"],
    ["tournament", "round-robin", "tiny", "--setting", "nosuch"],
    ["tournament", "round-robin", "tiny", "--trajectories", "lots"],
    ["tournament", "round-robin", "tiny", "--workers", "0"],
    ["tournament", "round-robin", "tiny", "--address", "127.0.0.1:1"],
    ["tournament", "heuristic", "tiny", "--opponent", "nosuch"],
    ["tournament", "cross-setting", "tiny", "--setting", "maddpg"],
    ["tournament", "heuristic", "tiny", "--opponent", "balancer", "--role", "2"],
    ["tournament", "heuristic", "tiny"],
    ["tournament", "disturbance", "tiny", "--forces", "1"],
    ["tournament", "disturbance", "tiny", "--forces", ""],
    ["tournament", "disturbance", "tiny", "--forces", "1,x"],
    ["tournament", "bogus", "tiny"],
    ["runs", "nosuch"],
    ["runs", "tiny", "--export", "runs.xlsx"],
    ["report", "nosuch"],
    ["report", "tiny", "--format", "docx"],
    ["report", "tiny", "--unit", "team"],
    ["report", "../x"],
    ["report", "tiny", "--tournament", "99"],
    ["report", "tiny", "tiny"],
    ["games", "99"],
    ["games", "1", "--limit", "-1"],
    ["replay", "999", "--out", "x.png"],
    ["replay", "1", "--out", "x.avi"],
    ["replay", "1", "--out", "x.png", "--fps", "0"],
    ["demo", "cartpole"],
    ["demo", "cartpoles", "--env-option", "bogus=1"],
    ["demo", "cartpoles", "--games", "0"],
    [*S, "--set", "solver=bogus"],
    [*S, "--set", "critic_loss=l1"],
    [*S, "--set", "target_clip=maybe"],
    [*S, "--set", "critic_grad_clip=-1"],
    [*S, "--set", "residual_every=-1"],
    [*S, "--axis", "solver=cg,cg"],
    [*S, "--axis", "solver=cg,bogus"],
    ["probe", "nosuch", "--run", "1"],
    ["probe", "tiny", "--run", "999"],
    ["probe", "tiny", "--run", "3", "--step", "7"],
    ["probe", "tiny", "--run", "3", "--batches", "0"],
    ["probe", "tiny", "--run", "3", "--leader", "2"],
    ["probe", "../x", "--run", "3"],
    ["probe", "tiny"],
    # game options: the game's own check, in one line that names the option
    [*S, "--env-option", "force_ratio=abc"],
    [*S, "--env-option", "force_ratio=-1"],
    [*S, "--env-option", "force_ratio=inf"],
    [*S, "--env-option", "spring_stiffness=-0.5"],
    ["demo", "cartpoles", "--env-option", "force_ratio=abc"],
    ["demo", "hopper", "--env-option", "max_force=-1"],
    ["demo", "hopper", "--env-option", "reset_noise=x"],
    ["demo", "fencing", "--env-option", "camp_limit=x"],
    ["demo", "fencing", "--env-option", "target_radius=0"],
    # axes: duplicate keys and values, game options checked as --env-option is
    [*S, "--axis", "env.force_ratio=-1,1"],
    [*S, "--axis", "env.nosuch=1,2"],
    [*S, "--axis", "lr=0.001", "--axis", "lr=0.0001"],
    [*S, "--axis", "lr="],
    [*S, "--axis", "noequals"],
    [*S, "--axis", "bogus=1,2"],
    [*S, "--axis", "batch_size=x,8"],
    # counts and numbers
    [*S, "--pack", "0"],
    [*S, "--pack", "x"],
    [*S, "--steps", "-5"],
    [*S, "--seeds", "1e3"],
    [*S, "--lambda", "nan"],
    [*S, "--set", "batch_size=0"],
    [*S, "--set", "buffer_size=-1"],
    [*S, "--set", "warmup_steps=-1"],
    [*S, "--set", "cg_iters=-1"],
    [*S, "--set", "lr=-0.1"],
    [*S, "--set", "hidden=16,-16"],
    # the store and the root
    ["runs", "tiny", "--db", "nosuchdialect://x/y"],
    ["report", "tiny", "--db", "nosuchdialect://x/y"],
    ["tournament", "list", "--db", "nosuchdialect://x/y"],
    ["runs", "tiny", "--db", "sqlite:////nonexistent/dir/x.db"],
    ["runs", "tiny", "--export", "/nonexistent/dir/runs.csv"],
    # tournaments, best responses, ratings, games
    ["tournament", "ladder", "nosuch"],
    ["tournament", "ladder", "tiny", "--every", "-1"],
    ["tournament", "ladder", "tiny", "--games", "0"],
    ["tournament", "round-robin", "tiny", "--games", "x"],
    ["tournament", "disturbance", "tiny", "--forces", "0,1", "--trials", "0"],
    ["tournament", "disturbance", "tiny", "--forces", "-1"],
    ["tournament", "heuristic", "tiny", "--opponent", "balancer", "--role", "x"],
    ["exploit", "nosuch", "--role", "0"],
    ["exploit", "tiny", "--role", "2"],
    ["exploit", "tiny", "--role", "0", "--steps", "0"],
    ["exploit", "tiny", "--role", "0", "--games", "0"],
    ["exploit", "tiny", "--role", "0", "--set", "bogus=1"],
    ["exploit", "tiny", "--role", "0", "--workers", "0"],
    ["ratings", "nosuch"],
    ["ratings", "tiny", "--resamples", "-1"],
    ["games", "1", "--limit", "x"],
    ["games", "abc"],
    ["replay", "abc", "--out", "x.png"],
    ["replay", "1"],
    ["tournament", "round-robin", "../../evil"],
    ["tournament", "heuristic", "a/b", "--opponent", "zero"],
    # outputs checked before any work
    ["report", "tiny", "--out", "/etc/hostname"],
    ["report", "tiny", "--out", "missing/deeper/reports"],
    ["probe", "tiny", "--run", "3", "--out", "/etc/hostname"],
    ["replay", "1", "--out", "missing/dir/g.png"],
    ["replay", "1", "--out", "/etc"],
    ["study", "run", "studies/cartpoles.toml", "--workers", "0"],
    ["study", "run", "studies/cartpoles.toml", "--workers", "-3"],
]


@pytest.fixture(scope="module")
def store(trained: Path, tmp_path_factory) -> Path:
    root = Path(shutil.copytree(trained, tmp_path_factory.mktemp("bad") / "arena"))
    request = TournamentRequest.of("tiny", "round-robin", root, default_url(root), games=2)
    run_tournament(request, use_ray=False)
    return root


def snapshot(root: Path) -> tuple[str, dict[str, int]]:
    """Every file but the database (its bytes move when SQLite checkpoints its WAL),
    and every table's row count."""
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        if path.name.startswith("arena.db"):
            continue
        digest.update(str(path.relative_to(root)).encode() + path.read_bytes())
    with sqlite3.connect(root / "arena.db") as c:
        tables = [t for (t,) in c.execute("select name from sqlite_master where type='table'")]
        counts = {t: c.execute(f"select count(*) from {t}").fetchone()[0] for t in tables}
    return digest.hexdigest(), counts


def test_the_table_is_large() -> None:
    assert len(CASES) >= 150


# Refusals whose message once named something else (a ufunc, another option).
MESSAGES = [
    ([*S, "--env-option", "force_ratio=abc"], "force_ratio must be a finite number > 0, got 'abc'"),
    (["demo", "fencing", "--env-option", "camp_limit=x"], "camp_limit must be a finite number"),
    (["tournament", "disturbance", "tiny", "--forces", "0,1", "--trials", "0"], "--trials"),
]


@pytest.mark.parametrize("argv, words", MESSAGES, ids=lambda a: " ".join(a)[:60])
def test_a_refusal_names_what_is_wrong(argv: list[str], words: str, store: Path, capsys) -> None:
    with pytest.raises(SystemExit):
        main([*argv, "--root", str(store)] if argv[0] != "demo" else argv)
    err = capsys.readouterr().err
    assert words in err, err


@pytest.mark.parametrize("argv", CASES, ids=lambda a: " ".join(a)[:60])
def test_bad_input_is_refused_in_one_line_and_changes_nothing(
    argv: list[str], store: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    monkeypatch.chdir(tmp_path)  # relative outputs (runs.xlsx, x.png) would land here
    before = snapshot(store)
    uses_root = argv[0] != "demo"
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--root", str(store)] if uses_root else argv)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert exit_info.value.code == 2, err
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert snapshot(store) == before
    assert list(tmp_path.iterdir()) == []


STUDY_FILES = {
    "binary": b"\xff\xfe\x00\x01 not text",
    "lambdas": b'[study]\nname = "s"\n[[sweep]]\nname = "a"\ngame = "cartpoles"\nlambdas = ["x"]\n',
    "duplicate": b'[study]\nname = "s"\n[[sweep]]\nname = "a"\ngame = "cartpoles"\n'
    b'[[sweep]]\nname = "a"\ngame = "cartpoles"\n',
    "infinite": b'[study]\nname = "s"\n[[sweep]]\nname = "a"\ngame = "cartpoles"\n'
    b"lambdas = [inf]\n",
    "games0": b'[study]\nname = "s"\n[[sweep]]\nname = "a"\ngame = "cartpoles"\n'
    b'[[tournament]]\nkind = "round-robin"\nsweep = "a"\ngames = 0\n',
    "docx": b'[study]\nname = "s"\n[[sweep]]\nname = "a"\ngame = "cartpoles"\n'
    b'[report]\nformat = "docx"\n',
    "game-option": b'[study]\nname = "s"\n[[sweep]]\nname = "a"\ngame = "cartpoles"\n'
    b"env = { force_ratio = -1 }\n",
    "unknown-option": b'[study]\nname = "s"\n[[sweep]]\nname = "a"\ngame = "cartpoles"\n'
    b"env = { nosuch = 1 }\n",
    "axis-option": b'[study]\nname = "s"\n[[sweep]]\nname = "a"\ngame = "cartpoles"\n'
    b"env = { force_ratio = [1, -1] }\n",
}


@pytest.mark.parametrize("case", sorted(STUDY_FILES))
@pytest.mark.parametrize("command", ["run", "check", "status"])
def test_a_bad_study_file_is_refused_in_one_line(
    case: str, command: str, store: Path, tmp_path_factory, capsys
) -> None:
    path = tmp_path_factory.mktemp("studies") / f"{case}.toml"
    path.write_bytes(STUDY_FILES[case])
    before = snapshot(store)
    argv = ["study", command, str(path)] + (["--root", str(store)] if command != "check" else [])
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert exit_info.value.code == 2 and len(err) == 1 and err[0].startswith("error: "), err
    assert snapshot(store) == before


def test_readers_never_create_a_store(tmp_path: Path, capsys) -> None:
    fresh = tmp_path / "fresh.db"
    for argv in (["report", "tiny"], ["runs"], ["tournament", "list"], ["games", "1"]):
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, "--db", f"sqlite:///{fresh}", "--root", str(tmp_path / "r")])
        assert exit_info.value.code == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and "no StackArena store" in err[0], err
    assert not fresh.exists()  # not even the empty file a SQLite connection leaves
