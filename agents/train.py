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
from stackarena.agents.ppo import PPO, PPOConfig, gae
from stackarena.agents.replay import ReplayBuffer

MetricsCallback = Callable[[int, dict[str, float]], None]
# Called after each checkpoint with (step, actors file, its sha256, the state file's
# sha256); may return the oldest step whose state must be kept (e.g. the last one a
# store has recorded); None keeps the last KEEP_STATES states.
CheckpointCallback = Callable[[int, Path, str, str], "int | None"]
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


def actor_arch(config: MADDPGConfig | PPOConfig, spec: GameSpec) -> list[dict[str, Any]]:
    return [
        {
            "obs_dim": spec.obs_dims[i],
            "act_dim": spec.act_dims[i],
            "hidden": list(config.hidden),
            "act_limit": spec.act_limits[i],
            "activation": config.activation,
        }
        for i in range(2)
    ]


def _state_to_resume(run_dir: Path | None, resume: int | str | None) -> Path | None:
    if run_dir is None or resume is None:
        return None
    if resume == "latest":
        states = state_files(run_dir)
        return states[-1] if states else None
    path = run_dir / f"state-{int(resume):09d}.pt"
    if not path.exists():
        raise FileNotFoundError(f"no state to resume from at step {resume} in {run_dir}")
    return path


def _prune_states(run_dir: Path, keep: int | None) -> None:
    """Delete states before step `keep` (None: all but the last KEEP_STATES)."""
    states = state_files(run_dir)
    if keep is None:
        old = states[:-KEEP_STATES]
    else:
        old = [p for p in states if int(p.stem.split("-")[1]) < keep]
    for path in old:
        path.unlink()


def _write_checkpoint(
    run_dir: Path,
    step: int,
    config: MADDPGConfig | PPOConfig,
    arch: list[dict[str, Any]],
    learner: Any,
    resume_state: dict[str, Any],
    on_checkpoint: CheckpointCallback | None,
) -> Path:
    """The actors file (what tournaments load), then the state file (what a resumed run
    loads: the learner and `resume_state`); report the pair, prune older states.
    Returns the actors file."""
    actors_file = f"actors-{step:09d}.pt"
    sha = save_checkpoint(
        run_dir / actors_file,
        {
            "step": step,
            "config": config.to_dict(),
            "actor_arch": arch,
            "learner": {"actors": [a.state_dict() for a in learner.actors]},
        },
    )
    state_sha = save_checkpoint(
        run_dir / f"state-{step:09d}.pt",
        {
            "step": step,
            "actors_file": actors_file,
            "config": config.to_dict(),
            "learner": learner.state_dict(),
            **resume_state,
        },
    )
    keep = (
        on_checkpoint(step, run_dir / actors_file, sha, state_sha)
        if on_checkpoint is not None
        else None
    )
    _prune_states(run_dir, keep)
    return run_dir / actors_file


