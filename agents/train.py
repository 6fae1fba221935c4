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
from stackarena.agents.config import MADDPGConfig, algorithm, learner_class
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


class Episodes:
    """The running episode's return and length, and the count of finished ones."""

    def __init__(self, emit: MetricsCallback) -> None:
        self.emit = emit
        self.count, self.ret, self.length = 0, 0.0, 0
        self.last_score: float | None = None

    def step(self, reward: float) -> None:
        self.ret += reward
        self.length += 1

    def end(self, step: int) -> None:
        self.count += 1
        self.emit(step, {"episode/score": self.ret, "episode/length": self.length})
        self.last_score = self.ret
        self.ret, self.length = 0.0, 0

    def state(self) -> dict[str, Any]:
        return {"episodes": self.count, "episode_return": self.ret, "episode_length": self.length}

    def load(self, saved: dict[str, Any]) -> None:
        self.count = int(saved["episodes"])
        self.ret, self.length = float(saved["episode_return"]), int(saved["episode_length"])


def _start_game(env: Any, saved: dict[str, Any] | None, env_seed: int) -> tuple[Any, int]:
    """A fresh game from the run's seed, or the saved one mid-episode (with torch's
    generator): the observations and the env step to go on from."""
    if saved is None:
        obs, _ = env.reset(seed=env_seed)
        return obs, 0
    torch.set_rng_state(saved["rng"]["torch"])
    env.restore(saved["env"])
    return env.observe(), int(saved["step"])


class ReplayCollector:
    """MADDPG's collector: one env step a call (uniform random warm-up, then the actors
    with Gaussian noise) into the replay buffer; a sampled batch once updates are due."""

    def __init__(
        self,
        c: MADDPGConfig,
        env: Any,
        learner: MADDPG,
        spec: GameSpec,
        episodes: Episodes,
        rngs: tuple[np.random.Generator, np.random.Generator, int],
    ) -> None:
        self.c, self.env, self.learner, self.spec, self.episodes = c, env, learner, spec, episodes
        self.explore, self.replay, self.env_seed = rngs
        self.buffer = ReplayBuffer(c.buffer_size, spec.state_dim, spec.obs_dims, spec.act_dims)
        self.spaces = [env.action_space(a) for a in spec.agents]
        self.step = 0

    def start(self, saved: dict[str, Any] | None) -> None:
        if saved is not None:
            self.buffer.load_state_dict(saved["buffer"])
            self.explore.bit_generator.state = saved["rng"]["explore"]
            self.replay.bit_generator.state = saved["rng"]["replay"]
        self.obs, self.step = _start_game(self.env, saved, self.env_seed)
        self.state_vec = self.env.state()

    def collect(self) -> dict[str, torch.Tensor] | None:
        c, spec, env, (a0, a1) = self.c, self.spec, self.env, self.spec.agents
        if self.step < c.warmup_steps:
            actions = [self.explore.uniform(s.low, s.high).astype(np.float32) for s in self.spaces]
        else:
            actions = []
            for i, agent in enumerate(spec.agents):
                a = self.learner.act(i, self.obs[agent])
                a = a + c.noise * spec.act_limits[i] * self.explore.standard_normal(a.shape)
                actions.append(
                    np.clip(a, self.spaces[i].low, self.spaces[i].high).astype(np.float32)
                )
        next_obs, rewards, terms, truncs, _ = env.step({a0: actions[0], a1: actions[1]})
        next_state = env.state()
        reward, terminated, truncated = rewards[a0], terms[a0], truncs[a0]
        self.buffer.add(
            state=self.state_vec,
            obs0=self.obs[a0],
            obs1=self.obs[a1],
            act0=actions[0],
            act1=actions[1],
            reward=reward,
            next_state=next_state,
            next_obs0=next_obs[a0],
            next_obs1=next_obs[a1],
            done=float(terminated),
        )
        self.step += 1
        self.episodes.step(reward)
        self.obs, self.state_vec = next_obs, next_state
        if terminated or truncated:
            self.episodes.end(self.step)
            self.obs, _ = env.reset()
            self.state_vec = env.state()
        if self.step >= c.update_after and self.buffer.size >= c.batch_size:
            return self.buffer.sample(c.batch_size, self.replay, self.learner.device)
        return None

    def state(self) -> dict[str, Any]:
        return {
            "buffer": self.buffer.state_dict(),
            "rng": {
                "explore": self.explore.bit_generator.state,
                "replay": self.replay.bit_generator.state,
                "torch": torch.get_rng_state(),
            },
            "env": self.env.snapshot(),
        }


