"""A sweep's figures as PNG files, for the pages of docs/results: the score distributions
of its largest round-robin (`scores-NAME.png`), its training curves
(`training-NAME.png`), its critic's health (`critic-NAME.png`) and its Stackelberg
diagnostics (`diagnostics-NAME.png`), drawn by the report's own figure code.

    python tools/sweep_figures.py --root ROOT --out DIR SWEEP NAME

The numbers come from the store through the report's loaders, so they are the report's.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sqlalchemy import create_engine

from stackarena.reports import figures
from stackarena.reports.data import load_many
from stackarena.reports.health import with_current_names

CURVES = {
    "training": (["episode/score", "update/critic_loss"],
                 "Training: player 0's episode return and the critic's TD loss"),
    "critic": (["update/q_min", "update/q_max", "update/target_out_of_bound"],
               "Critic health: each log interval's extreme Q values"),
    "diagnostics": (["update/truncated", "update/residual_own", "update/residual_true",
                     "update/implicit_ratio"],
                    "The Stackelberg solve: truncation, residuals, implicit/direct"),
}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweep")
    parser.add_argument("name", help="the files' suffix: scores-NAME.png, …")
    parser.add_argument("--root", type=Path, default=Path("arena"))
    parser.add_argument("--out", type=Path, default=Path("."))
    args = parser.parse_args()
    engine = create_engine(f"sqlite:///{args.root / 'arena.db'}")
    data = load_many(engine, [args.sweep])
    written = []
    rounds = [t for t in data.tournaments if t.kind == "round-robin" and not t.games.empty]
    if rounds:
        rr = max(rounds, key=lambda t: len(t.games))
        title = f"{args.sweep}, round-robin ({len(rr.games)} games): player 0's score"
        written.append(("scores", figures.score_distributions(rr.games, title)))
    metrics = with_current_names(data.metrics)
    for kind, (names, title) in CURVES.items():
        figure = figures.training_curves(metrics, names, f"{args.sweep}: {title}")
        if figure is not None:
            written.append((kind, figure))
    args.out.mkdir(parents=True, exist_ok=True)
    for kind, figure in written:
        path = args.out / f"{kind}-{args.name}.png"
        figure.savefig(path, dpi=110)
        print(path)


if __name__ == "__main__":
    main()
