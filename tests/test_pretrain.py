"""Pre-training by iterated best response, and sweeps that start from its pair."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import torch

from stackarena.agents.checkpoint import load_checkpoint
from stackarena.agents.config import default_config
from stackarena.agents.maddpg import MADDPG
from stackarena.agents.protocols import GameSpec
from stackarena.agents.train import seed_everything, train
from stackarena.envs import make
from stackarena.platform.core.store import default_url
from stackarena.platform.experiments.pretrain import PretrainRequest, run_pretrain, stage_specs

SMALL = (
    ("warmup_steps", 100),
    ("update_after", 50),
    ("hidden", (16, 16)),
    ("batch_size", 16),
    ("checkpoint_every", 200),
    ("buffer_size", 5000),
)
PLATFORM = [sys.executable, "-c", "from stackarena.platform.cli.main import main; main()"]


def actors(path: Path) -> list[dict[str, torch.Tensor]]:
    return load_checkpoint(path)["learner"]["actors"]


def same(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


def one_round(root: Path) -> PretrainRequest:
    """One round of two 200-step stages on cartpoles, into `root`."""
    return PretrainRequest(
        "CompetitiveCartpoles-v0",
        "pre",
        root,
        default_url(root),
        rounds=1,
        steps=200,
        overrides=SMALL,
    )


def test_each_stage_changes_only_the_player_it_trains(tmp_path: Path) -> None:
    request = one_round(tmp_path)
    path, _ = run_pretrain(request)
    specs = stage_specs(request)
    stage0 = actors(tmp_path / specs[1].config.init)
    # stage 0 trained player 0 only: player 1 is still its seeded initialization
    seed_everything(specs[0].config.seed)
    fresh = MADDPG([specs[0].config], GameSpec.from_env(make("cartpoles"))).member_actors(0)
    assert same(stage0[1], fresh[1])
    assert not same(stage0[0], fresh[0])
    final = actors(tmp_path / path)
    assert same(final[0], stage0[0]) and not same(final[1], stage0[1])
    again, _ = run_pretrain(request)  # resumable: a finished one trains nothing more
    assert again == path


def test_a_run_with_init_starts_from_the_stored_pair(tmp_path: Path) -> None:
    request = one_round(tmp_path)
    path, sha = run_pretrain(request)
    config = default_config(
        "CompetitiveCartpoles-v0",
        "st-maddpg",
        steps=50,
        update_after=1000,
        hidden=(16, 16),
        init=path,
        init_sha256=sha,
        warmup_steps=0,
    )
    result = train(config, make("cartpoles"), run_dir=tmp_path / "run", init_root=tmp_path)
    start = actors(result.last_checkpoint)  # no update in 50 steps: still the pair
    pair = actors(tmp_path / path)
    assert same(start[0], pair[0]) and same(start[1], pair[1])


def test_sweep_init_through_the_cli(tmp_path: Path) -> None:
    root = tmp_path / "arena"
    sets = [
        x
        for k, v in SMALL
        for x in ("--set", f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}")
    ]
    done = subprocess.run(
        [
            *PLATFORM,
            "pretrain",
            "cartpoles",
            "--rounds",
            "1",
            "--steps",
            "200",
            *sets,
            "--root",
            str(root),
        ],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert "--init pretrain-cartpoles" in done.stdout
    dry = subprocess.run(
        [
            *PLATFORM,
            "sweep",
            "cartpoles",
            "--init",
            "pretrain-cartpoles",
            "--dry-run",
            "--root",
            str(root),
        ],
        capture_output=True,
        text=True,
    )
    assert (
        dry.returncode == 0
        and "9 runs" in dry.stdout
        and "from runs/pretrain-cartpoles/" in dry.stdout
    )
    bad = subprocess.run(
        [*PLATFORM, "sweep", "cartpoles", "--init", "ghost", "--root", str(root)],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "no pre-training named 'ghost'" in bad.stderr