class RolloutCollector:
    """PPO's collector: a rollout of `rollout_steps` env steps a call (fewer at the end),
    with GAE advantages and returns per player."""

    def __init__(
        self,
        c: PPOConfig,
        env: Any,
        learner: PPO,
        spec: GameSpec,
        episodes: Episodes,
        env_seed: int,
        sampler: torch.Generator,
    ) -> None:
        self.c, self.env, self.learner, self.spec, self.episodes = c, env, learner, spec, episodes
        self.env_seed, self.sampler = env_seed, sampler
        self.spaces = [env.action_space(a) for a in spec.agents]
        self.step = 0

    def start(self, saved: dict[str, Any] | None) -> None:
        if saved is not None:
            self.sampler.set_state(saved["rng"]["sampler"])
        self.obs, self.step = _start_game(self.env, saved, self.env_seed)

    def collect(self) -> list[dict[str, torch.Tensor]]:
        c, spec, env, learner = self.c, self.spec, self.env, self.learner
        a0, a1 = spec.agents
        n = min(c.rollout_steps, c.steps - self.step)
        rows: list[list[tuple]] = [[], []]  # per player: (obs, act, logp, value, reward)
        # Episode pieces of the batch: (start, end, terminated, observation after the end).
        segments: list[tuple[int, int, bool, dict[str, np.ndarray]]] = []
        seg_start = 0
        obs = self.obs
        for t in range(n):
            acts = []
            for i, agent in enumerate(spec.agents):
                a, logp_a, value = learner.sample(i, obs[agent], self.sampler)
                rows[i].append((obs[agent], a, logp_a, value))
                acts.append(np.clip(a, self.spaces[i].low, self.spaces[i].high).astype(np.float32))
            obs, rewards, terms, truncs, _ = env.step({a0: acts[0], a1: acts[1]})
            r = rewards[a0]
            rows[0][-1] += (r,)
            rows[1][-1] += (-r,)
            self.step += 1
            self.episodes.step(r)
            ended = terms[a0] or truncs[a0]
            if ended or t == n - 1:
                segments.append((seg_start, t + 1, bool(terms[a0]), obs))
                seg_start = t + 1
            if ended:
                self.episodes.end(self.step)
                obs, _ = env.reset()
        self.obs = obs
        device = learner.device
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
        return batches

    def state(self) -> dict[str, Any]:
        return {
            "rng": {"sampler": self.sampler.get_state(), "torch": torch.get_rng_state()},
            "env": self.env.snapshot(),
        }


class MetricLog:
    """Update metrics: averaged over `every` env steps (MADDPG's log_every), or each
    update's as it is (every=None: PPO, one update per rollout). The running sums are
    part of the saved state, so a resumed run logs the numbers of an uninterrupted one."""

    def __init__(self, every: int | None, emit: MetricsCallback) -> None:
        self.every, self.emit = every, emit
        self.sums: dict[str, float] = defaultdict(float)
        self.count = 0
        self.final: dict[str, float] = {}

    def add(self, metrics: dict[str, float]) -> None:
        for key, value in metrics.items():
            self.sums[key] += value
        self.count += 1

    def flush(self, step: int, last: bool, rate: float) -> None:
        if self.every is not None and not (step % self.every == 0 or last):
            return
        logged = {f"update/{k}": v / self.count for k, v in self.sums.items()} if self.count else {}
        logged["perf/steps_per_s"] = rate
        self.emit(step, logged)
        self.final.update(logged)
        self.sums.clear()
        self.count = 0

    def state(self) -> dict[str, Any]:
        return {"metric_sums": dict(self.sums), "metric_count": self.count}

    def load(self, saved: dict[str, Any]) -> None:
        self.sums.update(saved.get("metric_sums", {}))
        self.count = int(saved.get("metric_count", 0))


