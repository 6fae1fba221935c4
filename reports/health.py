"""What a report says about the learners' health, before any score: the critics that left
the return bound (and from which step), and whether each setting's Stackelberg solve was
a solve — read through the solver registry's `DIAGNOSTICS`, never by a solver's name."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pandas as pd

from stackarena.agents.config import return_bound as bound_of_returns
from stackarena.agents.critic_metrics import FLAG_ABOVE, Q_OVER_RETURN
from stackarena.agents.critic_metrics import METRICS as CHECK_METRICS
from stackarena.agents.solvers import DIAGNOSTICS, LEGACY_NAMES
from stackarena.envs import spec

# The critic's per-update numbers (agents.maddpg): each batch's extreme Q values and the
# shares of Q values and of TD targets outside ±r_max/(1−γ).
CRITIC_METRICS = (
    "update/q_min",
    "update/q_max",
    "update/q_out_of_bound",
    "update/target_out_of_bound",
)
OUTSIDE = 0.10  # a critic whose Q leaves the bound by more than 10% is flagged
WITHIN_SHARE = 0.95  # a setting whose solves meet a `Diagnostic.within` on fewer is flagged


def metric_names() -> list[str]:
    """Every metric a report reads: training curves, critic health, the solves'."""
    return [
        "episode/score",
        "update/critic_loss",
        *CRITIC_METRICS,
        *CHECK_METRICS,
        *(f"update/{d.name}" for d in DIAGNOSTICS),
        *(f"update/{name}" for name in LEGACY_NAMES),
    ]


def with_current_names(metrics: pd.DataFrame) -> pd.DataFrame:
    """Metrics with the names earlier releases stored for cg's stats read as today's."""
    renamed = {f"update/{old}": f"update/{new}" for old, new in LEGACY_NAMES.items()}
    return metrics.assign(name=metrics["name"].replace(renamed))


def return_bound(env_id: str, config: dict) -> float:
    """r_max/(1−γ) of a run (inf where its game declares no per-step bound)."""
    return bound_of_returns(spec(env_id).reward_bound, float(config.get("gamma", 0.99)))


class RunHealth(NamedTuple):
    """One run's critic against its return bound."""

    run_id: int
    bound: float
    worst: float  # the largest |Q| of a batch extreme
    first: int | None  # the first step a batch extreme was past the bound by > OUTSIDE
    q_out: float  # the mean share of Q values outside the bound
    target_out: float  # the mean share of TD targets outside it


def critic_health(
    metrics: pd.DataFrame, runs: pd.DataFrame, env_id: str
) -> tuple[pd.DataFrame, list[str], list[str]]:
    """Per setting, how far its critics went past the return bound; a warning for each
    setting some of whose runs' batch Q left it by more than `OUTSIDE`; and a sentence
    for every such run, with the step it first did."""
    part = metrics[metrics["name"].isin(CRITIC_METRICS)]
    if part.empty or "config" not in runs:
        return pd.DataFrame(), [], []
    bounds = {int(r.id): return_bound(env_id, r.config) for r in runs.itertuples()}
    rows, warnings, notes = [], [], []
    for setting, frame in part.groupby("setting"):
        per_run = [
            health
            for run_id, run in frame.groupby("run_id")
            if (health := _run_health(int(run_id), run, bounds.get(int(run_id), math.inf)))
        ]
        for r in per_run:
            if r.first is not None:
                seed = runs.loc[runs["id"] == r.run_id, "seed_index"]
                which = f"seed {int(seed.iloc[0])}" if not seed.empty else f"run {r.run_id}"
                notes.append(
                    f"{setting} {which}: its critic left the return bound ±{r.bound:g} by more "
                    f"than {OUTSIDE:.0%} from step {r.first} (|Q| up to {r.worst:.4g})."
                )
        if not per_run:
            continue
        bound = per_run[0].bound
        out = [r for r in per_run if r.first is not None]
        if out:
            steps = sorted(int(r.first) for r in out if r.first is not None)
            warnings.append(
                f"Warning, {setting}: the critics of {len(out)} of {len(per_run)} runs left the "
                f"return bound ±{bound:g} by more than {OUTSIDE:.0%} (first from step "
                f"{steps[0]}, the last from step {steps[-1]}; |Q| up to "
                f"{max(r.worst for r in out):.4g}): their Q values, and every gradient taken "
                "through them, are not returns."
            )
        rows.append(
            {
                "setting": setting,
                "runs": len(per_run),
                "critic left the bound (runs)": len(out),
                "return bound": bound,
                "largest |Q| / bound (median over runs)": (
                    float(np.median([r.worst / bound for r in per_run]))
                    if math.isfinite(bound)
                    else np.nan
                ),
                "Q outside (share, mean)": float(np.nanmean([r.q_out for r in per_run])),
                "TD targets outside (share, mean)": float(
                    np.nanmean([r.target_out for r in per_run])
                ),
            }
        )
    return pd.DataFrame(rows), warnings, notes


