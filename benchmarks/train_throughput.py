"""Training env steps per second: MADDPG and ST-MADDPG on cartpoles beside SB3's DDPG.

    pip install -e '.[bench]'
    python benchmarks/train_throughput.py [--steps 1500] [--rounds 3] [--device cpu]

One update per env step after warm-up, batch 100, 2×256 networks, one thread. The
reference, Stable-Baselines3's DDPG on Gymnasium's InvertedPendulum-v5 with the same
settings, is measured in the same run: the three trainings run in turn, `--rounds`
times, and each rate is the best of its rounds, so that a shared machine's slow spells
hit all three alike. Ratios are printed last (goals: MADDPG ≥ 1.0, ST-MADDPG ≥ 0.6).
"""

from __future__ import annotations

import argparse
import time

import torch

from stackarena.agents.config import default_config
from stackarena.agents.train import train
from stackarena.envs import make


def ours(algo: str, steps: int, warmup: int, device: str) -> float:
    cfg = default_config(
        "CompetitiveCartpoles-v0",
        algo,
        steps=warmup + steps,
        warmup_steps=warmup,
        update_after=warmup,
        batch_size=100,
        hidden=(256, 256),
        log_every=steps,
        checkpoint_every=0,
        device=device,
        buffer_size=100_000,
    )
    rates: list[float] = []

    def on_metrics(step: int, metrics: dict[str, float]) -> None:
        if step == warmup:
            rates.append(time.perf_counter())

    start = time.perf_counter()
    cfg = cfg.replace(log_every=warmup)
    train(cfg, make("cartpoles"), on_metrics=on_metrics)
    end = time.perf_counter()
    t0 = rates[0] if rates else start
    return steps / (end - t0)


def sb3_ddpg(steps: int, warmup: int, device: str) -> float:
    import gymnasium as gym
    from stable_baselines3 import DDPG

    env = gym.make("InvertedPendulum-v5")
    model = DDPG(
        "MlpPolicy",
        env,
        learning_starts=warmup,
        batch_size=100,
        train_freq=1,
        gradient_steps=1,
        policy_kwargs={"net_arch": [256, 256]},
        device=device,
        seed=0,
    )
    model.learn(warmup)
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(1)
    ref = maddpg = st = 0.0
    for _ in range(args.rounds):
        ref = max(ref, sb3_ddpg(args.steps, args.warmup, args.device))
        maddpg = max(maddpg, ours("maddpg", args.steps, args.warmup, args.device))
        st = max(st, ours("st-maddpg", args.steps, args.warmup, args.device))
    print(f"SB3 DDPG, InvertedPendulum-v5:   {ref:8.1f} steps/s")
    print(f"MADDPG, CompetitiveCartpoles-v0: {maddpg:8.1f} steps/s")
    print(f"ST-MADDPG (5 CG iterations):     {st:8.1f} steps/s")
    print(f"ratio MADDPG/SB3-DDPG: {maddpg / ref:.2f}  ratio ST-MADDPG/SB3-DDPG: {st / ref:.2f}")


if __name__ == "__main__":
    main()
