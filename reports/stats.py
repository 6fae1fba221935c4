"""Statistics of tournament scores: summaries and Mann-Whitney U tables.

Everything takes plain arrays or a pandas frame of games; nothing reads the store.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats


def summarize(scores: np.ndarray) -> dict[str, float]:
    """n, mean, std, median, IQR, min, max and win/draw/loss rates of player 0's scores."""
    x = np.asarray(scores, dtype=float)
    if len(x) == 0:
        return {"n": 0}
    q1, q3 = np.percentile(x, [25, 75])
    return {
        "n": len(x),
        "mean": float(x.mean()),
        "std": float(x.std(ddof=1)) if len(x) > 1 else 0.0,
        "median": float(np.median(x)),
        "iqr": float(q3 - q1),
        "min": float(x.min()),
        "max": float(x.max()),
        "win": float((x > 0).mean()),
        "draw": float((x == 0).mean()),
        "loss": float((x < 0).mean()),
    }


def scipy_method(x: np.ndarray, y: np.ndarray) -> str:
    """The method `scipy.stats.mannwhitneyu(method="auto")` picks for x and y."""
    ties = len(np.unique(np.concatenate([x, y]))) < len(x) + len(y)
    return "asymptotic" if (len(x) > 8 and len(y) > 8) or ties else "exact"


def min_two_sided_p(n: int, m: int) -> float:
    """The smallest two-sided p the exact U test can give for group sizes n and m."""
    return min(1.0, 2.0 / math.comb(n + m, n))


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
    method: str  # exact or asymptotic, as scipy ran it
    a12: float  # Vargha–Delaney A = U / (n·m): P(a > b) + ½ P(a = b)
    cliffs_delta: float  # 2A − 1
    ci_low: float  # bootstrap CI of mean(a) − mean(b)
    ci_high: float
    p_holm: float = float("nan")
    can_reach: bool = True  # whether the group sizes can reach p < alpha at all


def u_test(
    a: str,
    x: np.ndarray,
    b: str,
    y: np.ndarray,
    alpha: float = 0.05,
    seed: int = 0,
    resamples: int = 2000,
) -> UTest:
    x, y = np.asarray(x, float), np.asarray(y, float)
    method = scipy_method(x, y)
    result = stats.mannwhitneyu(x, y, alternative="two-sided", method=method)
    u = float(result.statistic)
    a12 = u / (len(x) * len(y))
    low, high = bootstrap_mean_difference(x, y, seed=seed, resamples=resamples)
    return UTest(
        a,
        b,
        len(x),
        len(y),
        float(x.mean()),
        float(y.mean()),
        u,
        float(result.pvalue),
        method,
        a12,
        2 * a12 - 1,
        low,
        high,
        can_reach=min_two_sided_p(len(x), len(y)) < alpha,
    )


def bootstrap_mean_difference(
    x: np.ndarray, y: np.ndarray, seed: int = 0, resamples: int = 2000, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap CI of mean(x) − mean(y), resampling each group."""
    rng = np.random.default_rng(seed)
    bx = rng.choice(x, (resamples, len(x))).mean(axis=1)
    by = rng.choice(y, (resamples, len(y))).mean(axis=1)
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(bx - by, [tail, 100 - tail])
    return float(low), float(high)


def holm(pvalues: list[float]) -> list[float]:
    """Holm–Bonferroni adjusted p-values, in the input order."""
    m = len(pvalues)
    order = np.argsort(pvalues, kind="stable")
    adjusted = np.empty(m)
    running = 0.0
    for rank, index in enumerate(order):
        running = max(running, (m - rank) * pvalues[index])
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
