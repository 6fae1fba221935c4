"""A study's result as Markdown: per sweep (one game each) and setting, the first
round-robin's scores (player 0's return per game) and the U tests against the
baseline (or the sweep's first setting) at both units; each setting's critic health and
Stackelberg diagnostics; and, where a cross-setting tournament was played, each
setting's player 0 against the baseline's player 1 of the same seed, beside the
baseline's own player 0 against that player 1 (paired by seed).

    python tools/study_table.py --root ROOT SWEEP [SWEEP ...]

The numbers come from the store through the report's own loaders and tests, so they are
the report's (docs/results/*.md quote them).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats
from sqlalchemy import create_engine

from stackarena.reports.data import ReportData, load_many
from stackarena.reports.health import critic_health, solve_health
from stackarena.reports.stats import per_seed, summarize, u_table, wilcoxon_table


def markdown(title: str, table: pd.DataFrame) -> None:
    print(f"\n{title}\n")
    columns = list(table.columns)
    print("| " + " | ".join(columns) + " |")
    print("|" + " --- |" * len(columns))
    for _, row in table.iterrows():
        cells = [f"{v:.3g}" if isinstance(v, (float, np.floating)) else str(v) for v in row]
        print("| " + " | ".join(cells) + " |")


def largest(data: ReportData, kind: str):
    """The sweep's tournament of `kind` with the most games (a grown sweep's latest)."""
    found = [t for t in data.tournaments if t.kind == kind]
    return max(found, key=lambda t: len(t.games)) if found else None


def round_robin_rows(sweep: str, data: ReportData) -> None:
    rr = largest(data, "round-robin")
    if rr is None or rr.games.empty:
        print(f"| {sweep} | (no round-robin stored) | | | | | | | |")
        return
    games = rr.games
    by_game = {s: g["score"].to_numpy() for s, g in games.groupby("setting")}
    by_seed = {s: g["score"].to_numpy() for s, g in per_seed(games).groupby("setting")}
    # each setting against the baseline (a sweep without one: against its first)
    reference = data.baseline if data.baseline in by_game else sorted(by_game)[0]
    pairs = [(s, reference) for s in sorted(by_game) if s != reference]
    tests = {t.a: t for t in u_table(by_game, pairs)}
    seed_tests = {t.a: t for t in u_table(by_seed, pairs)}
    for setting in sorted(by_game, key=lambda s: (s != reference, s)):
        x = summarize(by_game[setting])
        wdl = f"{x['win']:.0%} / {x['draw']:.0%} / {x['loss']:.0%}"
        g, s = tests.get(setting), seed_tests.get(setting)
        p_game = f"{g.p:.3g} ({g.p_holm:.3g})" if g else "—"
        p_seed = f"{s.p:.3g} ({s.p_holm:.3g})" if s else "—"
        print(f"| {sweep} | {setting} | {x['n']} | {x['mean']:.1f} | {x['median']:.1f} | "
              f"{x['min']:.0f} … {x['max']:.0f} | {wdl} | {p_game} | {p_seed} |")  # fmt: skip


def against_baseline(data: ReportData) -> pd.DataFrame:
    """Each setting's player 0 against the baseline's player 1 of the same seed index
    (cross-setting games), beside the baseline's own player 0 against it (the round-
    robin's same-seed games): per game (U), per seed (U) and paired by seed (Wilcoxon)."""
    base = data.baseline
    cross, rr = largest(data, "cross-setting"), largest(data, "round-robin")
    if cross is None or rr is None:
        return pd.DataFrame()
    own = rr.games[(rr.games["p0_setting"] == base) & (rr.games["p0_seed"] == rr.games["p1_seed"])]
    own_seed = own.groupby("p0_seed")["score"].mean()
    rows = []
    vs = cross.games[(cross.games["p1_setting"] == base) & (cross.games["p0_setting"] != base)]
    for setting, games in vs.groupby("p0_setting"):
        games = games[games["p0_seed"] == games["p1_seed"]]
        seed = games.groupby("p0_seed")["score"].mean()
        (g,) = u_table({"a": games["score"].to_numpy(), "b": own["score"].to_numpy()}, [("a", "b")])
        (s,) = u_table({"a": seed.to_numpy(), "b": own_seed.to_numpy()}, [("a", "b")])
        (w,) = wilcoxon_table({"a": seed.to_dict(), "b": own_seed.to_dict()}, [("a", "b")])
        zero = stats.wilcoxon(seed.to_numpy()) if len(seed) > 1 and seed.any() else None
        rows.append({
            "player 0 from": setting, "games": len(games),
            "mean vs baseline's player 1": games["score"].mean(),
            "baseline's own player 0": own["score"].mean(),
            "per-seed difference (mean)": w.mean_difference,
            "p per game (U)": g.p, "p per seed (U)": s.p, "p paired (Wilcoxon)": w.p,
            "p vs 0, per seed (Wilcoxon)": zero.pvalue if zero is not None else float("nan"),
            "seeds": len(seed),
        })  # fmt: skip
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweeps", nargs="+")
    parser.add_argument("--root", type=Path, default=Path("arena"))
    args = parser.parse_args()
    engine = create_engine(f"sqlite:///{args.root / 'arena.db'}")
    print("| game (sweep) | setting | games | mean | median | range | win / draw / loss "
          "| vs baseline: p per game (Holm) | p per seed (Holm) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    extra = []
    for sweep in args.sweeps:
        data = load_many(engine, [sweep])
        round_robin_rows(sweep, data)
        health, _, _ = critic_health(data.metrics, data.runs, data.sweep["env_id"])
        solves, _ = solve_health(data.metrics)
        extra.append((sweep, health, solves, against_baseline(data)))
    for sweep, health, solves, versus in extra:
        if not health.empty:
            markdown(f"Critic health, {sweep}:", health)
        if not solves.empty:
            markdown(f"Stackelberg diagnostics, {sweep}:", solves)
        if not versus.empty:
            markdown(f"Against the baseline's player 1, same seed, {sweep}:", versus)


if __name__ == "__main__":
    main()
