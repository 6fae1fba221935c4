"""A study's result as Markdown: per sweep (one game each) and setting, the first
round-robin's scores (player 0's return per game) and the U tests against the
baseline (or the sweep's first setting) at both units; each setting's critic health and
Stackelberg diagnostics; where a cross-setting tournament was played, each setting's
player 0 against the baseline's player 1 of the same seed, beside the baseline's own
player 0 against that player 1 (paired by seed); where disturbance or heuristic
tournaments were played, each setting's scores there (per game and per seed).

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
from stackarena.reports.health import critic_health, q_over_return_health, solve_health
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


def _tests(groups: dict[str, np.ndarray], seeds: dict[str, np.ndarray], reference: str):
    """Each group against `reference`: the per-game and the per-seed U test."""
    pairs = [(g, reference) for g in sorted(groups) if g != reference and reference in groups]
    by_game = {t.a: t for t in u_table(groups, pairs)}
    by_seed = {t.a: t for t in u_table(seeds, pairs)}
    return by_game, by_seed


def _p(test) -> str:
    return f"{test.p:.3g} ({test.p_holm:.3g})" if test is not None else "—"


def disturbance_rows(data: ReportData) -> pd.DataFrame:
    """The largest disturbance tournament: per setting and strength, the trained player
    0's return per trial and per seed, each setting against the baseline at that strength."""
    t = largest(data, "disturbance")
    if t is None or t.games.empty:
        return pd.DataFrame()
    games = t.games.assign(force=t.games["stats"].map(lambda x: float(x.get("max_force", 0.0))))
    rows = []
    for force, level in games.groupby("force"):
        groups = {s: g["score"].to_numpy() for s, g in level.groupby("p0_setting")}
        means = level.groupby(["p0_setting", "p0_seed"])["score"].mean()
        seeds = {s: means[s].to_numpy() for s in groups}
        by_game, by_seed = _tests(groups, seeds, data.baseline)
        for setting in sorted(groups, key=lambda x: (x != data.baseline, x)):
            x = summarize(groups[setting])
            rows.append({
                "force (N)": f"{force:g}", "setting": setting, "trials": x["n"],
                "mean ± std (per trial)": f"{x['mean']:.1f} ± {x['std']:.1f}",
                "mean ± std (per seed)": f"{seeds[setting].mean():.1f} ± "
                f"{seeds[setting].std(ddof=1):.1f}",
                "median": x["median"], "vs baseline: p per trial (Holm)": _p(by_game.get(setting)),
                "p per seed (Holm)": _p(by_seed.get(setting)), "seeds": len(seeds[setting]),
            })  # fmt: skip
    return pd.DataFrame(rows)


def disturbance_agents(data: ReportData) -> pd.DataFrame:
    """The largest disturbance tournament, per agent: its mean return at each strength
    and how many of its trials lasted the full `max_steps` (survived)."""
    t = largest(data, "disturbance")
    if t is None or t.games.empty:
        return pd.DataFrame()
    games = t.games.assign(force=t.games["stats"].map(lambda x: float(x.get("max_force", 0.0))))
    full = int(t.config.get("max_steps", 0))
    rows = []
    for (setting, seed), agent in games.groupby(["p0_setting", "p0_seed"]):
        row: dict[str, object] = {"setting": setting, "seed": int(seed)}
        for force, level in agent.groupby("force"):
            row[f"mean at {force:g} N"] = float(level["score"].mean())
        survived = agent[agent["length"] >= full]
        per_level = (
            survived.groupby("force").size().reindex(sorted(set(agent["force"])), fill_value=0)
        )
        row[f"trials of {full} steps"] = (
            f"{len(survived)} of {len(agent)} (" + ", ".join(str(int(n)) for n in per_level) + ")"
        )
        row["longest other trial"] = int(agent[agent["length"] < full]["length"].max())
        rows.append(row)
    return pd.DataFrame(rows)


