"""Aggregate results over seeds, as the field compares RL methods (Agarwal et al. 2021,
"Deep RL at the edge of the statistical precipice", the estimators of its `rliable`
library): the interquartile mean of the per-seed scores, the probability of
improvement, and bootstrap intervals over seeds (`seed_bootstrap`).

Written here rather than imported: `rliable` 1.2 requires `arch` < 8, whose 7.x releases
fail to import under pandas 3 (a `deprecate_kwarg` signature), which StackArena uses.
The estimators are the paper's; `tests/test_aggregate.py` checks them against scipy.

A *task* is one evaluation of a sweep's agents (a tournament, or one disturbance level):
scores[task] is one value per seed (each trained agent's mean score there).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from stackarena.reports.data import TournamentData

Scores = Mapping[str, np.ndarray]  # task → per-seed scores of one method


def iqm(values: np.ndarray) -> float:
    """The interquartile mean: the mean of the middle 50% of the values (rliable's
    `aggregate_iqm`, scipy's trim_mean at 25%): robust to a few outlying seeds, more
    efficient than the median."""
    x = np.sort(np.asarray(values, float).ravel())
    n = len(x)
    cut = int(0.25 * n)  # as scipy.stats.trim_mean(x, 0.25)
    return float(x[cut : n - cut].mean())


def pooled_iqm(scores: Scores) -> float:
    """IQM of every task's per-seed scores pooled (rliable's `aggregate_iqm` of a
    runs × tasks matrix)."""
    return iqm(np.concatenate([np.asarray(v, float) for v in scores.values()]))


def probability_of_improvement(x: Scores, y: Scores) -> float:
    """P(X > Y): the probability that a seed of method x scores higher than a seed of y on
    a task drawn at random, ties counting half (rliable's; per task it is the Mann–Whitney
    U statistic over n·m, A12), averaged over the tasks both have."""
    tasks = [t for t in x if t in y]
    per_task = []
    for task in tasks:
        a, b = np.asarray(x[task], float), np.asarray(y[task], float)
        greater = (a[:, None] > b[None, :]).mean()
        equal = (a[:, None] == b[None, :]).mean()
        per_task.append(greater + 0.5 * equal)
    return float(np.mean(per_task)) if per_task else float("nan")


def seed_bootstrap(
    statistic: Callable[..., float],
    *methods: Scores,
    resamples: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile interval of `statistic(*methods)` under a bootstrap over each method's
    seeds. Where every task scores the same agents (one per seed, in seed order: a sweep's
    tournaments all play its trained agents), a seed's scores on all tasks are resampled
    together, as one draw: the tasks are not independent, and resampling them apart (as
    rliable's `StratifiedBootstrap`, made for independent runs per task, does) would
    narrow the interval. Otherwise each task's seeds are resampled within it (rliable's)."""
    rng = np.random.default_rng(seed)
    arrays = [_arrays(m) for m in methods]
    draws = np.empty(resamples)
    for r in range(resamples):
        resampled = []
        for m in arrays:
            sizes = {len(v) for v in m.values()}
            if len(sizes) == 1:  # the same seeds on every task: one draw for all of them
                n = sizes.pop()
                pick = rng.integers(0, n, n)
                resampled.append({t: v[pick] for t, v in m.items()})
            else:
                resampled.append({t: v[rng.integers(0, len(v), len(v))] for t, v in m.items()})
        draws[r] = statistic(*resampled)
    tail = (1 - level) / 2 * 100
    low, high = np.nanpercentile(draws, [tail, 100 - tail])
    return float(low), float(high)


def _arrays(scores: Scores) -> dict[str, np.ndarray]:
    return {t: np.asarray(v, float) for t, v in scores.items()}


@dataclass(frozen=True)
class Aggregate:
    """One method against a baseline over a sweep's tasks."""

    method: str
    baseline: str
    tasks: int
    seeds: int  # the method's seeds per task (the smallest)
    iqm: float
    iqm_ci: tuple[float, float]
    baseline_iqm: float
    baseline_ci: tuple[float, float]
    improvement: float  # P(method > baseline)
    improvement_ci: tuple[float, float]


def compare(method: str, x: Scores, baseline: str, y: Scores, resamples: int = 2000) -> Aggregate:
    """IQMs of both with their 95% bootstrap intervals over seeds, and the probability
    that the method improves on the baseline with its interval."""
    return Aggregate(
        method,
        baseline,
        len([t for t in x if t in y]),
        min(len(v) for v in x.values()),
        pooled_iqm(x),
        seed_bootstrap(pooled_iqm, x, resamples=resamples),
        pooled_iqm(y),
        seed_bootstrap(pooled_iqm, y, resamples=resamples),
        probability_of_improvement(x, y),
        seed_bootstrap(probability_of_improvement, x, y, resamples=resamples),
    )


def tasks_of(tournaments: list[TournamentData]) -> dict[str, dict[str, np.ndarray]]:
    """Per setting, its per-seed scores on each task of a sweep: each round-robin and
    heuristic tournament (the largest of its kind: a grown sweep's latest) and each level
    of the largest disturbance tournament, from the trained role's side (a heuristic
    tournament's role 1: player 0's score negated)."""
    largest: dict[str, TournamentData] = {}
    for t in tournaments:
        if t.kind in TASK_KINDS and len(t.games):
            kept = largest.get(t.kind)
            if kept is None or len(t.games) >= len(kept.games):
                largest[t.kind] = t
    out: dict[str, dict[str, np.ndarray]] = {}
    for kind, t in largest.items():
        role = int(t.config.get("role", 0) or 0) if kind == "heuristic" else 0
        games = t.games.assign(score=(-1.0 if role == 1 else 1.0) * t.games["score"])
        if kind == "disturbance":
            games["task"] = games["stats"].map(lambda s: f"{float(s.get('max_force', 0)):g} N")
        else:
            games["task"] = kind
        who = f"p{role}"
        per_agent = games.groupby([f"{who}_setting", "task", f"{who}_seed"])["score"].mean()
        for (setting, task), seeds in per_agent.groupby(level=[0, 1]):
            out.setdefault(str(setting), {})[str(task)] = seeds.to_numpy()
    return out


TASK_KINDS = ("round-robin", "heuristic", "disturbance")  # tournaments that score agents
