"""The training loop of the two-player learners: `train(config, env, ...)`.

Checkpoint policy: every `checkpoint_every` env steps and at the end, two files go to
`run_dir`, each written atomically:

- `actors-<step>.pt`: both actors with their architecture (small; kept; what
  tournaments load);
- `state-<step>.pt`: everything to continue identically: networks, optimizers, the
  replay buffer's filled part, step counters, the generators of exploration, replay
  sampling, torch and the env, and the env's mid-game state. The last two are kept.

`train(..., resume="latest")` continues from the newest state file, `resume=STEP` from
that step's, so an interrupted run continues with the same numbers as an uninterrupted
one; `resume=None` starts afresh.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stackarena.agents.checkpoint import load_checkpoint, save_checkpoint
from stackarena.agents.config import MADDPGConfig
from stackarena.agents.maddpg import MADDPG, GameSpec
from stackarena.agents.replay import ReplayBuffer

MetricsCallback = Callable[[int, dict[str, float]], None]
# Called after each checkpoint; may return the oldest step whose state must be kept
# (e.g. the last one a store has recorded); None keeps the last KEEP_STATES states.
CheckpointCallback = Callable[[int, Path, str], "int | None"]
KEEP_STATES = 2


def state_files(run_dir: Path) -> list[Path]:
    """The run's resumable states, oldest first."""
    return sorted(run_dir.glob("state-*.pt"))


@dataclass(frozen=True)
class TrainResult:
    steps: int
    episodes: int
    seconds: float
    last_checkpoint: Path | None
    final_metrics: dict[str, float]


def seed_everything(seed: int) -> tuple[np.random.Generator, np.random.Generator, int]:
    """Seed torch; return the exploration and replay generators and the env's seed."""
    torch.manual_seed(seed)
    explore, replay, env_seq = np.random.SeedSequence(seed).spawn(3)
    env_seed = int(env_seq.generate_state(1)[0])
    return np.random.default_rng(explore), np.random.default_rng(replay), env_seed


def actor_arch(config: MADDPGConfig, spec: GameSpec) -> list[dict[str, Any]]:
    return [
        {"obs_dim": spec.obs_dims[i], "act_dim": spec.act_dims[i], "hidden": list(config.hidden),
         "act_limit": spec.act_limits[i], "activation": config.activation}
        for i in range(2)
    ]  # fmt: skip


