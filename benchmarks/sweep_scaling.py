"""Sweep speed-up from one to two Ray workers, and a sweep's fixed overhead.

    python benchmarks/sweep_scaling.py [--steps 12000]

A 4-run cartpoles sweep (MADDPG, 2×64 networks) through the real CLI, first with
`--workers 1`, then with `--workers 2`, each into a fresh root. The fixed overhead is
the wall time of the same sweep with 1-step runs (process and Ray start, store set-up,
the workers' imports). Runs of 12000 steps take about 25 s each, so that the wall-time
speed-up measures the workers rather than that overhead, which is printed on its own;
the speed-up net of it is printed too. The speed-up is printed last (goal ≥ 1.7× on
2 cores; overhead goal ≤ 10 s).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PLATFORM = [sys.executable, "-c", "from stackarena.platform.cli.main import main; main()"]


def sweep_seconds(root: Path, workers: int, steps: int) -> float:
    args = [
        *PLATFORM,
        "sweep",
        "cartpoles",
        "--algo",
        "maddpg",
        "--seeds",
        "4",
        "--steps",
        str(steps),
        "--set",
        "hidden=64,64",
        "--set",
        f"warmup_steps={steps // 4}",
        "--set",
        "update_after=100",
        "--set",
        f"checkpoint_every={steps}",
        "--workers",
        str(workers),
        "--root",
        str(root),
    ]
    start = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=12_000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        overhead = sweep_seconds(Path(tmp) / "overhead", 1, 1)
        one = sweep_seconds(Path(tmp) / "one", 1, args.steps)
        two = sweep_seconds(Path(tmp) / "two", 2, args.steps)
    print(f"fixed overhead (Ray start, store, 4 one-step runs): {overhead:6.1f} s")
    print(f"4 runs, --workers 1: {one:6.1f} s")
    print(f"4 runs, --workers 2: {two:6.1f} s")
    net = (one - overhead) / (two - overhead)
    print(f"speed-up net of the fixed overhead: {net:.2f}")
    print(f"speed-up workers 2/1: {one / two:.2f}")


if __name__ == "__main__":
    main()
