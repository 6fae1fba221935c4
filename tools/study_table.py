"""A study's result as Markdown: per sweep (one game each) and setting, the first
round-robin's scores (player 0's return per game) and the U tests against the
baseline (or the sweep's first setting) at both units; then each ST setting's
Stackelberg diagnostics.

    python tools/study_table.py --root ROOT SWEEP [SWEEP ...]

The numbers come from the store through the report's own loaders and tests, so they are
the report's (docs/results/*.md quote them).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from sqlalchemy import create_engine

from stackarena.reports.data import load_many
from stackarena.reports.health import solve_health
from stackarena.reports.stats import per_seed, summarize, u_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweeps", nargs="+")
    parser.add_argument("--root", type=Path, default=Path("arena"))
    args = parser.parse_args()
    engine = create_engine(f"sqlite:///{args.root / 'arena.db'}")
    print("| game (sweep) | setting | games | mean | median | range | win / draw / loss "
          "| vs baseline: p per game (Holm) | p per seed (Holm) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    diagnostics = []
    for sweep in args.sweeps:
        data = load_many(engine, [sweep])
        rr = next((t for t in data.tournaments if t.kind == "round-robin"), None)
        if rr is None or rr.games.empty:
            print(f"| {sweep} | (no round-robin stored) | | | | | | | |")
            continue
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
        table, _ = solve_health(data.metrics)
        if not table.empty:
            diagnostics.append((sweep, table))
    for sweep, table in diagnostics:
        print(f"\nStackelberg diagnostics, {sweep}:\n")
        columns = list(table.columns)
        print("| " + " | ".join(columns) + " |")
        print("|" + " --- |" * len(columns))
        for _, row in table.iterrows():
            cells = [f"{v:.3g}" if isinstance(v, (float, np.floating)) else str(v) for v in row]
            print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
