"""Env steps per second of one process training a population of K members, against K
single-member learners trained one after another, measured in the same run.

    python benchmarks/population_throughput.py [--ks 1,4,8,16] [--rounds 2] [--device cpu]
    python benchmarks/population_throughput.py --device cuda --hidden 256 --ks 1,8,16,32,64

One thread, one update per env step after the first batch, batch 100, on the cartpoles
at 64×64 and 2×256 hidden units, and on the fencing game at batch 1024 (`--hidden N`
keeps one size, `--no-fencing` skips the fencing rows). K single-member learners trained
in turn take K times as long as one, so the reference of every K is the rate of one
member alone: each row's ratio is (K members' total env steps per second) / (one
member's env steps per second). Every measurement is the best of `--rounds`, the
populations and their reference taken in turn, so that a shared machine's slow spells
hit both alike. The last line reads `K=8 64x64: MADDPG <ratio>x ST-MADDPG <ratio>x`.
"""

from __future__ import annotations

import argparse
import time

import torch

from stackarena.agents.config import default_config
from stackarena.agents.train import Member, train_population
from stackarena.envs import make


def rate(game: str, algo: str, hidden: tuple[int, ...], batch: int, members: int,
         steps: int, device: str) -> float:  # fmt: skip
    """Total env steps per second of `members` members trained together for `steps` env
    steps each, timed from the first update on (the first full batch; no random warm-up)."""
    env_id = make(game).metadata["name"]
    config = default_config(
        env_id,
        algo,
        steps=batch + steps,
        warmup_steps=0,
        update_after=batch,
        batch_size=batch,
        hidden=hidden,
        log_every=batch,
        checkpoint_every=0,
        buffer_size=batch + steps,
        device=device,
    )
    started: list[float] = []

    def first_log(step: int, metrics: dict[str, float]) -> None:
        if step == batch and not started:  # the first batch is in: updates begin
            started.append(time.perf_counter())

    population = [
        Member(config.replace(seed=k), make(game), on_metrics=first_log if k == 0 else None)
        for k in range(members)
    ]
    train_population(population, resume=None)
    return members * steps / (time.perf_counter() - started[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ks", default="1,4,8,16", help="population sizes to measure")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=600, help="env steps with updates (64×64)")
    parser.add_argument("--hidden", type=int, choices=[64, 256], default=None)
    parser.add_argument("--no-fencing", action="store_true")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(1)
    ks = [int(k) for k in args.ks.split(",")]
    cases = [
        ("cartpoles", (h, h), 100, args.steps if h == 64 else max(args.steps // 4, 50))
        for h in ([64, 256] if args.hidden is None else [args.hidden])
    ]
    if not args.no_fencing:
        cases.append(("fencing", (256, 256), 1024, max(args.steps // 30, 10)))
    print(f"device {args.device}, one thread, best of {args.rounds} rounds; ratio: K members "
          "together against K single-member learners in turn")  # fmt: skip
    print(f"{'game':10} {'hidden':>8} {'batch':>5} {'algo':10} {'K':>3} "
          f"{'steps/s':>9} {'1 alone':>9} {'ratio':>7}")  # fmt: skip
    headline: dict[str, float] = {}
    for game, hidden, batch, steps in cases:
        for algo in ("maddpg", "st-maddpg"):
            best = {k: 0.0 for k in [1, *ks]}
            for _ in range(args.rounds):
                for k in best:
                    r = rate(game, algo, hidden, batch, k, steps, args.device)
                    best[k] = max(best[k], r)
            for k in ks:
                ratio = best[k] / best[1]
                size = "x".join(map(str, hidden))
                print(f"{game:10} {size:>8} {batch:>5} {algo:10} {k:>3} "
                      f"{best[k]:>9.0f} {best[1]:>9.0f} {ratio:>6.2f}x", flush=True)  # fmt: skip
                if game == "cartpoles" and hidden == (64, 64) and k == 8:
                    headline[algo] = ratio
    if {"maddpg", "st-maddpg"} <= headline.keys():
        print(f"K=8 64x64: MADDPG {headline['maddpg']:.2f}x ST-MADDPG {headline['st-maddpg']:.2f}x")


if __name__ == "__main__":
    main()
