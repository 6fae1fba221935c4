"""Env steps per second through each game's public API, beside Gymnasium references.

    python benchmarks/env_throughput.py [--steps 20000]

CompetitiveCartpoles-v0 through the ParallelEnv API against Gymnasium's
InvertedPendulum-v5 (one MuJoCo cartpole; goal ≥ 2.0: two players at twice Gymnasium's
rate), and HopperAdversary-v0 against Gymnasium's Hopper-v5 (goal ≥ 0.8), random
actions, one thread, each pair measured in the same run. Fencing-v0 is timed beside
raw `mujoco.mj_step` on its own model: the API's share of the step time (goal ≤ 30%).
Ratios are printed last.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np

from stackarena.envs import make


def parallel_env_rate(name: str, steps: int, seed: int = 0) -> float:
    env = make(name)
    rng = np.random.default_rng(seed)
    spaces = {a: env.action_space(a) for a in env.possible_agents}
    actions_table = {
        a: rng.uniform(s.low, s.high, (steps, *s.shape)).astype(np.float32)
        for a, s in spaces.items()
    }
    env.reset(seed=seed)
    start = time.perf_counter()
    for t in range(steps):
        if not env.agents:
            env.reset()
        env.step({a: actions_table[a][t] for a in env.possible_agents})
    return steps / (time.perf_counter() - start)


def gymnasium_rate(env_id: str, steps: int, seed: int = 0) -> float:
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    space = env.action_space
    actions = rng.uniform(space.low, space.high, (steps, *space.shape)).astype(np.float32)
    env.reset(seed=seed)
    start = time.perf_counter()
    for t in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[t])
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def raw_mujoco_rate(name: str, steps: int, seed: int = 0) -> float:
    """The game's own physics alone: random controls, `frame_skip` mj_steps per step."""
    import mujoco

    env = make(name)
    env.reset(seed=seed)
    model, data = env.model, env.data
    rng = np.random.default_rng(seed)
    low, high = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    controls = rng.uniform(low, high, (steps, model.nu))
    start = time.perf_counter()
    for t in range(steps):
        data.ctrl[:] = controls[t]
        mujoco.mj_step(model, data, nstep=env.frame_skip)
    return steps / (time.perf_counter() - start)


def best_of(fn, repeats: int, *args) -> float:
    return max(fn(*args) for _ in range(repeats))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    pairs = [
        ("CompetitiveCartpoles-v0", "InvertedPendulum-v5"),
        ("HopperAdversary-v0", "Hopper-v5"),
    ]
    ratios = []
    for ours_id, ref_id in pairs:
        ours = best_of(parallel_env_rate, args.repeats, ours_id, args.steps)
        ref = best_of(gymnasium_rate, args.repeats, ref_id, args.steps)
        print(f"{ours_id + ' (ParallelEnv):':38s} {ours:10.0f} steps/s")
        print(f"{ref_id + ' (Gymnasium):':38s} {ref:10.0f} steps/s")
        ratios.append(f"{ours_id}/{ref_id}: {ours / ref:.2f}")
    # Interleaved rounds, best of each: a shared machine's noise hits both alike.
    fencing, raw = 0.0, 0.0
    for _ in range(args.repeats + 2):
        fencing = max(fencing, parallel_env_rate("Fencing-v0", args.steps // 4))
        raw = max(raw, raw_mujoco_rate("Fencing-v0", args.steps // 4))
    print(f"{'Fencing-v0 (ParallelEnv):':38s} {fencing:10.0f} steps/s")
    print(f"{'Fencing-v0 (raw mj_step):':38s} {raw:10.0f} steps/s")
    overhead = 1.0 - fencing / raw
    print("ratios " + "  ".join(ratios) + f"  Fencing-v0 API share of step time: {overhead:.0%}")


if __name__ == "__main__":
    main()
