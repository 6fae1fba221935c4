"""How long a study's training will take on this machine, from a short measured probe.

For each sweep, every algorithm it trains runs one population of the sweep's pack size
for a few hundred env steps with the sweep's own networks, batch and game (updates from
the first steps), in this process on one thread; its env steps per second per member,
times the steps every run must take, divided among the workers, is the estimate. The
probe measures updates and game steps, not Ray's start-up, warm-up steps (cheaper:
no update before `update_after`) or tournaments, so it is a plan, not a promise.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

from stackarena.agents.config import PRETRAIN_RESPONSE, default_config
from stackarena.agents.train import Member, train_population
from stackarena.envs import make, spec
from stackarena.platform.experiments.sweep import AUTO_PACK, packs_well
from stackarena.platform.studies.study import _sweep_runs

PROBE_STEPS = 300  # env steps of each probe population, all with updates


@dataclass(frozen=True)
class SweepEstimate:
    sweep: str
    runs: int
    steps: int
    packs: list[int]  # the pack sizes its settings train in
    rates: dict[str, float]  # algorithm → env steps/s of one member in its population
    seconds: float  # wall time of the sweep's training with `workers` tasks at once


def _probe_rate(config: Any, env_id: str, members: int) -> float:
    """Env steps/s of one member of a population of `members` of `config`, updating from
    the first steps (a few hundred steps, one thread)."""
    import torch

    probe = config.replace(steps=PROBE_STEPS + 50, checkpoint_every=0, device="cpu")
    if hasattr(probe, "warmup_steps"):
        probe = probe.replace(warmup_steps=50, update_after=50)
    if hasattr(probe, "rollout_steps"):  # one whole epoch: its rollout, then its updates
        probe = probe.replace(steps=probe.rollout_steps)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        population = [
            Member(probe.replace(seed=k), make(env_id, **probe.env_options)) for k in range(members)
        ]
        start = time.perf_counter()
        train_population(population, resume=None)
        return probe.steps / (time.perf_counter() - start)
    finally:
        torch.set_num_threads(threads)


def estimate_sweep(step: Any, workers: int) -> SweepEstimate:
    """The training time of one study sweep (`study.SweepStep`) with `workers` tasks."""
    specs = _sweep_runs(step)
    auto = min(AUTO_PACK, max(1, -(-len(specs) // workers)))

    def pack_of(config: Any) -> int:  # as `sweep.plan_packs` packs; one setting's runs
        size = step.pack or (auto if packs_well(config.to_dict()) else 1)
        return min(size, step.seeds)

    rates: dict[str, float] = {}
    for run in specs:
        algo = run.config.algo
        if algo not in rates:
            rates[algo] = _probe_rate(run.config, run.env_id, pack_of(run.config))
    task_seconds = []
    for setting in dict.fromkeys(s.setting for s in specs):
        members = [s for s in specs if s.setting == setting]
        size = pack_of(members[0].config)
        task_seconds += [step.steps / rates[members[0].config.algo]] * math.ceil(
            len(members) / size
        )
    sizes = sorted({pack_of(s.config) for s in specs})
    return SweepEstimate(step.name, len(specs), step.steps, sizes, rates,
                         _makespan(sorted(task_seconds, reverse=True), workers))  # fmt: skip


def estimate_pretrain(step: Any) -> SweepEstimate:
    """The training time of one study pre-training (`study.PretrainStep`): its 2·rounds
    stages one after another, each a MADDPG run of `steps`."""
    algo = PRETRAIN_RESPONSE.algo
    config = default_config(spec(step.game).id, algo, **step.values)
    rate = _probe_rate(config, spec(step.game).id, 1)
    stages = 2 * step.rounds
    return SweepEstimate(step.name, stages, step.steps, [1], {algo: rate},
                         stages * step.steps / rate)  # fmt: skip


def _makespan(tasks: list[float], workers: int) -> float:
    """The wall time of tasks run `workers` at once, each on the first free worker, in
    the order given (the caller gives the longest first: a plan, not Ray's order)."""
    free = [0.0] * max(1, workers)
    for seconds in tasks:
        i = free.index(min(free))
        free[i] += seconds
    return max(free)


def describe(estimate: SweepEstimate) -> str:
    rates = ", ".join(f"{a} {r:,.0f}" for a, r in estimate.rates.items())
    return (
        f"{estimate.sweep}: {estimate.runs} runs × {estimate.steps:,} steps in packs of "
        f"{'/'.join(map(str, estimate.packs))}; measured env steps/s per member: {rates}; about "
        f"{_duration(estimate.seconds)}"
    )


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
