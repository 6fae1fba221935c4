"""Report statistics against scipy and hand computations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from stackarena.reports.stats import (
    comparisons,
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
