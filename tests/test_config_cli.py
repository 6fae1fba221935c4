"""`platform config`: every config key of an algorithm on a game, with its value and
where it comes from (the config's default, the game, a study, --set)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from stackarena.platform.cli.main import main

STUDIES = Path(__file__).resolve().parent.parent / "studies"


def rows(capsys, *argv: str) -> dict[str, tuple[object, str]]:
    with pytest.raises(SystemExit) as exit_info:
        main(["config", *argv, "--json"])
    assert exit_info.value.code == 0
    return {r["key"]: (r["value"], r["from"]) for r in json.loads(capsys.readouterr().out)}


def test_each_value_names_its_source(capsys) -> None:
    got = rows(capsys, "cartpoles", "--algo", "st-maddpg", "--set", "lr=3e-4")
    assert got["lr"] == (3e-4, "--set")
    assert got["lam"] == (1.0, "game")  # the paper's λ for cartpoles, in its EnvSpec
    assert got["hidden"] == ([256, 256], "default") and got["solver"] == ("cg", "default")
    study = str(STUDIES / "cartpoles.toml")
    forced = rows(capsys, "cartpoles", "--study", study, "--sweep", "cartpoles-force30")
    assert forced["env_options"] == ({"force_ratio": 0.3}, "study cartpoles-force30")
    assert forced["hidden"] == ([64, 64], "study cartpoles-force30")
    quick = rows(capsys, "cartpoles", "--study", study, "--scale", "quick", "--set", "lr=0.01")
    assert quick["steps"] == (600, "study cartpoles-symmetric-quick")
    assert quick["hidden"] == ([16, 16], "study cartpoles-symmetric-quick")
    assert quick["lr"] == (0.01, "--set")  # --set comes last
    ppo = rows(capsys, "hopper", "--algo", "ppo")
    assert "rollout_steps" in ppo and "cg_iters" not in ppo


@pytest.mark.parametrize(
    "argv, words",
    [
        (["cartpoles", "--algo", "bogus"], "unknown algorithm 'bogus'"),
        (["cartpole"], "unknown env 'cartpole'"),
        (["cartpoles", "--set", "bogus=1"], "unknown key 'bogus'"),
        (["cartpoles", "--set", "lr=-1"], "lr"),
        (["cartpoles", "--sweep", "x"], "--sweep names a sweep of --study"),
        (["hopper", "--study", str(STUDIES / "cartpoles.toml")], "no sweep of HopperAdversary"),
    ],
)
def test_bad_input_is_refused_in_one_line(argv: list[str], words: str, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["config", *argv])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert exit_info.value.code == 2 and len(err) == 1 and words in err[0], err
