"""Shared fixtures: a small finished sweep to play tournaments and reports on."""

from __future__ import annotations

import contextlib
import os
import signal
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering, whichever test imports first

import shutil
from pathlib import Path

import pytest

from stackarena.platform.core.store import default_url
from stackarena.platform.experiments.grid import Grid
from stackarena.platform.experiments.sweep import SweepRequest, run_sweep


def tiny_runs(**changes: object) -> dict[str, object]:
    """Config overrides of the tests' sweeps: 16-unit networks, a few hundred steps."""
    base = {
        "warmup_steps": 100,
        "update_after": 50,
        "hidden": (16, 16),
        "batch_size": 16,
        "log_every": 100,
        "buffer_size": 5000,
    }
    return base | changes


# The longest tests, started first so that no worker of `pytest -n` is left with one
# of them at the end while the others idle.
LONGEST = ("test_every_documented_command_line_runs", "test_a_quick_study_runs_resumes")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Tests that start or join Ray run one after another on one worker under
    `pytest -n` (`--dist loadgroup`): a `ray start` head of one test is what a local
    `ray.init()` of another would join, and each kills its own cluster's processes.
    The longest tests and the Ray group go first."""
    for item in items:
        if item.get_closest_marker("ray") is not None:
            item.add_marker(pytest.mark.xdist_group("ray"))

    def order(item: pytest.Item) -> int:
        if item.name.startswith(LONGEST):
            return 0
        return 1 if item.get_closest_marker("ray") is not None else 2

    items.sort(key=order)


@pytest.fixture(scope="session")
def trained(tmp_path_factory) -> Path:
    """A finished sweep: MADDPG and ST-MADDPG (leader 0), 2 seeds each, tiny runs."""
    root = tmp_path_factory.mktemp("arena")
    grid = Grid(
        "CompetitiveCartpoles-v0",
        ("maddpg", "st-maddpg"),
        (0,),
        (1.0,),
        2,
        300,
        tiny_runs(checkpoint_every=300),
        {},
    )
    outcome = run_sweep(SweepRequest(grid, "tiny", root, default_url(root)), use_ray=False)
    assert outcome.done == 4
    return root


@pytest.fixture
def copy_trained(trained: Path, tmp_path: Path):
    """Make private copies of the trained run root (store and checkpoints) by name."""

    def copy(name: str) -> Path:
        return Path(shutil.copytree(trained, tmp_path / name))

    return copy


# A tiny sweep through the CLI (2 runs × 600 steps, checkpoints at 200/400/600; the
# averaged metrics of log_every=150 span checkpoints), shared by the fault and cluster tests.
TINY_SET = [
    "--set=hidden=16,16",
    "--set=warmup_steps=100",
    "--set=update_after=50",
    "--set=batch_size=16",
    "--set=buffer_size=5000",
    "--set=log_every=150",
    "--set=checkpoint_every=200",
]
TINY_SWEEP = ["sweep", "cartpoles", "--name", "k", "--lambda", "1", "--leader", "0",
              "--seeds", "1", "--steps", "600", "--checkpoint-minutes", "0", *TINY_SET]  # fmt: skip


def end_processes_of(*marks: str) -> None:
    """End the processes whose command line names one of `marks` (this test's cluster:
    its session folder or its port), not `ray stop`, which ends every Ray here."""

    def ours() -> list[int]:
        pids = []
        for proc in Path("/proc").glob("[0-9]*"):
            try:
                line = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if int(proc.name) != os.getpid() and any(m in line for m in marks):
                pids.append(int(proc.name))
        return pids

    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in ours():
            with contextlib.suppress(OSError):
                os.kill(pid, sig)
        deadline = time.monotonic() + 15
        while ours() and time.monotonic() < deadline:
            time.sleep(0.5)
