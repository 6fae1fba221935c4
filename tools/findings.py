"""What StackArena found, claim by claim of the paper: `docs/results/README.md`, made
from the committed stores (a test makes it again and fails where the page drifts).

    python tools/findings.py [--out docs/results/README.md]

Each row sets one of the paper's claims against one committed sweep: the Stackelberg
term there (the median over runs of the implicit part's norm over the direct part's), the
per-seed difference ST-MADDPG − MADDPG of the scored player's mean score with its 95%
bootstrap interval, the U test's p per seed and per game, and the smallest per-seed
difference the seeds could detect (80% power, two-sided 5%, at the seeds' own spread).
A sweep not in its store yet is listed as such. The paper's numbers are the paper's
(quoted from its text, figures and Table 1); every other number comes from a store.
"""

from __future__ import annotations

import argparse
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from sqlalchemy import Engine, create_engine, select
from sqlalchemy.orm import Session

from stackarena.platform.core.store import Sweep
from stackarena.reports.aggregate import compare
from stackarena.reports.data import ReportData, load_many
from stackarena.reports.health import solve_health
from stackarena.reports.stats import detectable_difference, u_test

RESULTS = Path(__file__).resolve().parent.parent / "docs" / "results"


@dataclass(frozen=True)
class Scores:
    """How one kind of tournament scores the player a claim is about: the games that
    count and, per game, that player's score and agent (setting, seed)."""

    kind: str
    player: int  # 0 or 1: whose agents are compared
    games: Callable[[pd.DataFrame], pd.DataFrame] = lambda g: g

    def of(self, data: ReportData) -> pd.DataFrame | None:
        found = [t for t in data.tournaments if t.kind == self.kind]
        if not found:
            return None
        t = max(found, key=lambda t: len(t.games))  # a grown sweep's latest
        games = self.games(t.games)
        sign = -1.0 if self.player == 1 else 1.0  # a game's score is player 0's
        who = f"p{self.player}"
        return pd.DataFrame(
            {"setting": games[f"{who}_setting"], "seed": games[f"{who}_seed"],
             "score": sign * games["score"]}
        )  # fmt: skip


def at_force(force: float) -> Callable[[pd.DataFrame], pd.DataFrame]:
    return lambda g: g[g["stats"].map(lambda s: float(s.get("max_force", 0.0))) == force]


@dataclass(frozen=True)
class Claim:
    claim: str  # the paper's claim, in a few words
    paper: str  # the paper's number
    root: str  # the committed root under docs/results
    sweep: str
    scores: Scores
    setting: Callable[[str], bool]  # which of the sweep's settings are "ST-MADDPG"
    reading: str  # which learner this sweep ran
    page: str  # the results page that discusses it

    def __post_init__(self) -> None:
        assert self.page.endswith(".md")


def st(prefix: str) -> Callable[[str], bool]:
    return lambda s: s.startswith(prefix)


CARTPOLES = Scores("round-robin", 0)
HOPPER_ADVERSARY = Scores("round-robin", 0)
ATTACKERS = Scores("heuristic", 1)
MEAN = "λ on the mean loss"
SUM = "λ on the summed loss (λ/B), `cg-reference`"
CLAIMS = [
    Claim("Cartpoles: the leader (player 1) beats its follower", "ST 135 v MADDPG 49.8 (mean "
          "per game)", "cartpoles", "cartpoles-symmetric", CARTPOLES, st("st-maddpg"),
          f"{MEAN}, `cg` (the learner first written here), 4 seeds", "cartpoles.md"),
    Claim("Cartpoles: the leader (player 1) beats its follower", "ST 135 v MADDPG 49.8",
          "cartpoles", "cartpoles-healthy-symmetric", CARTPOLES, st("st-maddpg"),
          f"{MEAN}, healthy critic, MINRES ×10, 8 paired seeds", "cartpoles.md"),
    Claim("Cartpoles, player 1 at 30% force: the leader re-balances", "MADDPG: player 1 "
          "significantly worse; ST 4.57", "cartpoles", "cartpoles-force30", CARTPOLES,
          st("st-maddpg"), f"{MEAN}, `cg`, 4 seeds", "cartpoles.md"),
    Claim("Cartpoles, player 1 at 30% force: the leader re-balances", "MADDPG: player 1 "
          "significantly worse; ST 4.57", "cartpoles", "cartpoles-healthy-force30",
          CARTPOLES, st("st-maddpg"), f"{MEAN}, healthy critic, MINRES ×10, 8 paired seeds",
          "cartpoles.md"),
    *(
        Claim("Hopper: the leading hopper is more robust to its trained adversary",
              "ST 5113.6 v MADDPG 1601.6 (p < 0.01)", "hopper", sweep, HOPPER_ADVERSARY,
              st("st-maddpg"), reading, "hopper.md")
        for sweep, reading in [("hopper-machine", f"{MEAN}, `cg`, 8 seeds"),
                               ("hopper-sum-machine", f"{SUM}, 8 seeds")]
    ),
    *(
        Claim(f"Hopper: more robust to random forces of {force:g} N", paper, "hopper", sweep,
              Scores("disturbance", 0, at_force(force)), st("st-maddpg"), reading, "hopper.md")
        for force, paper in [(0.0, "ST 5415.2 v MADDPG 2436.8 (p < 0.05)"),
                             (10.0, "ST 4928.3 v MADDPG 1991.2 (p < 0.05)")]
        for sweep, reading in [("hopper-machine", f"{MEAN}, `cg`, 8 seeds"),
                               ("hopper-sum-machine", f"{SUM}, 8 seeds")]
    ),
    *(
        Claim(f"Fencing: the attackers of {who} score higher against the heuristic "
              "protector than MADDPG's", paper, "fencing", sweep, ATTACKERS,
              st(f"st-maddpg-leader{leader}"), reading, "fencing.md")
        for leader, who, paper in [
            (1, "attacker-led settings (LA1)", "the top two of 70 attackers from LA1 "
             "(λ = 500, 50); the top five all from MADDPG or LA1"),
            (0, "protector-led settings (LA0)", "none of the top five from LA0"),
        ]
        for sweep, reading in [("fencing-machine", f"{MEAN}, `cg`, 4 seeds a λ"),
                               ("fencing-sum-machine", f"{SUM}, 4 seeds a λ")]
    ),
]  # fmt: skip