def train(
    config: MADDPGConfig | PPOConfig,
    env: Any,
    *,
    run_dir: str | Path | None = None,
    on_metrics: MetricsCallback | None = None,
    on_checkpoint: CheckpointCallback | None = None,
    resume: int | str | None = "latest",
    init_root: Path | None = None,
    resume_sha256: str | None = None,
    checkpoint_seconds: float | None = None,
) -> TrainResult:
    """Train both players of `env` (a two-player ParallelEnv) for `config.steps` steps.

    A fresh MADDPG run with `config.init` starts both actors from that stored file
    (a path under `init_root`, the run root). `resume_sha256` is the state file's
    expected hash (a mismatch raises CorruptCheckpointError). `checkpoint_seconds` also
    checkpoints whenever that much wall time has passed since the last checkpoint; a run
    resumed from any checkpoint continues with the same numbers, so this changes which
    steps are checkpointed, never the results."""
    if isinstance(config, PPOConfig):
        return train_ppo(
            config,
            env,
            run_dir=run_dir,
            on_metrics=on_metrics,
            on_checkpoint=on_checkpoint,
            resume=resume,
            resume_sha256=resume_sha256,
            checkpoint_seconds=checkpoint_seconds,
        )
    c = config
    spec = GameSpec.from_env(env)
    explore_rng, replay_rng, env_seed = seed_everything(c.seed)
    learner = MADDPG(c, spec)
    if c.init and init_root is not None:
        learner.load_actors(load_checkpoint(init_root / c.init, c.init_sha256)["learner"]["actors"])
    buffer = ReplayBuffer(c.buffer_size, spec.state_dim, spec.obs_dims, spec.act_dims)
    a0, a1 = spec.agents
    spaces = [env.action_space(a0), env.action_space(a1)]
    run_dir = Path(run_dir) if run_dir is not None else None
    emit = on_metrics or (lambda step, metrics: None)

    step, episodes = 0, 0
    episode_return, episode_length = 0.0, 0
    last_checkpoint: Path | None = None
    sums: dict[str, float] = defaultdict(float)  # the averaged update metrics so far
    count = 0
    state_path = _state_to_resume(run_dir, resume)
    if state_path is not None:
        saved = load_checkpoint(state_path, resume_sha256)
        learner.load_state_dict(saved["learner"])
        buffer.load_state_dict(saved["buffer"])
        sums.update(saved.get("metric_sums", {}))
        count = int(saved.get("metric_count", 0))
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
        last_checkpoint = _write_checkpoint(
            run_dir,
            step,
            c,
            actor_arch(c, spec),
            learner,
            {
                "episodes": episodes,
                "episode_return": episode_return,
                "episode_length": episode_length,
                "buffer": buffer.state_dict(),
                "rng": {
                    "explore": explore_rng.bit_generator.state,
                    "replay": replay_rng.bit_generator.state,
                    "torch": torch.get_rng_state(),
                },
                "env": env.snapshot(),
                "metric_sums": dict(sums),
                "metric_count": count,
            },
            on_checkpoint,
        )

    final: dict[str, float] = {}
    start = time.perf_counter()
    last_save = start
    start_step = step
    device = learner.device
    state = env.state()
    while step < c.steps:
        if step < c.warmup_steps:
            actions = [explore_rng.uniform(s.low, s.high).astype(np.float32) for s in spaces]
        else:
            actions = []
            for i, agent in enumerate(spec.agents):
                a = learner.act(i, obs[agent])
                a = a + c.noise * spec.act_limits[i] * explore_rng.standard_normal(a.shape)
                actions.append(np.clip(a, spaces[i].low, spaces[i].high).astype(np.float32))
        next_obs, rewards, terms, truncs, _ = env.step({a0: actions[0], a1: actions[1]})
        next_state = env.state()
        reward = rewards[a0]
        terminated, truncated = terms[a0], truncs[a0]
        buffer.add(
            state=state,
            obs0=obs[a0],
            obs1=obs[a1],
            act0=actions[0],
            act1=actions[1],
            reward=reward,
            next_state=next_state,
            next_obs0=next_obs[a0],
            next_obs1=next_obs[a1],
            done=float(terminated),
        )
        step += 1
        episode_return += reward
        episode_length += 1
        obs, state = next_obs, next_state
        if terminated or truncated:
            episodes += 1
            emit(step, {"episode/score": episode_return, "episode/length": episode_length})
            final["episode/score"] = episode_return
            obs, _ = env.reset()
            state = env.state()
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
        due = bool(c.checkpoint_every) and step % c.checkpoint_every == 0
        if not due and checkpoint_seconds is not None and step % 100 == 0:
            due = time.perf_counter() - last_save >= checkpoint_seconds
        if due or step == c.steps:
            checkpoint()
            last_save = time.perf_counter()
    return TrainResult(step, episodes, time.perf_counter() - start, last_checkpoint, final)


