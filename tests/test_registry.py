"""A new algorithm is its config class and one registry entry: the grid, `--set`,
`platform config`, the sweep, the stored runs, tournaments, reports and study files take
it with nothing else changed."""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass

import pytest

from stackarena.agents.config import (
    ALGORITHM_SPECS,
    AlgorithmSpec,
    MADDPGConfig,
    algorithms,
    config_fields,
    config_from_dict,
)
from stackarena.platform.core.errors import ConfigError
from stackarena.platform.experiments.grid import parse_overrides


@dataclass(frozen=True)
class SlowLeaderConfig(MADDPGConfig):
    """ST-MADDPG whose leader would update every `leader_every` steps (the learner here is
    MADDPG's own: what is tested is the plumbing, not an algorithm)."""

    algo: str = "st-slow"
    leader_every: int = 2


SLOW = AlgorithmSpec(
    name="st-slow", config=SlowLeaderConfig, stackelberg=True, axes=("leader", "lam"),
    baseline="maddpg", starts_from_pair=True,
)  # fmt: skip


@pytest.fixture
def registered(monkeypatch):
    monkeypatch.setitem(ALGORITHM_SPECS, "st-slow", SLOW)


def test_the_registry_is_read_when_asked(registered) -> None:
    assert "st-slow" in algorithms() and "leader_every" in config_fields()
    config = SlowLeaderConfig(leader=1, leader_every=3)
    assert config.stackelberg and config_from_dict(config.to_dict()) == config
    assert parse_overrides(["leader_every=4"], ("maddpg", "st-slow")) == {"leader_every": 4}
    with pytest.raises(ConfigError, match="does not apply to maddpg"):
        parse_overrides(["leader_every=4"], ("maddpg",))
    with pytest.raises(ValueError, match="st-slow needs leader 0 or 1"):
        SlowLeaderConfig()


def test_a_registered_algorithm_sweeps_from_the_cli(registered, tmp_path, capsys) -> None:
    from stackarena.platform.cli.main import main

    def cli(*argv: str) -> str:
        with pytest.raises(SystemExit) as done:
            main(list(argv))
        printed = capsys.readouterr()
        assert done.value.code == 0, printed.err
        return printed.out

    shown = cli("config", "cartpoles", "--algo", "st-slow", "--set", "leader_every=3")
    assert any(line.split()[:3] == ["leader_every", "3", "--set"] for line in shown.splitlines())
    root = tmp_path / "arena"
    cli(
        "sweep", "cartpoles", "--algo", "maddpg,st-slow", "--leader", "0", "--seeds", "1",
        "--steps", "200", "--set", "leader_every=3", "--set", "hidden=8,8",
        "--set", "warmup_steps=100", "--set", "update_after=50", "--set", "batch_size=16",
        "--name", "slow", "--no-ray", "--root", str(root),
    )  # fmt: skip
    with sqlite3.connect(root / "arena.db") as c:
        rows = c.execute("select setting, status, config from runs order by setting").fetchall()
    assert [(s, status) for s, status, _ in rows] == [
        ("maddpg", "done"), ("st-slow-leader0-lam1", "done"),
    ]  # fmt: skip
    stored = json.loads(rows[1][2])
    assert stored["algo"] == "st-slow" and stored["leader_every"] == 3
    # its agents play a tournament, enter a report, and a study file trains it
    played = cli("tournament", "round-robin", "slow", "--games", "1", "--no-ray",
                 "--root", str(root))  # fmt: skip
    assert "2 games played" in played
    cli("report", "slow", "--format", "html", "--root", str(root), "--out", str(tmp_path))
    report = (tmp_path / "report-slow.html").read_text()
    assert "st-slow-leader0-lam1" in report and "Tournament 1: round-robin" in report
    study = tmp_path / "slow.toml"
    study.write_text(
        '[study]\nname = "slow-study"\ntitle = "A registered algorithm in a study"\n\n'
        '[[sweep]]\nname = "slow-study"\ngame = "cartpoles"\nalgos = ["st-slow"]\n'
        "leaders = [1]\nseeds = 1\nsteps = 200\nset = { leader_every = 5, hidden = [8, 8], "
        "warmup_steps = 100, update_after = 50, batch_size = 16 }\n\n"
        '[[tournament]]\nkind = "round-robin"\nsweep = "slow-study"\ngames = 1\n\n'
        '[report]\nformat = "html"\n'
    )
    cli("study", "run", str(study), "--no-ray", "--root", str(root))
    with sqlite3.connect(root / "arena.db") as c:
        (config,) = c.execute(
            "select r.config from runs r join sweeps s on s.id = r.sweep_id "
            "where s.name = 'slow-study'"
        ).fetchone()
        games = c.execute("select count(*) from games").fetchone()[0]
    assert json.loads(config)["leader_every"] == 5 and json.loads(config)["leader"] == 1
    assert games == 3  # the first round-robin's 2, the study's 1


def test_a_bad_value_is_a_config_error_that_names_its_field() -> None:
    """Validation lives with the config: its check and the CLI's parse raise one kind of
    error (a ValueError, one line at the top), carrying the field it concerns."""
    from stackarena.agents.config import MADDPGConfig, PPOConfig
    from stackarena.platform.core.errors import ConfigError
    from stackarena.platform.experiments.grid import parse_axes

    for make, field in [
        (lambda: MADDPGConfig(lr=-1.0), "lr"),
        (lambda: MADDPGConfig(critic_loss="l1"), "critic_loss"),
        (lambda: PPOConfig(clip=float("nan")), "clip"),
        (lambda: MADDPGConfig(algo="maddpg", leader=0), "leader"),
        (lambda: parse_overrides(["critic_loss=l1"]), "critic_loss"),
        (lambda: parse_overrides(["lr=abc"]), "lr"),
        (lambda: parse_axes(["batch_size=8,8"]), "batch_size"),
    ]:
        with pytest.raises(ConfigError) as error:
            make()
        assert error.value.field == field, (field, str(error.value))
        assert "\n" not in str(error.value) and field in str(error.value)
