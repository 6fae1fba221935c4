"""Ratings from all stored games: Bradley–Terry strengths with ties (Davidson's model),
fitted by maximum likelihood, on the Elo scale, with bootstrap confidence intervals.

A game between agents i and j ends in a win, a draw or a loss for i, with

    P(i wins) = πᵢ / D,   P(draw) = ν √(πᵢ πⱼ) / D,   P(j wins) = πⱼ / D,
    D = πᵢ + πⱼ + ν √(πᵢ πⱼ)

(Davidson 1970; ν = 0 is plain Bradley–Terry). The strengths θ = log π and log ν are
fitted by L-BFGS on the exact gradient, with a weak Gaussian prior on θ (σ = 10) so
that an undefeated agent gets a large finite rating rather than none. A rating is
1500 + (400 / ln 10) θ: a 400-point gap means 10:1 odds of winning, as Elo. Roles that
are not interchangeable (fencing's protector and attacker) are centred separately.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.optimize import minimize

from stackarena.envs.protocol import result

ELO = 400.0 / np.log(10.0)
PRIOR = 1.0 / 10.0**2  # precision of the prior on each θ


@dataclass(frozen=True)
class Fit:
    agents: list[str]
    theta: np.ndarray  # log-strengths, as fitted (before centring)
    log_nu: float  # log of Davidson's draw parameter
    games: int


def _negative_log_likelihood(
    x: np.ndarray, i: np.ndarray, j: np.ndarray, outcome: np.ndarray, n: int
) -> tuple[float, np.ndarray]:
    theta, eta = x[:n], x[n]
    a, b = theta[i], theta[j]
    s = 0.5 * (a + b)
    top = np.maximum(np.maximum(a, b), eta + s)  # log-sum-exp, stably
    ea, eb, et = np.exp(a - top), np.exp(b - top), np.exp(eta + s - top)
    total = ea + eb + et
    log_d = top + np.log(total)
    win, draw, loss = outcome == 1, outcome == 0, outcome == -1
    ll = np.where(win, a, np.where(draw, eta + s, b)) - log_d
    value = -ll.sum() + 0.5 * PRIOR * (theta @ theta)
    # d(−ll)/d(a, b, η) per game
    da = (ea + 0.5 * et) / total - (win + 0.5 * draw)
    db = (eb + 0.5 * et) / total - (loss + 0.5 * draw)
    de = et / total - draw
    grad = np.zeros(n + 1)
    np.add.at(grad, i, da)
    np.add.at(grad, j, db)
    grad[:n] += PRIOR * theta
    grad[n] = de.sum()
    return float(value), grad


def fit(
    first: list[str], second: list[str], outcome: np.ndarray, start: np.ndarray | None = None
) -> Fit:
    """Fit strengths from games `first[k]` vs `second[k]` with outcome +1 (first
    wins), 0 (draw) or −1."""
    agents = sorted(set(first) | set(second))
    index = {a: k for k, a in enumerate(agents)}
    i = np.array([index[a] for a in first])
    j = np.array([index[a] for a in second])
    outcome = np.asarray(outcome, dtype=int)
    n = len(agents)
    if start is not None and len(start) != n + 1:
        raise ValueError(f"start has {len(start)} values for {n} agents and the draw rate")
    x0 = start if start is not None else np.zeros(n + 1)
    if start is None:
        x0[n] = np.log(max(np.mean(outcome == 0), 1e-3))  # a start near the draw rate
    result = minimize(
        _negative_log_likelihood,
        x0,
        args=(i, j, outcome, n),
        jac=True,
        method="L-BFGS-B",
        options={"maxiter": 1000, "gtol": 1e-9},
    )
    return Fit(agents, result.x[:n], float(result.x[n]), len(outcome))


def ratings(
    games: pd.DataFrame,
    groups: dict[str, str] | None = None,
    resamples: int = 200,
    seed: int = 0,
    level: float = 0.95,
) -> pd.DataFrame:
    """One row per agent: games, rating, bootstrap CI (resampling games), from a frame
    with columns `first`, `second`, `score` (the first agent's; the game's result is
    its sign, `protocol.result`, as the game's own outcome).

    `groups` maps agents to a pool (e.g. their role): each pool's ratings are centred on
    1500 on their own; agents not in `groups` share one pool."""
    first, second = games["first"].tolist(), games["second"].tolist()
    outcome = result(games["score"].to_numpy())
    point = fit(first, second, outcome)
    pool = np.array([(groups or {}).get(a, "") for a in point.agents])

    def centred(theta: np.ndarray) -> np.ndarray:
        out = theta.copy()
        for p in set(pool):
            out[pool == p] -= out[pool == p].mean()
        return 1500.0 + ELO * out

    rng = np.random.default_rng(seed)
    index = {a: k for k, a in enumerate(point.agents)}
    draws = []
    for _ in range(resamples):
        pick = rng.integers(0, len(outcome), len(outcome))
        firsts, seconds = [first[k] for k in pick], [second[k] for k in pick]
        present = sorted(set(firsts) | set(seconds))  # the agents `fit` numbers, in its order
        start = np.append(point.theta[[index[a] for a in present]], point.log_nu)
        boot = fit(firsts, seconds, outcome[pick], start)
        theta = np.full(len(point.agents), np.nan)
        for a, t in zip(boot.agents, boot.theta, strict=True):
            theta[index[a]] = t
        missing = np.isnan(theta)  # an agent absent from a resample: its prior mean
        theta[missing] = 0.0
        draws.append(centred(theta))
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(np.array(draws), [tail, 100 - tail], axis=0)
    played = pd.concat([games["first"], games["second"]]).value_counts()
    return pd.DataFrame(
        {
            "agent": point.agents,
            "pool": pool,
            "games": [int(played[a]) for a in point.agents],
            "rating": centred(point.theta),
            "ci95_low": low,
            "ci95_high": high,
        }
    ).sort_values(  # best first; ratings equal to a thousandth of a point (the fit's own
        # precision, which the order of the games can move) by name: one store, one order
        ["pool", "rating", "agent"],
        key=lambda column: -column.round(3) if column.name == "rating" else column,
        ignore_index=True,
    )
