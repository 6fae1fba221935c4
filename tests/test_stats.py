"""Report statistics against scipy and hand computations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from stackarena.reports.stats import (
    comparisons,
    detectable_difference,
    holm,
    min_two_sided_p,
    summarize,
    u_table,
    u_test,
)


@pytest.mark.parametrize(("n", "m", "ties"), [(5, 6, False), (30, 40, True), (7, 20, False)])
def test_u_test_equals_scipy(n: int, m: int, ties: bool) -> None:
    rng = np.random.default_rng(n)
    x = rng.normal(0.5, 1, n)
    y = rng.normal(0, 1, m)
    if ties:
        x, y = np.round(x), np.round(y)
    t = u_test("x", x, "y", y)
    reference = stats.mannwhitneyu(x, y, alternative="two-sided")  # scipy's own "auto"
    assert t.u == reference.statistic and t.p == pytest.approx(reference.pvalue, rel=1e-12)
    method = "exact" if (n <= 8 or m <= 8) and not ties else "asymptotic"
    assert t.method == method
    assert t.p == stats.mannwhitneyu(x, y, alternative="two-sided", method=method).pvalue
    # Vargha–Delaney A by its definition: P(x > y) + ½ P(x = y)
    greater = (x[:, None] > y[None, :]).mean() + 0.5 * (x[:, None] == y[None, :]).mean()
    assert t.a12 == pytest.approx(greater) and t.cliffs_delta == pytest.approx(2 * greater - 1)
    assert t.ci_low < x.mean() - y.mean() < t.ci_high


def test_holm_against_a_hand_computed_example() -> None:
    # sorted p: 0.01, 0.02, 0.03, 0.04 → ×4, ×3, ×2, ×1 = 0.04, 0.06, 0.06 (monotone), 0.06
    assert holm([0.03, 0.01, 0.04, 0.02]) == pytest.approx([0.06, 0.04, 0.06, 0.06])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])  # monotone: never below 1.0


def test_small_groups_cannot_reach_significance() -> None:
    assert min_two_sided_p(3, 3) == pytest.approx(0.1)
    t = u_test("a", np.array([5.0, 6, 7]), "b", np.array([1.0, 2, 3]))
    assert t.p == pytest.approx(0.1) and not t.can_reach


def test_table_and_summaries() -> None:
    rng = np.random.default_rng(0)
    groups = {s: rng.normal(i, 1, 20) for i, s in enumerate(["maddpg", "st-a", "st-b"])}
    assert comparisons(list(groups)) == [("st-a", "maddpg"), ("st-b", "maddpg"), ("st-a", "st-b")]
    table = u_table(groups, comparisons(list(groups)))
    assert [t.p_holm for t in table] == pytest.approx(holm([t.p for t in table]))
    s = summarize(np.array([-2.0, 0, 0, 3, 5]))
    assert (s["n"], s["mean"], s["median"], s["min"], s["max"]) == (5, 1.2, 0.0, -2.0, 5.0)
    assert (s["win"], s["draw"], s["loss"]) == (0.4, 0.4, 0.2)
    assert summarize(np.array([])) == {"n": 0}


def _brute_force_two_sided_p(x: np.ndarray, y: np.ndarray) -> float:
    """The exact permutation p of U by enumerating every split (independent of scipy)."""
    from itertools import combinations

    pooled = np.concatenate([x, y])
    n = len(x)

    def u(a: np.ndarray, b: np.ndarray) -> float:
        return float((a[:, None] > b[None, :]).sum() + 0.5 * (a[:, None] == b[None, :]).sum())

    mean = n * len(y) / 2
    observed = abs(u(x, y) - mean)
    splits = list(combinations(range(len(pooled)), n))
    extreme = 0
    for idx in splits:
        mask = np.zeros(len(pooled), bool)
        mask[list(idx)] = True
        extreme += abs(u(pooled[mask], pooled[~mask]) - mean) >= observed - 1e-12
    return extreme / len(splits)


def test_small_groups_with_ties_use_the_exact_permutation_p() -> None:
    x, y = np.array([5.0, 6, 6]), np.array([1.0, 1, 3])
    t = u_test("a", x, "b", y)
    # scipy's default falls back on the normal approximation here: p = 0.072 < 0.1, a p
    # that no split of six values can give; the permutation p is the true one.
    assert stats.mannwhitneyu(x, y).pvalue < min_two_sided_p(3, 3)
    assert t.method == "permutation" and t.p == pytest.approx(_brute_force_two_sided_p(x, y))
    assert t.p >= min_two_sided_p(3, 3) and not t.can_reach
    x, y = np.array([1.0, 2, 2, 3, 5]), np.array([2.0, 3, 3, 4, 4, 6])
    assert u_test("a", x, "b", y).p == pytest.approx(_brute_force_two_sided_p(x, y))


def test_edge_cases_give_nan_and_a_note_not_false_certainty() -> None:
    one = u_test("a", np.array([1.0]), "b", np.array([2.0, 3.0, 4.0]))
    assert np.isnan(one.ci_low) and np.isnan(one.ci_high) and "group of one" in one.note
    empty = u_test("a", np.array([]), "b", np.array([2.0, 3.0]))
    assert np.isnan(empty.p) and np.isnan(empty.u) and "empty group" in empty.note
    adjusted = holm([0.01, float("nan"), 0.03])
    assert np.isnan(adjusted[1]) and adjusted[0] == pytest.approx(0.02)
    assert adjusted[2] == pytest.approx(0.03)  # two tests, not three
    assert np.isnan(summarize(np.array([4.0]))["std"])


def test_the_paired_test_is_scipys_wilcoxon_over_the_common_seeds() -> None:
    from stackarena.reports.stats import wilcoxon_table

    rng = np.random.default_rng(5)
    a = {i: float(v) for i, v in enumerate(rng.normal(1.0, 1.0, 8))}
    b = {i: float(v) for i, v in enumerate(rng.normal(0.0, 1.0, 9))}  # seed 8 has no pair
    c = {i: a[i] for i in range(8)}
    tests = wilcoxon_table({"a": a, "b": b, "c": c}, [("a", "b"), ("a", "c")])
    d = np.array([a[i] - b[i] for i in range(8)])
    expected = stats.wilcoxon(d, alternative="two-sided")
    first, same = tests
    assert first.pairs == 8 and first.method == "exact"
    assert first.p == pytest.approx(expected.pvalue) and first.statistic == expected.statistic
    assert first.mean_difference == pytest.approx(d.mean())
    assert first.p_holm == pytest.approx(expected.pvalue)  # the only testable row
    assert same.method == "none" and np.isnan(same.p)  # identical seeds: nothing to test


def test_the_smallest_p_of_large_groups_is_zero_not_an_overflow() -> None:
    from stackarena.reports.stats import min_two_sided_p, u_test

    assert min_two_sided_p(4, 4) == pytest.approx(2 / 70)
    assert min_two_sided_p(1280, 1280) == 0.0  # C(2560, 1280) is past any float
    rng = np.random.default_rng(0)
    t = u_test("a", rng.normal(0, 1, 1280), "b", rng.normal(0, 1, 1280))
    assert t.can_reach and 0 <= t.p <= 1


def test_the_detectable_difference_is_detected_at_the_stated_power() -> None:
    """At the detectable difference a t test of these group sizes rejects 80% of the time
    (simulated, normal groups with the data's pooled spread); for large groups it is the
    normal approximation (z_{0.975} + z_{0.8})·σ·√(2/n)."""
    rng = np.random.default_rng(0)
    x, y = rng.normal(0, 3, 8), rng.normal(1, 3, 8)
    delta = detectable_difference(x, y)
    sd = np.sqrt((x.var(ddof=1) + y.var(ddof=1)) / 2)
    sims = 6000
    a = rng.normal(0, sd, (sims, 8))
    b = rng.normal(delta, sd, (sims, 8))
    rejected = stats.ttest_ind(a, b, axis=1).pvalue < 0.05
    assert rejected.mean() == pytest.approx(0.8, abs=0.015)
    big_x, big_y = rng.normal(0, 1, 4000), rng.normal(0, 1, 4000)
    pooled = np.sqrt((big_x.var(ddof=1) + big_y.var(ddof=1)) / 2)
    normal = (stats.norm.ppf(0.975) + stats.norm.ppf(0.8)) * pooled * np.sqrt(2 / 4000)
    assert detectable_difference(big_x, big_y) == pytest.approx(normal, rel=2e-3)
    assert np.isnan(detectable_difference(x[:1], y)) and detectable_difference([1, 1], [2, 2]) == 0