def _run_health(run_id: int, run: pd.DataFrame, bound: float) -> RunHealth | None:
    """One run's critic metrics against its bound (None: it logged no batch extremes)."""
    by = {n: f.sort_values("step") for n, f in run.groupby("name")}
    low, high = by.get("update/q_min"), by.get("update/q_max")
    if low is None or high is None:
        return None
    worst = max(-float(low["value"].min()), float(high["value"].max()))
    out = pd.concat(
        [
            low[low["value"] < -(1 + OUTSIDE) * bound]["step"],
            high[high["value"] > (1 + OUTSIDE) * bound]["step"],
        ]
    )

    def share(name: str) -> float:
        return float(by[name]["value"].mean()) if name in by else np.nan

    return RunHealth(
        run_id,
        bound,
        worst,
        int(out.min()) if not out.empty else None,
        share("update/q_out_of_bound"),
        share("update/target_out_of_bound"),
    )


def solve_health(metrics: pd.DataFrame) -> tuple[pd.DataFrame, list[str]]:
    """Per Stackelberg setting, each solver diagnostic (a share of updates for 0/1 ones,
    else the median over runs of each run's mean), and a sentence for each setting past
    a diagnostic's threshold."""
    metrics = with_current_names(metrics)
    names = {f"update/{d.name}": d for d in DIAGNOSTICS}
    part = metrics[metrics["name"].isin(names)]
    rows, warnings = [], []
    for setting, frame in part.groupby("setting"):
        if "update/solver_iterations" not in set(frame["name"]) and (
            "update/residual_estimate" not in set(frame["name"])
        ):
            continue
        row: dict[str, object] = {"setting": setting, "runs": int(frame["run_id"].nunique())}
        problems = []
        for name, d in names.items():
            values = frame[frame["name"] == name]
            if values.empty:
                continue
            per_run = values.groupby("run_id")["value"].mean()
            value = float(values["value"].mean()) if d.share else float(per_run.median())
            row[d.label] = value
            if d.spread:
                for q in (0.1, 0.9):
                    row[f"{d.label}, p{q * 100:.0f}"] = float(values["value"].quantile(q))
            if d.flag_above is not None and value > d.flag_above:
                problems.append(f"{d.label} {value:.3g} (above {d.flag_above:g})")
            if d.within is not None:
                label = f"log intervals with {d.label} ≤ {d.within:g}"
                row[label] = within = float((values["value"] <= d.within).mean())
                if within < WITHIN_SHARE:
                    problems.append(f"{label}: {within:.0%} (below {WITHIN_SHARE:.0%})")
        rows.append(row)
        if problems:
            warnings.append(
                f"Warning, {setting}: {'; '.join(problems)}. Where the solve is truncated or "
                "inexact, the leader's update is not the total derivative it names."
            )
    return pd.DataFrame(rows), warnings


def q_over_return_health(
    metrics: pd.DataFrame, runs: pd.DataFrame
) -> tuple[pd.DataFrame, list[str]]:
    """Per setting, the final critics against the returns of the final actors' play
    (`platform critic-check`): the runs checked, the median and largest mean-Q / mean-
    return ratio; a warning for each setting with a run above `FLAG_ABOVE`."""
    part = metrics[metrics["name"].isin(CHECK_METRICS)]
    if part.empty:
        return pd.DataFrame(), []
    rows, warnings = [], []
    for setting, frame in part.groupby("setting"):
        by = frame.pivot_table(index="run_id", columns="name", values="value", aggfunc="last")
        ratio = by[Q_OVER_RETURN].dropna() if Q_OVER_RETURN in by else pd.Series(dtype=float)
        over = ratio[ratio > FLAG_ABOVE]
        rows.append(
            {
                "setting": setting,
                "runs checked": len(by),
                "mean Q (median over runs)": float(by["eval/q_mean"].median()),
                "mean return (median over runs)": float(by["eval/mc_return"].median()),
                "Q / return (median)": float(ratio.median()) if len(ratio) else np.nan,
                "Q / return (largest)": float(ratio.max()) if len(ratio) else np.nan,
                f"runs above {FLAG_ABOVE:g}": len(over),
            }
        )
        if len(over):
            seeds = runs.set_index("id").reindex(over.index)["seed_index"]
            named = ", ".join(f"seed {int(s)}" for s in seeds.dropna())
            warnings.append(
                f"Warning, {setting}: the final critics of {len(over)} of {len(by)} checked runs "
                f"({named}) over-estimate the returns their actors earn: mean Q is up to "
                f"{float(over.max()):.2f}× the mean discounted return (flagged above "
                f"{FLAG_ABOVE:g}×)."
            )
    return pd.DataFrame(rows), warnings