@dataclass(frozen=True)
class Finding:
    claim: Claim
    ratio: float  # the Stackelberg term: implicit / direct norm (median over ST runs)
    seeds: tuple[int, int]  # ST agents, MADDPG agents
    difference: float  # per seed: mean(ST agents) − mean(MADDPG agents)
    low: float
    high: float
    p_seed: float
    p_game: float
    detectable: float
    improvement: float  # P(a seed of ST-MADDPG scores higher than one of MADDPG)
    improvement_ci: tuple[float, float]
    lambdas: tuple[float, ...]  # the λ values of the ST-MADDPG settings compared

    def verdict(self) -> str:
        if self.p_seed < 0.05:
            side = "ST-MADDPG higher" if self.difference > 0 else "ST-MADDPG lower"
            return f"**{side}**, per seed"
        if self.p_game < 0.05:
            side = "higher" if self.difference > 0 else "lower"
            return f"not shown per seed; ST-MADDPG {side} per game only"
        return "not shown at either unit"


def stored(engine: Engine, sweep: str) -> bool:
    """Whether the store holds `sweep` (a study's later sweeps may not be run yet)."""
    with Session(engine) as session:
        return session.scalar(select(Sweep.id).where(Sweep.name == sweep)) is not None


@functools.cache
def _engine(root: str) -> Engine:
    """A committed root's store, opened immutable: nothing is written beside it."""
    path = RESULTS / root / "arena.db"
    return create_engine(f"sqlite:///file:{path}?mode=ro&immutable=1&uri=true")


@functools.cache
def _loaded(root: str, sweep: str) -> ReportData | None:
    """A sweep's report data, loaded once for every row and note that reads it (None:
    not in its store yet)."""
    engine = _engine(root)
    return load_many(engine, [sweep]) if stored(engine, sweep) else None


def _scored(claim: Claim) -> tuple[ReportData, pd.DataFrame] | None:
    """The claim's sweep and its scored player's games (None: not there yet)."""
    data = _loaded(claim.root, claim.sweep)
    scores = claim.scores.of(data) if data is not None else None
    if data is None or scores is None or scores.empty:
        return None
    return data, scores


def find(claim: Claim) -> Finding | None:
    scored = _scored(claim)
    if scored is None:
        return None
    data, scores = scored
    base = data.baseline
    st_games = scores[scores["setting"].map(claim.setting)]
    base_games = scores[scores["setting"] == base]
    per_agent = scores.groupby(["setting", "seed"])["score"].mean().reset_index()
    x = per_agent[per_agent["setting"].map(claim.setting)]["score"].to_numpy()
    y = per_agent[per_agent["setting"] == base]["score"].to_numpy()
    seed_test = u_test("st", x, "base", y)
    game_test = u_test("st", st_games["score"].to_numpy(), "base", base_games["score"].to_numpy())
    solves, _ = solve_health(data.metrics)
    ratios = solves[solves["setting"].map(claim.setting)] if not solves.empty else solves
    column = "implicit / direct norm"
    ratio = float(ratios[column].median()) if column in ratios and len(ratios) else math.nan
    improves = compare("st", {"t": x}, "base", {"t": y})
    return Finding(
        claim, ratio, (len(x), len(y)), seed_test.mean_difference, seed_test.ci_low,
        seed_test.ci_high, seed_test.p, game_test.p, detectable_difference(x, y),
        improves.improvement, improves.improvement_ci,
        tuple(sorted({float(r.lam) for r in data.runs.itertuples()
                      if claim.setting(r.setting) and r.lam == r.lam})),
    )  # fmt: skip


