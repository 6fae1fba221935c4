"""Statistics of tournament scores: summaries and Mann-Whitney U tables.

Everything takes plain arrays or a pandas frame of games; nothing reads the store.
Where a number cannot be known (a group of one has no spread, an empty group no test),
it is NaN with a note, never a number that looks certain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import optimize, stats

from stackarena.envs.protocol import result

NAN = float("nan")
# Up to this many ways to split the two groups, a test with ties enumerates them all
# (exact permutation distribution) instead of using the normal approximation.
EXACT_PERMUTATIONS = 50_000


def summarize(scores: np.ndarray) -> dict[str, float]:
    """n, mean, std, median, IQR, min, max and win/draw/loss rates of the scores (a
    result is the score's sign, `protocol.result`, as the game's outcome; std is NaN
    for one score: a single value has no spread)."""
    x = np.asarray(scores, dtype=float)
    if len(x) == 0:
        return {"n": 0}
    q1, q3 = np.percentile(x, [25, 75])
    won = result(x)
    return {
        "n": len(x),
        "mean": float(x.mean()),
        "std": float(x.std(ddof=1)) if len(x) > 1 else NAN,
        "median": float(np.median(x)),
        "iqr": float(q3 - q1),
        "min": float(x.min()),
        "max": float(x.max()),
        "win": float((won == 1).mean()),
        "draw": float((won == 0).mean()),
        "loss": float((won == -1).mean()),
    }


def scipy_method(x: np.ndarray, y: np.ndarray) -> str:
    """The method `scipy.stats.mannwhitneyu(method="auto")` picks for x and y."""
    ties = len(np.unique(np.concatenate([x, y]))) < len(x) + len(y)
    return "asymptotic" if (len(x) > 8 and len(y) > 8) or ties else "exact"


def min_two_sided_p(n: int, m: int) -> float:
    """The smallest two-sided p the exact U test can give for group sizes n and m."""
    if n == 0 or m == 0:
        return 1.0
    splits = math.comb(n + m, n)
    return min(1.0, 2.0 / splits) if splits < 10**300 else 0.0  # (past a float: 0)


@dataclass(frozen=True)
class UTest:
    a: str
    b: str
    n_a: int
    n_b: int
    mean_a: float
    mean_b: float
    u: float  # U statistic of a
    p: float  # two-sided
    method: str  # how p was computed: exact, permutation (exact, with ties) or asymptotic
    a12: float  # Vargha–Delaney A = U / (n·m): P(a > b) + ½ P(a = b)
    cliffs_delta: float  # 2A − 1
    ci_low: float  # bootstrap CI of mean(a) − mean(b); NaN where a group has one value
    ci_high: float
    p_holm: float = NAN
    can_reach: bool = True  # whether the group sizes can reach p < alpha at all
    note: str = ""  # why a number is NaN or approximate

    @property
    def mean_difference(self) -> float:
        return self.mean_a - self.mean_b


def u_test(
    a: str,
    x: np.ndarray,
    b: str,
    y: np.ndarray,
    alpha: float = 0.05,
    seed: int = 0,
    resamples: int = 2000,
) -> UTest:
    """Two-sided Mann-Whitney U test of x against y, with effect sizes and a CI.

    Without ties, p is scipy's (exact for small groups, asymptotic for large ones). With
    ties in small groups, where scipy falls back on the normal approximation (which can
    print p < 0.05 where no split of the data could), p is the exact permutation p of
    the same statistic, enumerating every split."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    n, m = len(x), len(y)
    if n == 0 or m == 0:
        return UTest(
            a, b, n, m, _mean(x), _mean(y), NAN, NAN, "none", NAN, NAN, NAN, NAN,
            can_reach=False, note="an empty group: no test",
        )  # fmt: skip
    method = scipy_method(x, y)
    note = ""
    if method == "asymptotic" and min(n, m) >= 2 and math.comb(n + m, n) <= EXACT_PERMUTATIONS:
        result = stats.mannwhitneyu(
            x, y, alternative="two-sided", method=stats.PermutationMethod(n_resamples=np.inf)
        )
        method = "permutation"
    else:
        result = stats.mannwhitneyu(x, y, alternative="two-sided", method=method)
    u = float(result.statistic)
    a12 = u / (n * m)
    low, high = bootstrap_mean_difference(x, y, seed=seed, resamples=resamples)
    if n < 2 or m < 2:
        note = "a group of one: no confidence interval"
    return UTest(
        a,
        b,
        n,
        m,
        float(x.mean()),
        float(y.mean()),
        u,
        float(result.pvalue),
        method,
        a12,
        2 * a12 - 1,
        low,
        high,
        can_reach=min_two_sided_p(n, m) < alpha,
        note=note,
    )


def _mean(x: np.ndarray) -> float:
    return float(x.mean()) if len(x) else NAN


