"""The aggregate estimators (reports.aggregate) against scipy: the IQM is scipy's 25%
trimmed mean, the probability of improvement each task's Mann–Whitney U over n·m, and
the bootstrap resamples seeds (within each task, or together where every task plays
the same agents)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from stackarena.reports.aggregate import (
    compare,
    iqm,
    pooled_iqm,
    probability_of_improvement,
    seed_bootstrap,
)


@pytest.mark.parametrize("n", [4, 5, 8, 13, 40])
def test_the_iqm_is_scipys_trimmed_mean(n: int) -> None:
    x = np.random.default_rng(n).standard_cauchy(n)
    assert iqm(x) == pytest.approx(stats.trim_mean(x, 0.25))


def test_the_probability_of_improvement_is_the_mean_over_tasks_of_u_over_nm() -> None:
    rng = np.random.default_rng(0)
    x = {"adversary": rng.normal(1, 1, 8), "0 N": np.round(rng.normal(0, 1, 8))}
    y = {"adversary": rng.normal(0, 1, 8), "0 N": np.round(rng.normal(0, 1, 8))}  # ties
    expected = np.mean([
        stats.mannwhitneyu(x[t], y[t], alternative="two-sided").statistic / 64 for t in x
    ])  # fmt: skip
    assert probability_of_improvement(x, y) == pytest.approx(expected)
    assert probability_of_improvement(x, x) == pytest.approx(0.5)


def test_the_seed_bootstrap_resamples_seeds_within_each_task() -> None:
    constant = {"a": np.full(6, 3.0), "b": np.full(6, 7.0)}  # no spread within a task
    low, high = seed_bootstrap(pooled_iqm, constant, resamples=200)
    assert low == high == pooled_iqm(constant)  # pooled across tasks, nothing to resample
    rng = np.random.default_rng(1)
    x = {"t": rng.normal(2, 1, 8)}
    y = {"t": rng.normal(0, 1, 8)}
    found = compare("st", x, "maddpg", y, resamples=500)
    assert found.iqm_ci[0] <= found.iqm <= found.iqm_ci[1]
    assert found.improvement_ci[0] <= found.improvement <= found.improvement_ci[1]
    assert found.improvement > 0.8 and found.tasks == 1 and found.seeds == 8
    again = compare("st", x, "maddpg", y, resamples=500)
    assert again == found  # seeded: the same intervals


def test_seeds_that_play_every_task_are_resampled_together() -> None:
    """The same agents on every task: one seed draw for all tasks. Two tasks that are
    copies of each other then give the interval of one task, not a narrower one."""
    rng = np.random.default_rng(3)
    one = rng.normal(0, 1, 8)
    single = seed_bootstrap(pooled_iqm, {"t": one}, resamples=400)
    copied = seed_bootstrap(pooled_iqm, {"t": one, "u": one.copy()}, resamples=400)
    assert copied == pytest.approx(single)
