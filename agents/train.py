"""The training loop of the two-player learners: `train(config, env, ...)`, and
`train_population` for K runs trained as one (stacked networks, batched updates).

The loop is the same for every algorithm: its learner (`protocols.Learner`) updates, its
collector (`collectors.py`) brings the batches, and the run's files (`run_files.py`) are
written at each checkpoint. `train(..., resume="latest")` continues from the newest
state file, `resume=STEP` from that step's, so an interrupted run continues with the
same numbers as an uninterrupted one; `resume=None` starts afresh.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stackarena.agents.checkpoint import load_checkpoint
from stackarena.agents.collectors import Episodes, MetricsCallback
from stackarena.agents.config import AlgorithmConfig, algorithm, collector_class, learner_class
from stackarena.agents.failpoints import fires
from stackarena.agents.protocols import GameSpec, Learner, StartsFromPair
from stackarena.agents.run_files import (
    CheckpointCallback,
    Checkpointer,
    state_files,
    state_to_resume,
    write_checkpoint,
)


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
        path = state_to_resume(m.run_dir, step)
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
    return write_checkpoint(
        member.run_dir,
        step,
        member.config,
        arch,
        learner.member_actors(k),
        learner.member_state(k),
        state,
        member.on_checkpoint,
    )