def bootstrap_mean_difference(
    x: np.ndarray, y: np.ndarray, seed: int = 0, resamples: int = 2000, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap CI of mean(x) − mean(y), resampling each group; NaN where a
    group has fewer than two values (resampling one value says nothing of its spread)."""
    if len(x) < 2 or len(y) < 2:
        return NAN, NAN
    rng = np.random.default_rng(seed)
    bx = rng.choice(x, (resamples, len(x))).mean(axis=1)
    by = rng.choice(y, (resamples, len(y))).mean(axis=1)
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(bx - by, [tail, 100 - tail])
    return float(low), float(high)


def detectable_difference(
    x: np.ndarray, y: np.ndarray, power: float = 0.8, alpha: float = 0.05
) -> float:
    """The smallest |mean(x) − mean(y)| that a two-sided two-sample t test of these group
    sizes detects with probability `power` at level `alpha`, where both groups spread as
    their pooled standard deviation does (the noncentral t, solved exactly): how large an
    effect the seeds could have seen. NaN where a group has fewer than two values."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    n, m = len(x), len(y)
    if n < 2 or m < 2:
        return NAN
    df = n + m - 2
    sd = math.sqrt(((n - 1) * x.var(ddof=1) + (m - 1) * y.var(ddof=1)) / df)
    if sd == 0:
        return 0.0
    scale = sd * math.sqrt(1 / n + 1 / m)
    critical = stats.t.ppf(1 - alpha / 2, df)

    def missed(delta: float) -> float:
        ncp = delta / scale
        return stats.nct.sf(critical, df, ncp) + stats.nct.cdf(-critical, df, ncp) - power

    high = scale
    while missed(high) < 0:
        high *= 2
    return float(optimize.brentq(missed, 0.0, high, xtol=1e-10 * scale))


def holm(pvalues: list[float]) -> list[float]:
    """Holm–Bonferroni adjusted p-values, in the input order; a NaN p stays NaN and is
    not counted among the tests."""
    p = np.asarray(pvalues, dtype=float)
    adjusted = np.full(len(p), np.nan)
    valid = np.flatnonzero(~np.isnan(p))
    m = len(valid)
    order = valid[np.argsort(p[valid], kind="stable")]
    running = 0.0
    for rank, index in enumerate(order):
        running = max(running, (m - rank) * p[index])
        adjusted[index] = min(1.0, running)
    return adjusted.tolist()


def u_table(
    groups: dict[str, np.ndarray], pairs: list[tuple[str, str]], alpha: float = 0.05, seed: int = 0
) -> list[UTest]:
    """One U test per pair, with Holm-corrected p over the table."""
    tests = [
        u_test(a, groups[a], b, groups[b], alpha, seed)
        for a, b in pairs
        if len(groups.get(a, ())) and len(groups.get(b, ()))
    ]
    adjusted = holm([t.p for t in tests])
    return [UTest(**{**t.__dict__, "p_holm": p}) for t, p in zip(tests, adjusted, strict=True)]


def comparisons(settings: list[str], baseline: str = "maddpg") -> list[tuple[str, str]]:
    """Each setting against the baseline, then the other settings against each other."""
    others = [s for s in settings if s != baseline]
    pairs = [(s, baseline) for s in others] if baseline in settings else []
    pairs += [(a, b) for i, a in enumerate(others) for b in others[i + 1 :]]
    return pairs


def per_seed(games: pd.DataFrame, agent_column: str = "p0") -> pd.DataFrame:
    """Each agent's mean score over its games: the per-seed unit of analysis."""
    return games.groupby(["setting", agent_column], as_index=False)["score"].mean()


@dataclass(frozen=True)
class PairedTest:
    """Two-sided Wilcoxon signed-rank test of a − b over seed pairs (seed index i of `a`
    against seed index i of `b`: runs that started from the same networks and data)."""

    a: str
    b: str
    pairs: int
    mean_difference: float  # mean over the pairs of a − b
    statistic: float  # scipy's W (the smaller signed-rank sum)
    p: float
    method: str  # exact or asymptotic (scipy's choice), or none
    p_holm: float = NAN


def wilcoxon_table(
    groups: dict[str, dict[int, float]], pairs: list[tuple[str, str]]
) -> list[PairedTest]:
    """One paired test per (a, b) over the seed indices both have, Holm over the table."""
    tests = []
    for a, b in pairs:
        common = sorted(set(groups.get(a, {})) & set(groups.get(b, {})))
        if not common:
            continue
        d = np.array([groups[a][i] - groups[b][i] for i in common], float)
        if len(d) < 2 or not np.any(d != 0):
            tests.append(PairedTest(a, b, len(d), float(d.mean()), NAN, NAN, "none"))
            continue
        result = stats.wilcoxon(d, alternative="two-sided")
        method = "exact" if len(d) <= 50 and np.all(d != 0) else "asymptotic"
        w, p = float(result.statistic), float(result.pvalue)
        tests.append(PairedTest(a, b, len(d), float(d.mean()), w, p, method))
    adjusted = holm([t.p for t in tests if not math.isnan(t.p)])
    it = iter(adjusted)
    return [
        PairedTest(**{**t.__dict__, "p_holm": NAN if math.isnan(t.p) else next(it)}) for t in tests
    ]