def training_rows(data: ReportData) -> pd.DataFrame:
    """Per setting, the range over runs of each run's mean training score over its last
    10 episodes (the `score_last10` of `platform runs`)."""
    scores = data.metrics[data.metrics["name"] == "episode/score"]
    if scores.empty:
        return pd.DataFrame()
    last = scores.sort_values("step").groupby(["setting", "run_id"])["value"]
    per_run = last.apply(lambda v: float(v.tail(10).mean())).reset_index()
    rows = [
        {"setting": s, "runs": len(g), "last-10 training score, lowest": g["value"].min(),
         "median": g["value"].median(), "highest": g["value"].max()}
        for s, g in per_run.groupby("setting")
    ]  # fmt: skip
    return pd.DataFrame(rows)


def heuristic_rows(data: ReportData) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The largest heuristic tournament, from the trained role's side: per setting its
    score and the game's statistics (fencing: attacks) per game and per seed, each setting
    against the baseline; and the five best agents."""
    t = largest(data, "heuristic")
    if t is None or t.games.empty:
        return pd.DataFrame(), pd.DataFrame()
    role = int(t.config.get("role", 0))
    who = f"p{role}"
    games = t.games.assign(score=(-1.0 if role == 1 else 1.0) * t.games["score"])
    games = games.assign(attacks=games["stats"].map(lambda x: x.get("attacks", np.nan)))
    groups = {s: g["score"].to_numpy() for s, g in games.groupby(f"{who}_setting")}
    agents = games.groupby([f"{who}_setting", f"{who}_seed"])[["score", "attacks"]].mean()
    seeds = {s: agents.loc[s, "score"].to_numpy() for s in groups}
    by_game, by_seed = _tests(groups, seeds, data.baseline)
    rows = []
    for setting in sorted(groups, key=lambda x: (x != data.baseline, x)):
        x = summarize(groups[setting])
        rows.append({
            "setting": setting, "games": x["n"],
            "mean ± std (per game)": f"{x['mean']:.1f} ± {x['std']:.1f}",
            "mean ± std (per seed)": f"{seeds[setting].mean():.1f} ± "
            f"{seeds[setting].std(ddof=1):.1f}",
            "attacks per game": agents.loc[setting, "attacks"].mean(),
            "vs baseline: p per game (Holm)": _p(by_game.get(setting)),
            "p per seed (Holm)": _p(by_seed.get(setting)), "seeds": len(seeds[setting]),
        })  # fmt: skip
    top = agents.reset_index().nlargest(5, "score")
    top.columns = ["setting", "seed", "score per game", "attacks per game"]
    return pd.DataFrame(rows), top


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweeps", nargs="+")
    parser.add_argument("--root", type=Path, default=Path("arena"))
    args = parser.parse_args()
    path = (args.root / "arena.db").resolve()  # read-only: nothing written beside the store
    engine = create_engine(f"sqlite:///file:{path}?mode=ro&immutable=1&uri=true")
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
        shocks = disturbance_rows(data)
        if not shocks.empty:
            markdown(f"Random disturbances, {sweep} (the trained player 0's return):", shocks)
            markdown(f"Random disturbances per agent, {sweep}:", disturbance_agents(data))
        versus_heuristic, top = heuristic_rows(data)
        if not versus_heuristic.empty:
            markdown(f"Against the scripted opponent, {sweep}:", versus_heuristic)
            markdown(f"The five best agents against it, {sweep}:", top)
    for sweep, health, solves, versus in extra:
        data = load_many(engine, [sweep])
        training = training_rows(data)
        if not training.empty:
            markdown(f"Training scores, {sweep}:", training)
        checked, _ = q_over_return_health(data.metrics, data.runs)
        if not checked.empty:
            markdown(f"Final critics against the returns earned (critic-check), {sweep}:",
                     checked)  # fmt: skip
        if not health.empty:
            markdown(f"Critic health, {sweep}:", health)
        if not solves.empty:
            markdown(f"Stackelberg diagnostics, {sweep}:", solves)
        if not versus.empty:
            markdown(f"Against the baseline's player 1, same seed, {sweep}:", versus)


if __name__ == "__main__":
    main()