def train_ppo(
    config: PPOConfig,
    env: Any,
    *,
    run_dir: str | Path | None = None,
    on_metrics: MetricsCallback | None = None,
    on_checkpoint: CheckpointCallback | None = None,
    resume: int | str | None = "latest",
    resume_sha256: str | None = None,
    checkpoint_seconds: float | None = None,
) -> TrainResult:
    """PPO / ST-PPO on a two-player game: checkpoints (same files as MADDPG's) at epoch
    ends, every `checkpoint_every` steps and after `checkpoint_seconds` of wall time."""
    c = config
    spec = GameSpec.from_env(env)
    _, _, env_seed = seed_everything(c.seed)
    sampler = torch.Generator().manual_seed(c.seed)
    learner = PPO(c, spec.obs_dims, spec.act_dims, spec.act_limits)
    a0, a1 = spec.agents
    spaces = [env.action_space(a0), env.action_space(a1)]
    run_dir = Path(run_dir) if run_dir is not None else None
    emit = on_metrics or (lambda step, metrics: None)
    step, episodes, episode_return, episode_length = 0, 0, 0.0, 0
    last_checkpoint: Path | None = None
    state_path = _state_to_resume(run_dir, resume)
    if state_path is not None:
        saved = load_checkpoint(state_path, resume_sha256)
        learner.load_state_dict(saved["learner"])
        sampler.set_state(saved["rng"]["sampler"])
        torch.set_rng_state(saved["rng"]["torch"])
        env.restore(saved["env"])
        step, episodes = int(saved["step"]), int(saved["episodes"])
        episode_return, episode_length = (
            float(saved["episode_return"]),
            int(saved["episode_length"]),
        )
        obs = env.observe()
        last_checkpoint = run_dir / saved["actors_file"] if run_dir else None
    else:
        obs, _ = env.reset(seed=env_seed)
    arch = actor_arch(c, spec)
    start, start_step, final = time.perf_counter(), step, {}
    next_checkpoint = (
        (step // c.checkpoint_every + 1) * c.checkpoint_every if c.checkpoint_every else None
    )
    device = learner.device
    last_save = time.perf_counter()
    while step < c.steps:
        n = min(c.rollout_steps, c.steps - step)
        rows: list[list[tuple]] = [[], []]  # per player: (obs, act, logp, value, reward)
        # Episode pieces of the batch: (start, end, terminated, observation after the end).
        segments: list[tuple[int, int, bool, dict[str, np.ndarray]]] = []
        seg_start = 0
        for t in range(n):
            acts = []
            for i, agent in enumerate(spec.agents):
                a, logp_a, value = learner.sample(i, obs[agent], sampler)
                rows[i].append((obs[agent], a, logp_a, value))
                acts.append(np.clip(a, spaces[i].low, spaces[i].high).astype(np.float32))
            obs, rewards, terms, truncs, _ = env.step({a0: acts[0], a1: acts[1]})
            r = rewards[a0]
            rows[0][-1] += (r,)
            rows[1][-1] += (-r,)
            step += 1
            episode_return += r
            episode_length += 1
            ended = terms[a0] or truncs[a0]
            if ended or t == n - 1:
                segments.append((seg_start, t + 1, bool(terms[a0]), obs))
                seg_start = t + 1
            if ended:
                episodes += 1
                emit(step, {"episode/score": episode_return, "episode/length": episode_length})
                final["episode/score"] = episode_return
                obs, _ = env.reset()
                episode_return, episode_length = 0.0, 0
        batches = []
        for i, agent in enumerate(spec.agents):
            o, a, logp, v, rew = (np.array(x, dtype=np.float64) for x in zip(*rows[i], strict=True))
            adv, ret = np.zeros(n), np.zeros(n)
            for s, e, terminated, after in segments:
                with torch.no_grad():
                    x = torch.as_tensor(after[agent], dtype=torch.float32, device=device)
                    bootstrap = 0.0 if terminated else float(learner.players[i].v(x))
                dones = np.zeros(e - s)
                dones[-1] = float(terminated)
                adv[s:e], ret[s:e] = gae(rew[s:e], v[s:e], bootstrap, dones, c.gamma, c.lam_gae)
            batches.append(
                {
                    k: torch.as_tensor(val, dtype=torch.float32, device=device)
                    for k, val in [
                        ("obs", o),
                        ("act", a),
                        ("logp", logp),
                        ("adv", adv),
                        ("ret", ret),
                    ]
                }
            )
        logged = {f"update/{k}": val for k, val in learner.update(batches).items()}
        logged["perf/steps_per_s"] = (step - start_step) / max(time.perf_counter() - start, 1e-9)
        emit(step, logged)
        final.update(logged)
        late = checkpoint_seconds is not None and (
            time.perf_counter() - last_save >= checkpoint_seconds
        )
        if run_dir is not None and (
            step >= c.steps or (next_checkpoint and step >= next_checkpoint) or late
        ):
            last_save = time.perf_counter()
            last_checkpoint = _write_checkpoint(
                run_dir,
                step,
                c,
                arch,
                learner,
                {
                    "episodes": episodes,
                    "episode_return": episode_return,
                    "episode_length": episode_length,
                    "rng": {"sampler": sampler.get_state(), "torch": torch.get_rng_state()},
                    "env": env.snapshot(),
                },
                on_checkpoint,
            )
            while next_checkpoint and next_checkpoint <= step:
                next_checkpoint += c.checkpoint_every
    return TrainResult(step, episodes, time.perf_counter() - start, last_checkpoint, final)