def train(
    config: MADDPGConfig,
    env: Any,
    *,
    run_dir: str | Path | None = None,
    on_metrics: MetricsCallback | None = None,
    on_checkpoint: CheckpointCallback | None = None,
    resume: int | str | None = "latest",
) -> TrainResult:
    """Train both players of `env` (a two-player ParallelEnv) for `config.steps` steps."""
    c = config
    spec = GameSpec.from_env(env)
    explore_rng, replay_rng, env_seed = seed_everything(c.seed)
    learner = MADDPG(c, spec)
    buffer = ReplayBuffer(c.buffer_size, spec.state_dim, spec.obs_dims, spec.act_dims)
    a0, a1 = spec.agents
    spaces = [env.action_space(a0), env.action_space(a1)]
    run_dir = Path(run_dir) if run_dir is not None else None
    emit = on_metrics or (lambda step, metrics: None)

    step, episodes = 0, 0
    episode_return, episode_length = 0.0, 0
    last_checkpoint: Path | None = None
    state_path: Path | None = None
    if run_dir is not None and resume == "latest":
        states = state_files(run_dir)
        state_path = states[-1] if states else None
    elif run_dir is not None and isinstance(resume, int):
        state_path = run_dir / f"state-{resume:09d}.pt"
        if not state_path.exists():
            raise FileNotFoundError(f"no state to resume from at step {resume} in {run_dir}")
    if state_path is not None:
        saved = load_checkpoint(state_path)
        learner.load_state_dict(saved["learner"])
        buffer.load_state_dict(saved["buffer"])
        explore_rng.bit_generator.state = saved["rng"]["explore"]
        replay_rng.bit_generator.state = saved["rng"]["replay"]
        torch.set_rng_state(saved["rng"]["torch"])
        env.restore(saved["env"])
        step, episodes = int(saved["step"]), int(saved["episodes"])
        episode_return = float(saved["episode_return"])
        episode_length = int(saved["episode_length"])
        obs = env.observe()
        last_checkpoint = run_dir / saved["actors_file"] if run_dir else None
    else:
        obs, _ = env.reset(seed=env_seed)

    def checkpoint() -> None:
        nonlocal last_checkpoint
        if run_dir is None:
            return
        actors_file = f"actors-{step:09d}.pt"
        actors_payload = {
            "step": step,
            "config": c.to_dict(),
            "actor_arch": actor_arch(c, spec),
            "learner": {"actors": [a.state_dict() for a in learner.actors]},
        }
        sha = save_checkpoint(run_dir / actors_file, actors_payload)
        save_checkpoint(
            run_dir / f"state-{step:09d}.pt",
            {
                "step": step,
                "episodes": episodes,
                "episode_return": episode_return,
                "episode_length": episode_length,
                "actors_file": actors_file,
                "config": c.to_dict(),
                "learner": learner.state_dict(),
                "buffer": buffer.state_dict(),
                "rng": {
                    "explore": explore_rng.bit_generator.state,
                    "replay": replay_rng.bit_generator.state,
                    "torch": torch.get_rng_state(),
                },
                "env": env.snapshot(),
            },
        )
        last_checkpoint = run_dir / actors_file
        keep = on_checkpoint(step, last_checkpoint, sha) if on_checkpoint is not None else None
        states = state_files(run_dir)
        old = (
            states[:-KEEP_STATES]
            if keep is None
            else [p for p in states if int(p.stem.split("-")[1]) < keep]
        )
        for path in old:
            path.unlink()

    sums: dict[str, float] = defaultdict(float)
    count = 0
    final: dict[str, float] = {}
    start = time.perf_counter()
    start_step = step
    device = learner.device
    while step < c.steps:
        if step < c.warmup_steps:
            actions = [explore_rng.uniform(s.low, s.high).astype(np.float32) for s in spaces]
        else:
            actions = []
            for i, agent in enumerate(spec.agents):
                a = learner.act(i, obs[agent])
                a = a + c.noise * spec.act_limits[i] * explore_rng.standard_normal(a.shape)
                actions.append(np.clip(a, spaces[i].low, spaces[i].high).astype(np.float32))
        state = env.state()
        next_obs, rewards, terms, truncs, _ = env.step({a0: actions[0], a1: actions[1]})
        reward = rewards[a0]
        terminated, truncated = terms[a0], truncs[a0]
        buffer.add(
            state=state, obs0=obs[a0], obs1=obs[a1], act0=actions[0], act1=actions[1],
            reward=reward, next_state=env.state(), next_obs0=next_obs[a0],
            next_obs1=next_obs[a1], done=float(terminated),
        )  # fmt: skip
        step += 1
        episode_return += reward
        episode_length += 1
        obs = next_obs
        if terminated or truncated:
            episodes += 1
            emit(step, {"episode/score": episode_return, "episode/length": episode_length})
            final["episode/score"] = episode_return
            obs, _ = env.reset()
            episode_return, episode_length = 0.0, 0

        if step >= c.update_after and buffer.size >= c.batch_size:
            for key, value in learner.update(
                buffer.sample(c.batch_size, replay_rng, device)
            ).items():
                sums[key] += value
            count += 1
        if step % c.log_every == 0 or step == c.steps:
            rate = (step - start_step) / max(time.perf_counter() - start, 1e-9)
            logged = {f"update/{k}": v / count for k, v in sums.items()} if count else {}
            logged["perf/steps_per_s"] = rate
            emit(step, logged)
            final.update(logged)
            sums.clear()
            count = 0
        if (c.checkpoint_every and step % c.checkpoint_every == 0) or step == c.steps:
            checkpoint()
    return TrainResult(step, episodes, time.perf_counter() - start, last_checkpoint, final)
