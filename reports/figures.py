"""The report's figures (matplotlib, Agg): each takes frames, returns a Figure."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from scipy import stats

from stackarena.agents.solvers import DIAGNOSTICS

# A study's report holds dozens of figures at once, every one closed once written
# (`build.write_report`): not the leak pyplot's warning guards against.
matplotlib.rcParams["figure.max_open_warning"] = 0


def score_distributions(games: pd.DataFrame, title: str, sign: float = 1.0) -> Figure:
    """Player scores per setting, as the paper's cartpoles figure: every game as a dot,
    the box of the middle half, the mean (diamond) and the extremes labelled."""
    settings = sorted(games["setting"].unique())
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(settings)), 4.2))
    rng = np.random.default_rng(0)
    for i, setting in enumerate(settings):
        scores = sign * games.loc[games["setting"] == setting, "score"].to_numpy()
        ax.boxplot(scores, positions=[i], widths=0.5, showfliers=False)
        ax.scatter(i + rng.uniform(-0.18, 0.18, len(scores)), scores, s=6, alpha=0.35)
        ax.scatter([i], [scores.mean()], marker="D", color="black", zorder=3)
        ax.annotate(
            f"mean {scores.mean():.1f}\n[{scores.min():.0f}, {scores.max():.0f}]",
            (i, scores.max()),
            textcoords="offset points",
            xytext=(0, 6),
            ha="center",
            fontsize=7,
        )
    ax.axhline(0, color="grey", lw=0.6)
    low, high = ax.get_ylim()
    ax.set_ylim(low, high + 0.18 * (high - low))  # room for the labels above the tallest box
    ax.set_xticks(range(len(settings)), settings, rotation=20, ha="right", fontsize=8)
    ax.set_xlabel("setting")
    ax.set_ylabel("trained player's score (return per game)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def headline(
    games: pd.DataFrame, role: int = 0, role_name: str = "player 0", resamples: int = 2000
) -> Figure:
    """The report's first figure, from the trained `role`'s side (its score: player 0's,
    or its negative for player 1 in a zero-sum game): per setting, each agent's mean score
    (its games' mean: the per-seed unit) as a point and the bootstrap 95% CI of the
    setting's mean over its agents as a bar; the axis spans those, every game a faint
    strip behind that does not set the range."""
    sign = -1.0 if role == 1 else 1.0
    setting_of, agent_of = f"p{role}_setting", f"p{role}"
    column = setting_of if setting_of in games and games[setting_of].notna().all() else "setting"
    settings = sorted(games[column].unique())
    fig, ax = plt.subplots(figsize=(max(7.0, 1.4 * len(settings)), 3.8))
    rng = np.random.default_rng(0)
    shown: list[float] = []
    for i, setting in enumerate(settings):
        part = games[games[column] == setting]
        scores = sign * part["score"]
        ax.scatter(i + rng.uniform(-0.3, 0.3, len(part)), scores, s=3, alpha=0.08,
                   color="grey", clip_on=True)  # fmt: skip
        means = (sign * part.groupby(agent_of)["score"].mean()).to_numpy()
        ax.scatter(i + rng.uniform(-0.08, 0.08, len(means)), means, s=22, zorder=3)
        shown += list(means)
        if len(means) > 1:
            boot = rng.choice(means, (resamples, len(means))).mean(axis=1)
            low, high = np.percentile(boot, [2.5, 97.5])
            mean = means.mean()
            ax.errorbar([i + 0.22], [mean], yerr=[[mean - low], [high - mean]], fmt="D",
                        color="black", capsize=4, zorder=4)  # fmt: skip
            shown += [low, high]
    if shown:
        low, high = min(shown), max(shown)
        pad = 0.15 * (high - low) if high > low else max(1.0, abs(high) * 0.1)
        ax.set_ylim(low - pad, high + pad)
    ax.axhline(0, color="grey", lw=0.6)
    ax.set_xticks(range(len(settings)), settings, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel(f"{role_name}'s score (return per game)")
    ax.set_title(f"{role_name.capitalize()}'s score by setting: per-seed means (points), "
                 "95% CI (bars), games (grey, clipped to the range)", fontsize=9)  # fmt: skip
    fig.tight_layout()
    return fig


def score_against(
    per_agent: pd.DataFrame, stat: str, label: str, title: str, top: int = 5
) -> Figure:
    """Each trained agent's average score against its average of a game statistic
    (`stat`, a column; `label`: what it measures), per setting, agent ids printed and the
    `top` best highlighted (with fencing's attacks: the paper's aggressiveness figure)."""
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    best = set(per_agent.nlargest(top, "score")["agent"])
    for setting, frame in per_agent.groupby("setting"):
        ax.scatter(frame[stat], frame["score"], label=setting, s=28)
        for row in frame.itertuples():
            ax.annotate(
                f"#{row.seed_index}",
                (getattr(row, stat), row.score),
                fontsize=7,
                xytext=(3, 3),
                textcoords="offset points",
                weight="bold" if row.agent in best else "normal",
            )
    tops = per_agent[per_agent["agent"].isin(best)]
    ax.scatter(
        tops[stat],
        tops["score"],
        s=140,
        facecolors="none",
        edgecolors="black",
        label=f"top {top}",
    )
    ax.axhline(0, color="grey", lw=0.6)
    ax.set_xlabel(label)
    ax.set_ylabel("average score against the opponent (return per game)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


# What each stored metric is, as a quantity with its unit, for axis labels.
QUANTITIES = {
    "episode/score": ("player 0's episode return", "return per episode"),
    "update/critic_loss": ("critic TD loss", "mean squared TD error"),
    "update/actor_objective": ("the actors' objective J = Q(s, μ0, μ1)", "Q at their actions"),
    "update/implicit_ratio": ("implicit / direct part", "norm ratio"),
    "update/q_min": ("smallest Q of a batch", "Q (the interval's minimum)"),
    "update/q_max": ("largest Q of a batch", "Q (the interval's maximum)"),
    "update/target_out_of_bound": ("TD targets outside the bound", "share of targets"),
    **{f"update/{d.name}": (d.label, "share of updates" if d.share else d.label)
       for d in DIAGNOSTICS},
}  # fmt: skip
LOG_SCALE = ("update/residual_estimate", "update/residual_own", "update/residual_true",
             "update/critic_loss")  # fmt: skip


def mean_interval(std: pd.Series, count: pd.Series, level: float = 0.95) -> pd.Series:
    """Half-width of the `level` t interval of a mean of `count` values spread `std`
    (0 where fewer than two values: no spread to say)."""
    n = count.to_numpy(dtype=float)
    t = stats.t.ppf(0.5 + level / 2, np.maximum(n - 1, 1))
    half = np.where(n > 1, t * std.to_numpy(dtype=float) / np.sqrt(np.maximum(n, 1)), 0.0)
    return pd.Series(np.nan_to_num(half), index=std.index)


def training_curves(metrics: pd.DataFrame, names: list[str], title: str) -> Figure | None:
    """Mean over a setting's runs of each metric against env steps; band: the 95%
    interval of that mean across the runs (Student's t, where two or more runs report the
    step)."""
    rows = metrics[metrics["name"].isin(names)]
    if rows.empty:
        return None
    names = [n for n in names if n in set(rows["name"])]
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.4), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        part = rows[rows["name"] == name].copy()
        if name == "episode/score":  # bin episode ends so runs align on a common grid
            edges = np.linspace(0, part["step"].max(), 21)
            part["step"] = edges[np.clip(np.digitize(part["step"], edges), 1, 20)].astype(int)
        per_run = part.groupby(["setting", "run_id", "step"], as_index=False)["value"].mean()
        for setting, frame in per_run.groupby("setting"):
            curve = frame.groupby("step")["value"].agg(["mean", "std", "count"])
            ax.plot(curve.index, curve["mean"], label=setting, lw=1.2)
            half = mean_interval(curve["std"], curve["count"])
            ax.fill_between(curve.index, curve["mean"] - half, curve["mean"] + half, alpha=0.15)
        quantity, unit = QUANTITIES.get(name, (name, ""))
        ax.set_title(quantity, fontsize=9)
        ax.set_xlabel("env steps")
        ax.set_ylabel(unit or quantity, fontsize=8)
        if name in LOG_SCALE and (part["value"] > 0).all():
            ax.set_yscale("log")
    axes[0][-1].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def ratings_plot(table: pd.DataFrame, title: str) -> Figure:
    """Each trained agent's rating with its 95% CI, grouped by setting (and pool)."""
    rows = table.dropna(subset=["setting"]).sort_values(["pool", "setting", "rating"])
    groups = list(dict.fromkeys(zip(rows["pool"], rows["setting"], strict=True)))
    fig, ax = plt.subplots(figsize=(max(5.0, 1.5 * len(groups)), 4.2))
    for x, (pool, setting) in enumerate(groups):
        part = rows[(rows["pool"] == pool) & (rows["setting"] == setting)]
        offsets = np.linspace(-0.25, 0.25, len(part)) if len(part) > 1 else np.zeros(1)
        # the bootstrap's percentile interval, drawn as it is: with few games it need not
        # hold the fitted rating (an agent that won its one game), so no error bar
        dots = ax.plot(x + offsets, part["rating"], "o", ms=4)[0]
        ax.vlines(x + offsets, part["ci95_low"], part["ci95_high"], lw=0.8,
                  color=dots.get_color())  # fmt: skip
    labels = [f"{s}\n({p})" if p else s for p, s in groups]
    ax.set_xticks(range(len(groups)), labels, rotation=20, ha="right", fontsize=8)
    ax.axhline(1500, color="grey", lw=0.6)
    ax.set_xlabel("setting (one dot per trained agent)")
    ax.set_ylabel("rating (Elo scale; bars: bootstrap 95% CI)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def matrix(
    values: pd.DataFrame, title: str, xlabel: str, ylabel: str, label: str, diverging: bool = True
) -> Figure:
    """A heat map of `values` (rows × columns), each cell annotated when few enough."""
    n_rows, n_cols = values.shape
    fig, ax = plt.subplots(figsize=(min(12.0, 2.5 + 0.45 * n_cols), min(11.0, 2.0 + 0.4 * n_rows)))
    data = values.to_numpy(dtype=float)
    bound = np.nanmax(np.abs(data)) if np.isfinite(data).any() else 1.0
    image = ax.imshow(
        data,
        cmap="RdBu" if diverging else "viridis",
        vmin=-bound if diverging else None,
        vmax=bound if diverging else None,
        aspect="auto",
    )
    ax.set_xticks(
        range(n_cols), [str(c) for c in values.columns], rotation=45, ha="right", fontsize=7
    )
    ax.set_yticks(range(n_rows), [str(r) for r in values.index], fontsize=7)
    if n_rows * n_cols <= 144:
        for r in range(n_rows):
            for c in range(n_cols):
                if np.isfinite(data[r, c]):
                    ax.text(c, r, f"{data[r, c]:.0f}", ha="center", va="center", fontsize=6)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    fig.colorbar(image, ax=ax, label=label)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def probe_figure(spectra: list, rows: list, title: str) -> Figure:
    """`platform probe`: the follower's Hessian spectrum per batch (against −λ), and each
    solver's cosine with the exact solves of its own system and of H + λI."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    for s in spectra:
        left.plot(np.arange(len(s.eigenvalues)), np.sort(s.eigenvalues), lw=1,
                  label=f"batch {s.batch}")  # fmt: skip
    if spectra:
        left.axhline(-spectra[0].lam, color="k", ls="--", lw=0.8, label="−λ")
    left.set_yscale("symlog", linthresh=1e-3)
    left.set_xlabel("eigenvalue index (sorted)")
    left.set_ylabel("eigenvalue of H (symlog)")
    left.set_title("Follower's Hessian of its loss", fontsize=9)
    left.legend(fontsize=7)
    names = list(dict.fromkeys(r.solver for r in rows))
    x = np.arange(len(names))
    for offset, field, label in ((-0.2, "cosine_own", "own system"),
                                 (0.2, "cosine_true", "H + λI")):  # fmt: skip
        values = [np.mean([getattr(r, field) for r in rows if r.solver == n]) for n in names]
        right.bar(x + offset, values, width=0.4, label=label)
    right.set_xticks(x, names, fontsize=8)
    right.set_ylim(-1.05, 1.05)
    right.axhline(0, color="k", lw=0.5)
    right.set_ylabel("cosine with the exact solve (mean over batches)")
    right.set_title("Each solver's x", fontsize=9)
    right.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def improvement_plot(rows: list[dict]) -> Figure:
    """Each setting's probability of improving on its sweep's baseline (a point) with its
    bootstrap 95% interval over seeds (a bar), one line a sweep and setting; 0.5: neither
    tends to score higher."""
    fig, ax = plt.subplots(figsize=(10.0, 0.45 * len(rows) + 1.3))
    for i, row in enumerate(rows):
        low, high = row["ci"]
        ax.errorbar([row["p"]], [i], xerr=[[row["p"] - low], [high - row["p"]]], fmt="o",
                    color="black", capsize=3)  # fmt: skip
    ax.axvline(0.5, color="grey", lw=0.8, ls="--")
    ax.set_yticks(range(len(rows)), [row["label"] for row in rows], fontsize=7)
    ax.set_xlim(0, 1)
    ax.invert_yaxis()
    ax.set_xlabel("P(a seed of the setting scores higher than one of the baseline), "
                  "95% CI (bootstrap over seeds)", fontsize=8)  # fmt: skip
    fig.tight_layout()
    return fig
