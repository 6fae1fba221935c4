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

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from stackarena.agents.checkpoint import load_checkpoint, save_checkpoint
from stackarena.agents.config import (
    AlgorithmConfig,
    MADDPGConfig,
    algorithm,
    collector_class,
    learner_class,
)
from stackarena.agents.failpoints import fires
from stackarena.agents.maddpg import MADDPG
from stackarena.agents.ppo import PPO, PPOConfig, gae
from stackarena.agents.protocols import CollectorClass, GameSpec, Learner, StartsFromPair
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
    error: str | None = None  # why the member failed (a population's others went on)


def seed_everything(seed: int) -> tuple[np.random.Generator, np.random.Generator, int]:
    """Seed torch; return the exploration and replay generators and the env's seed.

    (A population's learner seeds torch again per member as it builds its networks.)"""
    torch.manual_seed(seed)
    explore, replay, env_seq = np.random.SeedSequence(seed).spawn(3)
    env_seed = int(env_seq.generate_state(1)[0])
    return np.random.default_rng(explore), np.random.default_rng(replay), env_seed


def actor_arch(config: AlgorithmConfig, spec: GameSpec) -> list[dict[str, Any]]:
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
    config: AlgorithmConfig,
    arch: list[dict[str, Any]],
    actors: list[dict],
    learner_state: dict[str, Any],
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
            "learner": {"actors": actors},
        },
    )
    state_sha = save_checkpoint(
        run_dir / f"state-{step:09d}.pt",
        {
            "step": step,
            "actors_file": actors_file,
            "config": config.to_dict(),
            "learner": learner_state,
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
        self.ret += float(reward)  # (a Python float: states load with weights_only)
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
    """MADDPG's collector, for K members: one env step of each member's game a call
    (uniform random warm-up, then the actors with Gaussian noise) into the members'
    replay buffers; a sampled batch per member once updates are due. Each member draws
    from its own generators, in the order a single run would."""

    def __init__(
        self,
        configs: Sequence[MADDPGConfig],
        envs: Sequence[Any],
        learner: MADDPG,
        spec: GameSpec,
        episodes: Sequence[Episodes],
        rngs: Sequence[tuple[np.random.Generator, np.random.Generator, int]],
    ) -> None:
        c = configs[0]
        self.c, self.envs, self.learner, self.spec = c, list(envs), learner, spec
        self.log_every: int | None = c.log_every  # metrics averaged over this many steps
        self.episodes = list(episodes)
        self.explore = [r[0] for r in rngs]
        self.replay = [r[1] for r in rngs]
        self.env_seeds = [r[2] for r in rngs]
        self.buffer = ReplayBuffer(
            c.buffer_size, spec.state_dim, spec.obs_dims, spec.act_dims, len(self.envs)
        )
        self.spaces = [self.envs[0].action_space(a) for a in spec.agents]
        self.alive = [True] * len(self.envs)  # a failed member's game goes on, at rest
        self.step = 0

    def drop(self, k: int) -> None:
        """Member k failed: its players stand still from now on (the others' games and
        draws are unchanged)."""
        self.alive[k] = False

    def start(self, saved: Sequence[dict[str, Any]] | None) -> None:
        if saved is not None:
            self.buffer.load_member_states([s["buffer"] for s in saved])
            for k, s in enumerate(saved):
                self.explore[k].bit_generator.state = s["rng"]["explore"]
                self.replay[k].bit_generator.state = s["rng"]["replay"]
        games = [
            _start_game(env, saved[k] if saved is not None else None, self.env_seeds[k])
            for k, env in enumerate(self.envs)
        ]
        self.obs = [obs for obs, _ in games]
        self.step = games[0][1]
        self.state_vec = [env.state() for env in self.envs]

    def _actions(self) -> list[list[np.ndarray]]:
        """Each player's actions, a list over the members."""
        c, spec = self.c, self.spec
        members = range(len(self.envs))
        if self.step < c.warmup_steps:
            per_member = [
                [self.explore[k].uniform(s.low, s.high).astype(np.float32) for s in self.spaces]
                for k in members
            ]
            return [[per_member[k][i] for k in members] for i in range(2)]
        actions = []
        for i, agent in enumerate(spec.agents):
            mean = self.learner.act(i, np.stack([obs[agent] for obs in self.obs]))
            actions.append([mean[k] for k in members])
        for k in members:  # the noise of player 0, then player 1, as a single run draws it
            for i in range(2):
                a = actions[i][k]
                a = a + c.noise * spec.act_limits[i] * self.explore[k].standard_normal(a.shape)
                a = np.clip(a, self.spaces[i].low, self.spaces[i].high).astype(np.float32)
                actions[i][k] = a if self.alive[k] else np.zeros_like(a)
        return actions

    def collect(self) -> dict[str, torch.Tensor] | None:
        c, (a0, a1) = self.c, self.spec.agents
        actions = self._actions()
        rows: dict[str, list] = {key: [] for key in self.buffer.arrays}
        for k, env in enumerate(self.envs):
            next_obs, rewards, terms, truncs, _ = env.step({a0: actions[0][k], a1: actions[1][k]})
            next_state = env.state()
            reward, terminated, truncated = rewards[a0], terms[a0], truncs[a0]
            for key, value in (
                ("state", self.state_vec[k]),
                ("obs0", self.obs[k][a0]),
                ("obs1", self.obs[k][a1]),
                ("act0", actions[0][k]),
                ("act1", actions[1][k]),
                ("reward", reward),
                ("next_state", next_state),
                ("next_obs0", next_obs[a0]),
                ("next_obs1", next_obs[a1]),
                ("done", float(terminated)),
            ):
                rows[key].append(value)
            self.episodes[k].step(reward)
            self.obs[k], self.state_vec[k] = next_obs, next_state
            if terminated or truncated:
                self.episodes[k].end(self.step + 1)
                self.obs[k], _ = env.reset()
                self.state_vec[k] = env.state()
        self.buffer.add(**{key: np.asarray(values) for key, values in rows.items()})
        self.step += 1
        if self.step >= c.update_after and self.buffer.size >= c.batch_size:
            return self.buffer.sample(c.batch_size, self.replay, self.learner.device)
        return None

    def state(self, k: int) -> dict[str, Any]:
        """Member k's part of a resumable state."""
        return {
            "buffer": self.buffer.member_state(k),
            "rng": {
                "explore": self.explore[k].bit_generator.state,
                "replay": self.replay[k].bit_generator.state,
                "torch": torch.get_rng_state(),
            },
            "env": self.envs[k].snapshot(),
        }


class RolloutCollector:
    """PPO's collector, for K members: a rollout of `rollout_steps` env steps of each
    member's game a call (fewer at the end), with GAE advantages and returns per member
    and player. Member k samples with its own generator, as a single run would."""

    def __init__(
        self,
        configs: Sequence[PPOConfig],
        envs: Sequence[Any],
        learner: PPO,
        spec: GameSpec,
        episodes: Sequence[Episodes],
        rngs: Sequence[tuple[np.random.Generator, np.random.Generator, int]],
    ) -> None:
        c = configs[0]
        self.c, self.envs, self.learner, self.spec = c, list(envs), learner, spec
        self.log_every: int | None = None  # metrics of every update
        self.episodes, self.env_seeds = list(episodes), [r[2] for r in rngs]
        self.samplers = [torch.Generator().manual_seed(m.seed) for m in configs]
        self.spaces = [self.envs[0].action_space(a) for a in spec.agents]
        self.step = 0

    def drop(self, k: int) -> None:
        """Member k failed: nothing to stop (its rollouts no longer reach the store)."""

    def start(self, saved: Sequence[dict[str, Any]] | None) -> None:
        if saved is not None:
            for sampler, s in zip(self.samplers, saved, strict=True):
                sampler.set_state(s["rng"]["sampler"])
        games = [
            _start_game(env, saved[k] if saved is not None else None, self.env_seeds[k])
            for k, env in enumerate(self.envs)
        ]
        self.obs = [obs for obs, _ in games]
        self.step = games[0][1]

    def collect(self) -> list[dict[str, torch.Tensor]]:
        c, spec, learner = self.c, self.spec, self.learner
        a0, a1 = spec.agents
        members = range(len(self.envs))
        n = min(c.rollout_steps, c.steps - self.step)
        # per player: (obs, act, logp, value, reward), each (n, K, ·)
        rows: list[dict[str, list]] = [
            {k: [] for k in ("o", "a", "logp", "v", "r")} for _ in range(2)
        ]
        # Episode pieces of each member's rollout: (start, end, terminated, obs after).
        segments: list[list[tuple[int, int, bool, dict[str, np.ndarray]]]] = [[] for _ in members]
        seg_start = [0 for _ in members]
        obs = self.obs
        for t in range(n):
            acts = []
            for i, agent in enumerate(spec.agents):
                o = np.stack([obs[k][agent] for k in members])
                a, logp, value = learner.sample(i, o, self.samplers)
                for key, x in (("o", o), ("a", a), ("logp", logp), ("v", value)):
                    rows[i][key].append(x)
                acts.append(np.clip(a, self.spaces[i].low, self.spaces[i].high).astype(np.float32))
            reward = np.zeros(len(self.envs))
            for k, env in enumerate(self.envs):
                obs[k], rewards, terms, truncs, _ = env.step({a0: acts[0][k], a1: acts[1][k]})
                reward[k] = rewards[a0]
                self.episodes[k].step(reward[k])
                ended = terms[a0] or truncs[a0]
                if ended or t == n - 1:
                    segments[k].append((seg_start[k], t + 1, bool(terms[a0]), obs[k]))
                    seg_start[k] = t + 1
                if ended:
                    self.episodes[k].end(self.step + 1)
                    obs[k], _ = env.reset()
            rows[0]["r"].append(reward)
            rows[1]["r"].append(-reward)
            self.step += 1
        self.obs = obs
        batches = []
        for i, agent in enumerate(spec.agents):
            o, a, logp, v, rew = (np.array(rows[i][key], dtype=np.float64).swapaxes(0, 1)
                                  for key in ("o", "a", "logp", "v", "r"))  # fmt: skip
            adv, ret = np.zeros((len(self.envs), n)), np.zeros((len(self.envs), n))
            for k in members:
                for s, e, terminated, after in segments[k]:
                    bootstrap = 0.0 if terminated else self._value(i, k, after[agent])
                    dones = np.zeros(e - s)
                    dones[-1] = float(terminated)
                    adv[k, s:e], ret[k, s:e] = gae(
                        rew[k, s:e], v[k, s:e], bootstrap, dones, c.gamma, c.lam_gae
                    )
            batches.append(
                {
                    key: torch.as_tensor(val, dtype=torch.float32, device=learner.device)
                    for key, val in [
                        ("obs", o),
                        ("act", a),
                        ("logp", logp),
                        ("adv", adv),
                        ("ret", ret),
                    ]
                }
            )
        return batches

    def _value(self, player: int, k: int, obs: np.ndarray) -> float:
        """Member k's value of `obs` (each member's own network, one row at a time)."""
        rows = np.repeat(obs[None], len(self.envs), axis=0)
        return float(self.learner.values(player, rows)[k])

    def state(self, k: int) -> dict[str, Any]:
        """Member k's part of a resumable state."""
        return {
            "rng": {"sampler": self.samplers[k].get_state(), "torch": torch.get_rng_state()},
            "env": self.envs[k].snapshot(),
        }


class MetricLog:
    """Update metrics: averaged over `every` env steps (MADDPG's log_every), or each
    update's as it is (every=None: PPO, one update per rollout). A metric named `*_min`
    keeps the smallest value of the interval and `*_max` the largest (a batch's extreme
    Q values stay extremes); a metric some updates leave out (a residual measured every
    N updates) is averaged over the updates that report it. The running values are part
    of the saved state, so a resumed run logs the numbers of an uninterrupted one."""

    def __init__(self, every: int | None, emit: MetricsCallback) -> None:
        self.every, self.emit = every, emit
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self.final: dict[str, float] = {}

    def add(self, metrics: dict[str, float]) -> None:
        for key, value in metrics.items():
            seen = self.sums.get(key)
            if seen is None:
                self.sums[key] = value
            elif key.endswith("_min"):
                self.sums[key] = min(seen, value)
            elif key.endswith("_max"):
                self.sums[key] = max(seen, value)
            else:
                self.sums[key] = seen + value
            self.counts[key] = self.counts.get(key, 0) + 1

    def flush(self, step: int, last: bool, rate: float) -> None:
        if self.every is not None and not (step % self.every == 0 or last):
            return
        logged = {f"update/{k}": self._value(k) for k in self.sums}
        logged["perf/steps_per_s"] = rate
        self.emit(step, logged)
        self.final.update(logged)
        self.sums.clear()
        self.counts.clear()

    def _value(self, key: str) -> float:
        if key.endswith(("_min", "_max")):
            return self.sums[key]
        return self.sums[key] / self.counts[key]

    def state(self) -> dict[str, Any]:
        return {"metric_sums": dict(self.sums), "metric_counts": dict(self.counts)}

    def load(self, saved: dict[str, Any]) -> None:
        self.sums.update(saved.get("metric_sums", {}))
        if "metric_counts" in saved:
            self.counts.update(saved["metric_counts"])
        else:  # a state saved when every metric was reported by every update
            count = int(saved.get("metric_count", 0))
            self.counts.update({key: count for key in self.sums})


class Checkpointer:
    """When to checkpoint: every `every` env steps, after `seconds` of wall time, and at
    the end (one decision for all the members of a population: they save together)."""

    def __init__(self, every: int, seconds: float | None) -> None:
        self.every, self.seconds = every, seconds
        self.last_save = time.perf_counter()
        self.next = 0

    def start(self, step: int) -> None:
        self.next = (step // self.every + 1) * self.every if self.every else 0

    def due(self, step: int, end: int) -> bool:
        late = self.seconds is not None and time.perf_counter() - self.last_save >= self.seconds
        return step >= end or (bool(self.every) and step >= self.next) or late

    def saved(self, step: int) -> None:
        while self.every and self.next <= step:
            self.next += self.every
        self.last_save = time.perf_counter()


@dataclass
class Member:
    """One run of a population: its config, its game, where its files go, and who hears
    of its metrics and checkpoints (`train`'s arguments, per run)."""

    config: AlgorithmConfig
    env: Any
    run_dir: Path | None = None
    on_metrics: MetricsCallback | None = None
    on_checkpoint: CheckpointCallback | None = None
    resume_sha256: str | None = None  # the expected hash of the state resumed from


def train(
    config: AlgorithmConfig,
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
    a population of one (`train_population`)."""
    member = Member(
        config,
        env,
        Path(run_dir) if run_dir is not None else None,
        on_metrics,
        on_checkpoint,
        resume_sha256,
    )
    result = train_population(
        [member], resume=resume, init_root=init_root, checkpoint_seconds=checkpoint_seconds
    )[0]
    if result.error is not None:
        raise FloatingPointError(result.error)
    return result


def _common_resume(members: Sequence[Member], resume: int | str | None) -> int | None:
    """The step all members resume from (None: a fresh start): `resume`, or with
    "latest" the newest state every member has."""
    if resume is None or any(m.run_dir is None for m in members):
        return None
    if resume != "latest":
        return int(resume)
    steps = [
        {int(p.stem.split("-")[1]) for p in state_files(m.run_dir)}  # type: ignore[arg-type]
        for m in members
    ]
    common = set.intersection(*steps)
    if not common and any(steps):
        raise ValueError("the members of a population have no resumable step in common")
    return max(common) if common else None


def train_population(
    members: Sequence[Member],
    *,
    resume: int | str | None = "latest",
    init_root: Path | None = None,
    checkpoint_seconds: float | None = None,
) -> list[TrainResult]:
    """Train K runs of one setting (configs equal but for seed and init) as one
    population, for `config.steps` steps each: one loop for every algorithm — its
    collector (replay buffers or rollouts) gives each member's batch, its learner
    updates all members at once, and each member's files are written as a single
    run's.

    A fresh MADDPG member with `config.init` starts both actors from that stored file
    (a path under `init_root`, the run root). A member's `resume_sha256` is its state
    file's expected hash (a mismatch raises CorruptCheckpointError). All members
    resume from the same step (`resume`: a step, "latest" or None). `checkpoint_seconds`
    also checkpoints whenever that much wall time has passed since the last checkpoint;
    a run resumed from any checkpoint continues with the same numbers, so this changes
    which steps are checkpointed, never the results.

    A member whose update gives a non-finite loss is failed (its result's `error`) and
    stops reporting; the others go on: the members share no parameter."""
    configs = [m.config for m in members]
    c = configs[0]
    spec = GameSpec.from_env(members[0].env)
    failed: dict[int, str] = {}

    def emitter(k: int) -> MetricsCallback:
        emit = members[k].on_metrics or (lambda step, metrics: None)
        return lambda step, metrics: None if k in failed else emit(step, metrics)

    episodes = [Episodes(emitter(k)) for k in range(len(members))]
    rngs = [seed_everything(m.seed) for m in configs]
    learner = learner_class(c.algo).for_game(configs, spec)  # seeds torch per member
    if algorithm(c.algo).starts_from_pair and init_root is not None:
        _start_from_pairs(learner, configs, init_root)
    envs = [m.env for m in members]
    collector = collector_class(c.algo)(configs, envs, learner, spec, episodes, rngs)
    logs = [MetricLog(collector.log_every, emitter(k)) for k in range(len(members))]
    checkpointer = Checkpointer(c.checkpoint_every, checkpoint_seconds)
    saved = _resume(members, _common_resume(members, resume), learner, episodes, logs)
    last_checkpoint: list[Path | None] = [
        m.run_dir / s["actors_file"] if m.run_dir is not None else None
        for m, s in zip(members, saved, strict=True)
    ] if saved is not None else [None] * len(members)  # fmt: skip
    collector.start(saved)
    checkpointer.start(collector.step)
    arch = actor_arch(c, spec)
    saving = all(m.run_dir is not None for m in members)
    start, start_step = time.perf_counter(), collector.step
    while collector.step < c.steps:
        batch = collector.collect()
        if batch is not None:
            _update(learner, batch, collector, logs, failed)
        step = collector.step
        rate = (step - start_step) / max(time.perf_counter() - start, 1e-9)
        for k, log in enumerate(logs):
            if k not in failed:
                log.flush(step, step == c.steps, rate)
        if saving and checkpointer.due(step, c.steps):
            for k, m in enumerate(members):
                if k not in failed:
                    state = {**episodes[k].state(), **collector.state(k), **logs[k].state()}
                    last_checkpoint[k] = _checkpoint(m, step, arch, learner, k, state)
            checkpointer.saved(step)
    seconds = time.perf_counter() - start
    results = []
    for k, ep in enumerate(episodes):
        final = dict(logs[k].final)
        if ep.last_score is not None:
            final["episode/score"] = ep.last_score
        results.append(
            TrainResult(collector.step, ep.count, seconds, last_checkpoint[k], final, failed.get(k))
        )
    return results


def _start_from_pairs(learner: Learner, configs: Sequence[Any], init_root: Path) -> None:
    """Each fresh member with an `init` starts both actors from that stored pair (a
    pre-training's, `--init`), its file checked against `init_sha256`."""
    assert isinstance(learner, StartsFromPair), "this learner has no load_actors"
    for k, member in enumerate(configs):
        init, sha = getattr(member, "init", ""), getattr(member, "init_sha256", "")
        if init:
            saved = load_checkpoint(init_root / init, sha)
            learner.load_actors(k, saved["learner"]["actors"])


def _resume(
    members: Sequence[Member],
    step: int | None,
    learner: Learner,
    episodes: list[Episodes],
    logs: list[MetricLog],
) -> list[dict[str, Any]] | None:
    """Every member's state at `step` (None: a fresh start) loaded into the learner, its
    episodes and its metric log; the states, for the collector."""
    if step is None:
        return None
    saved = []
    for m in members:
        path = _state_to_resume(m.run_dir, step)
        assert path is not None and m.run_dir is not None
        saved.append(load_checkpoint(path, m.resume_sha256))
    learner.load_member_states([s["learner"] for s in saved])
    for k, s in enumerate(saved):
        episodes[k].load(s)
        logs[k].load(s)
    return saved


def _update(
    learner: Learner, batch: Any, collector: Any, logs: list[MetricLog], failed: dict[int, str]
) -> None:
    """One update of every member; a member whose metrics are not finite is failed and
    its games stopped (the others go on: the members share no parameter)."""
    if fires("train:nan"):  # fault injection (tests): the last member diverges
        learner.corrupt_member(len(logs) - 1)
    for k, metrics in enumerate(learner.update(batch)):
        if k in failed:
            continue
        logs[k].add(metrics)
        if not all(math.isfinite(v) for v in metrics.values()):
            bad = sorted(n for n, v in metrics.items() if not math.isfinite(v))
            failed[k] = f"diverged at env step {collector.step}: non-finite {', '.join(bad)}"
            collector.drop(k)


def _checkpoint(
    member: Member, step: int, arch: Any, learner: Learner, k: int, state: dict[str, Any]
) -> Path:
    """Member k's checkpoint at `step`, written as a single run's: its actors file."""
    assert member.run_dir is not None
    return _write_checkpoint(
        member.run_dir,
        step,
        member.config,
        arch,
        learner.member_actors(k),
        learner.member_state(k),
        state,
        member.on_checkpoint,
    )


if TYPE_CHECKING:  # mypy: the shipped collectors keep the protocol the loop relies on
    _COLLECTORS: tuple[CollectorClass, ...] = (ReplayCollector, RolloutCollector)