class Checkpointer:
    """When to checkpoint (every `every` env steps, after `seconds` of wall time, and at
    the end) and the files of a checkpoint (`_write_checkpoint`)."""

    def __init__(
        self,
        run_dir: Path | None,
        every: int,
        seconds: float | None,
        on_checkpoint: CheckpointCallback | None,
    ) -> None:
        self.run_dir, self.every, self.seconds, self.on_checkpoint = (
            run_dir,
            every,
            seconds,
            on_checkpoint,
        )
        self.last_save = time.perf_counter()
        self.next = 0

    def start(self, step: int) -> None:
        self.next = (step // self.every + 1) * self.every if self.every else 0

    def due(self, step: int, end: int) -> bool:
        if self.run_dir is None:
            return False
        late = self.seconds is not None and time.perf_counter() - self.last_save >= self.seconds
        return step >= end or (bool(self.every) and step >= self.next) or late

    def save(
        self,
        step: int,
        config: Any,
        arch: list[dict[str, Any]],
        learner: Any,
        state: dict[str, Any],
    ) -> Path:
        assert self.run_dir is not None
        path = _write_checkpoint(
            self.run_dir, step, config, arch, learner, state, self.on_checkpoint
        )
        while self.every and self.next <= step:
            self.next += self.every
        self.last_save = time.perf_counter()
        return path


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
    """Train both players of `env` (a two-player ParallelEnv) for `config.steps` steps:
    one loop for every algorithm — its collector (a replay buffer or rollouts) gives
    batches, its learner updates on them, the checkpointer saves what resumes the run.

    A fresh MADDPG run with `config.init` starts both actors from that stored file
    (a path under `init_root`, the run root). `resume_sha256` is the state file's
    expected hash (a mismatch raises CorruptCheckpointError). `checkpoint_seconds` also
    checkpoints whenever that much wall time has passed since the last checkpoint; a run
    resumed from any checkpoint continues with the same numbers, so this changes which
    steps are checkpointed, never the results."""
    c = config
    spec = GameSpec.from_env(env)
    emit = on_metrics or (lambda step, metrics: None)
    episodes = Episodes(emit)
    rngs = seed_everything(c.seed)  # torch's seed, then the networks, as every learner
    collector: ReplayCollector | RolloutCollector
    learner: Any  # MADDPG or PPO: update(batch) -> metrics, state_dict, actors
    entry = algorithm(c.algo)  # the registry says which learner and which collector
    learner = learner_class(c.algo).for_game(c, spec)
    if entry.on_policy:
        assert isinstance(c, PPOConfig)
        sampler = torch.Generator().manual_seed(c.seed)
        collector = RolloutCollector(c, env, learner, spec, episodes, rngs[2], sampler)
        log = MetricLog(None, emit)
    else:
        assert isinstance(c, MADDPGConfig)
        if c.init and init_root is not None:
            saved_init = load_checkpoint(init_root / c.init, c.init_sha256)
            learner.load_actors(saved_init["learner"]["actors"])
        collector = ReplayCollector(c, env, learner, spec, episodes, rngs)
        log = MetricLog(c.log_every, emit)
    run_dir = Path(run_dir) if run_dir is not None else None
    checkpointer = Checkpointer(run_dir, c.checkpoint_every, checkpoint_seconds, on_checkpoint)
    last_checkpoint: Path | None = None
    state_path = _state_to_resume(run_dir, resume)
    saved = load_checkpoint(state_path, resume_sha256) if state_path is not None else None
    if saved is not None:
        learner.load_state_dict(saved["learner"])
        episodes.load(saved)
        log.load(saved)
        last_checkpoint = run_dir / saved["actors_file"] if run_dir else None
    collector.start(saved)
    checkpointer.start(collector.step)
    arch = actor_arch(c, spec)
    start, start_step = time.perf_counter(), collector.step
    while collector.step < c.steps:
        batch = collector.collect()
        if batch is not None:
            log.add(learner.update(batch))
        step = collector.step
        rate = (step - start_step) / max(time.perf_counter() - start, 1e-9)
        log.flush(step, step == c.steps, rate)
        if checkpointer.due(step, c.steps):
            state = {**episodes.state(), **collector.state(), **log.state()}
            last_checkpoint = checkpointer.save(step, c, arch, learner, state)
    final = dict(log.final)
    if episodes.last_score is not None:
        final["episode/score"] = episodes.last_score
    return TrainResult(
        collector.step, episodes.count, time.perf_counter() - start, last_checkpoint, final
    )