def top_five(claim: Claim) -> str | None:
    """The sweep's five best agents of the scored player, by mean score: their settings."""
    scored = _scored(claim)
    if scored is None:
        return None
    agents = scored[1].groupby(["setting", "seed"])["score"].mean().nlargest(5)
    named = ", ".join(f"{s} #{int(seed)} ({v:.1f})" for (s, seed), v in agents.items())
    return f"The five best attackers of `{claim.sweep}` (mean score per game): {named}."


def number(value: float) -> str:
    if math.isnan(value):
        return "—"
    return f"{value:.3g}" if abs(value) < 1000 else f"{value:,.0f}"


def share(value: float) -> str:
    return "—" if math.isnan(value) else f"{value:.2%}" if value < 0.01 else f"{value:.1%}"


def page(findings: list[tuple[Claim, Finding | None]], notes: list[str]) -> str:
    lines = [
        "# What StackArena found",
        "",
        "Each of the paper's claims against the sweeps committed here, one row a sweep. Made",
        "by `python tools/findings.py` from the committed stores (do not edit by hand: a",
        "test makes the page again and fails where it differs). **Per seed** is the unit to",
        "trust: each agent's mean score over its games is one value, ST-MADDPG's agents",
        "against MADDPG's (the U test; the interval is a 95% bootstrap interval of the",
        "difference of means). **P(ST > MADDPG)** is the probability that a seed of",
        "ST-MADDPG scores higher than one of MADDPG, ties counting half, with a bootstrap",
        "interval over seeds (as Agarwal et al. 2021 compare RL methods; with 4 seeds a",
        "side a complete separation gives [1.00, 1.00]). **Detectable** is the smallest",
        "per-seed difference these seeds would find with 80% probability (two-sided 5% t",
        "test at the seeds' pooled spread): a difference smaller than that could be there",
        "and not be seen. **Term** is the Stackelberg term's size in training: the median",
        "over ST-MADDPG's runs of the implicit part's norm over the direct part's (at 0.3%",
        "the leader takes MADDPG's step). Scores are the scored player's: player 0 (the",
        "paper's player 1, the hopper) or, on fencing, the attacker.",
        "",
        "| the paper's claim | the paper | this sweep (learner) | term | seeds (ST v MADDPG) "
        "| per seed: ST − MADDPG [95% CI] | P(ST > MADDPG) [95% CI] | p per seed (per game) "
        "| detectable (80%) | verdict |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for claim, f in findings:
        where = f"[`{claim.sweep}`]({claim.page}) ({claim.reading})"
        if f is not None and f.lambdas:
            where = where[:-1] + f"; λ = {', '.join(f'{x:g}' for x in f.lambdas)})"
        if f is None:
            lines.append(f"| {claim.claim} | {claim.paper} | {where} | | | not run yet | | | | |")
            continue
        lines.append(
            f"| {claim.claim} | {claim.paper} | {where} | {share(f.ratio)} | "
            f"{f.seeds[0]} v {f.seeds[1]} | {number(f.difference)} [{number(f.low)}, "
            f"{number(f.high)}] | {f.improvement:.2f} [{f.improvement_ci[0]:.2f}, "
            f"{f.improvement_ci[1]:.2f}] | {f.p_seed:.2g} ({f.p_game:.2g}) | "
            f"{number(f.detectable)} | "
            f"{f.verdict()} |"
        )
    lines += ["", *(f"- {note}" for note in notes)]
    lines += [
        "",
        "Pages: [cartpoles](cartpoles.md), [hopper](hopper.md), [fencing](fencing.md), "
        "[solvers](solvers.md) (the solver ablation: which solver solves the paper's system,",
        "and the critic remedies).",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=RESULTS / "README.md")
    args = parser.parse_args()
    findings = [(claim, find(claim)) for claim in CLAIMS]
    fencing = dict.fromkeys(c.sweep for c in CLAIMS if c.scores is ATTACKERS)
    first = {c.sweep: c for c in CLAIMS if c.scores is ATTACKERS}
    notes = [n for sweep in fencing if (n := top_five(first[sweep]))]
    args.out.write_text(page(findings, notes), encoding="utf-8")
    print(f"wrote {args.out}: {sum(f is not None for _, f in findings)} of {len(findings)} rows")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
