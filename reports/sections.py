"""The report's sections: the headline (each sweep's verdicts and its health warnings),
the runs and their diagnostics, each tournament's tables and figures as its kind makes
them, the paired tests, the ratings, exploitability and the provenance."""

from __future__ import annotations

import contextlib
import datetime as dt
import math
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version

import pandas as pd

from stackarena.agents.solvers import DIAGNOSTICS
from stackarena.envs import make
from stackarena.platform.core.queries import reason_of
from stackarena.platform.core.version import code_version
from stackarena.reports import figures
from stackarena.reports.data import GAMES_SQL, ReportData, TournamentData, with_agents
from stackarena.reports.health import (
    OUTSIDE,
    critic_health,
    q_over_return_health,
    solve_health,
    with_current_names,
)
from stackarena.reports.parts import Section, TournamentView, num
from stackarena.reports.ratings import ratings
from stackarena.reports.stats import (
    UTest,
    comparisons,
    per_seed,
    summarize,
    u_table,
    wilcoxon_table,
)
from stackarena.tournaments.kinds import KINDS, kind

PACKAGES = [
    "stackarena",
    "torch",
    "mujoco",
    "pettingzoo",
    "gymnasium",
    "ray",
    "sqlalchemy",
    "numpy",
    "pandas",
    "scipy",
    "matplotlib",
]


def _involving(games: pd.DataFrame, setting: str, seed_index: int) -> pd.Series:
    """Which games one trained agent (a setting's seed) played, on either side."""
    p0 = (games["p0_setting"] == setting) & (games["p0_seed"] == seed_index)
    return p0 | ((games["p1_setting"] == setting) & (games["p1_seed"] == seed_index))


def _kinds(rated: bool) -> str:
    """The kinds whose games rate agents (`Kind.rated`), or those whose games do not."""
    names = [name for name, k in KINDS.items() if k.rated == rated]
    last = " and " if rated else " or "
    return ", ".join(names[:-1]) + last + names[-1] if len(names) > 1 else names[0]


def package_versions() -> str:
    out = []
    for name in PACKAGES[1:]:
        with contextlib.suppress(PackageNotFoundError):
            out.append(f"{name} {version(name)}")
    return ", ".join(out)


@dataclass(frozen=True)
class Finding:
    """One comparison of the headline: a against b, at both units of analysis."""

    tournament: str  # e.g. "1 (round-robin)"
    a: str
    b: str
    per_game: UTest
    per_seed: UTest | None

    def row(self, unit: str, alpha: float = 0.05) -> dict[str, object]:
        """Oriented so that the first setting is the one scoring higher (at `unit`)."""
        g, s = self.per_game, self.per_seed
        head = s if unit == "seed" and s is not None else g
        flip = head.mean_difference < 0
        higher, lower = (self.b, self.a) if flip else (self.a, self.b)
        low, high = (-head.ci_high, -head.ci_low) if flip else (head.ci_low, head.ci_high)
        shown = "per seed" if head is s else "per game"  # every interval says its unit
        out: dict[str, object] = {
            "tournament": self.tournament,
            "higher": higher,
            "than": lower,
            f"by (mean, {shown})": abs(head.mean_difference),
            f"95% CI ({shown})": f"{num(low)} to {num(high)}",
            f"A12 ({shown})": 1 - head.a12 if flip else head.a12,
        }
        for name, t in (("per seed", s), ("per game", g)):
            if t is None:
                out[f"{name}: p (Holm)"] = "–"
                out[f"{name}: verdict"] = "–"
                continue
            out[f"{name}: p (Holm)"] = f"{num(t.p)} ({num(t.p_holm)})"
            verdict = "significant" if t.p_holm < alpha else "not significant"
            if not t.can_reach:
                verdict += " (cannot reach 0.05)"
            out[f"{name}: verdict"] = verdict
        return out

    def verdict(self, alpha: float = 0.05) -> str:
        """The comparison in one sentence: per seed (the independent unit) with its CI and
        n, then per game."""
        s, g = self.per_seed, self.per_game
        head = s if s is not None else g
        flip = head.mean_difference < 0
        higher, lower = (self.b, self.a) if flip else (self.a, self.b)
        low, high = (-head.ci_high, -head.ci_low) if flip else (head.ci_low, head.ci_high)

        def said(t: UTest, unit: str) -> str:
            word = "significant" if t.p_holm < alpha else "not significant"
            if not t.can_reach:
                word = "cannot be significant at these sizes"
            return f"{unit} p = {num(t.p_holm)} (Holm, {t.n_a} v {t.n_b}): {word}"

        parts = [said(s, "per seed")] if s is not None else []
        parts.append(said(g, "per game"))
        higher, lower = (f"“{n}”" if " vs " in n else n for n in (higher, lower))
        return (
            f"Tournament {self.tournament}: {higher} scores higher than {lower} by "
            f"{num(abs(head.mean_difference))} (95% CI {num(low)} to {num(high)}, "
            f"{'per seed' if s is not None else 'per game'}); " + "; ".join(parts) + "."
        )

    @property
    def interval_and_test_disagree(self) -> bool:
        """At the headline's unit (per seed where there is one): the mean difference's
        interval excludes 0 while the rank test is not significant, or the reverse."""
        t = self.per_seed if self.per_seed is not None else self.per_game
        p = t.p if math.isnan(t.p_holm) else t.p_holm  # (Holm's, where a table made it)
        if math.isnan(t.ci_low) or math.isnan(p):
            return False
        return (t.ci_low > 0 or t.ci_high < 0) != (p < 0.05)

    @property
    def units_disagree(self) -> bool:
        s, g = self.per_seed, self.per_game
        return s is not None and (s.p_holm < 0.05) != (g.p_holm < 0.05)


def main_findings(findings: list[Finding], baseline: str) -> list[Finding]:
    """The comparisons an experiment is about: each setting against the baseline (at the
    same level, where a tournament groups by one: `maddpg @ 10 N`), and leader 0 against
    leader 1 of otherwise equal settings, each once: from the tournament with the most
    games of the pair, the latest of equally many (a grown sweep's round-robin over all
    its settings, whose games the docs' tables read too). The others stay in their
    tournaments' tables."""

    def main(f: Finding) -> bool:
        (a, _, level_a), (b, _, level_b) = f.a.partition(" @ "), f.b.partition(" @ ")
        if baseline in (a, b) and level_a == level_b:
            return True
        return any(
            f.a.replace(x, y) == f.b for x, y in (("leader0", "leader1"), ("leader1", "leader0"))
        )

    best: dict[tuple[str, str], Finding] = {}
    for f in filter(main, findings):
        games = f.per_game.n_a + f.per_game.n_b
        kept = best.get((f.a, f.b))
        if kept is None or games >= kept.per_game.n_a + kept.per_game.n_b:
            best[(f.a, f.b)] = f
    return list(best.values())


def _u_frame(tests: list[UTest], unit: str) -> pd.DataFrame:
    """One unit's U tests, one row per comparison, under human column names."""
    rows = []
    for t in tests:
        row = {
            "a": t.a,
            "b": t.b,
            "mean of a": t.mean_a,
            "mean of b": t.mean_b,
            "a − b": t.mean_difference,
            "95% CI of a − b": f"{num(t.ci_low)} to {num(t.ci_high)}",
            f"{unit}s (a / b)": f"{t.n_a} / {t.n_b}",
            "U": t.u,
            "p": t.p,
            "p (Holm)": t.p_holm,
        }
        if unit == "game":
            row |= {"A12": t.a12, "Cliff's δ": t.cliffs_delta}
        else:
            row["can reach p < 0.05"] = "yes" if t.can_reach else "no"
        rows.append(row | {"method": t.method})
    return pd.DataFrame(rows)


def tournament_section(
    t: TournamentData, baseline: str, paired: bool = False, env_id: str = ""
) -> tuple[Section, list[Finding]]:
    """A tournament's section: its scores by group and its U tests at both units, with
    what its kind adds (`Kind.layout` before them, `Kind.report` after)."""
    k = kind(t.kind)
    params = k.params_of(t.config)
    role = k.trained_role(params)
    title = k.title(params)
    section = Section(f"Tournament {t.id}: {title}")
    section.notes.append(f"{t.name}; command: {t.command or '-'}")
    if not _stored_games_noted(section, t):
        return section, []
    sign = -1.0 if role == 1 else 1.0  # scores of the trained player
    games = t.games.assign(score=sign * t.games["score"])
    games["setting"], levels = k.groups(games, params, env_id)
    who = "player 1's" if role == 1 else "player 0's"
    section.notes.append(f"Scores are the trained agents' ({who} return per game; zero-sum).")
    agent = f"p{role}"
    view = TournamentView(t.id, title, params, games, agent, section, t.query, env_id)
    k.layout(view)
    summary = pd.DataFrame(
        [{"setting": s, **summarize(g["score"].to_numpy())} for s, g in games.groupby("setting")]
    )
    section.tables.append(("Score per game, by setting", summary, t.query))
    by_game = {s: g["score"].to_numpy() for s, g in games.groupby("setting")}
    by_seed = {s: g["score"].to_numpy() for s, g in per_seed(games, agent).groupby("setting")}
    pairs = _pairs(by_game, levels, baseline)
    game_tests = u_table(by_game, pairs)
    seed_tests = u_table(by_seed, pairs) if k.per_seed else []
    if paired and k.per_seed and f"{agent}_seed" in games:
        paired_section(section, games, agent, pairs, t.query)
    findings = []
    if game_tests:
        _u_tables(section, game_tests, seed_tests, t.query)
        seed_of = {(x.a, x.b): x for x in seed_tests}
        label = f"{t.id} ({title})"
        findings = [Finding(label, g.a, g.b, g, seed_of.get((g.a, g.b))) for g in game_tests]
    else:
        section.notes.append("One setting only: no comparison to test.")
    k.report(view)
    section.figures.append(
        (
            f"Score distributions, tournament {t.id} ({len(t.games)} games)",
            figures.score_distributions(
                games, f"Tournament {t.id}, {title}: the trained player's score"
            ),
        )
    )
    return section, findings


def _stored_games_noted(section: Section, t: TournamentData) -> bool:
    """Say how many of the tournament's games are stored; False when none is."""
    stored = len(t.games)
    if stored == 0:
        section.notes.append(f"No games stored yet (0 of {t.games_expected}): nothing to report.")
        return False
    if stored < t.games_expected:
        section.notes.append(
            f"Half-finished: {stored} of {t.games_expected} games stored; "
            "the statistics cover the stored games only."
        )
    return True


def _pairs(
    by_game: dict[str, object], levels: dict[str, float], baseline: str
) -> list[tuple[str, str]]:
    """The comparisons to test (`comparisons`: each setting against the baseline, then
    the others against each other), within each level where the groups have levels (a
    disturbance's force)."""
    if not levels:
        return comparisons(sorted(by_game), baseline=baseline)
    return [
        pair
        for level in sorted(set(levels.values()))
        for pair in comparisons(
            sorted(s for s in by_game if levels[s] == level), baseline=f"{baseline} @ {level:g} N"
        )
    ]


def _u_tables(
    section: Section, game_tests: list[UTest], seed_tests: list[UTest], query: str
) -> None:
    """The U tests per seed (when there are) then per game, and what limits them."""
    if seed_tests:
        section.tables.append(
            (
                "Per seed (each trained agent's mean score: the independent unit): "
                "Mann-Whitney U tests, two-sided, Holm-corrected over the table; "
                "bootstrap 95% CI of the mean difference",
                _u_frame(seed_tests, "seed"),
                query,
            )
        )
    section.tables.append(
        (
            "Per game (as the paper; the games of one agent are not independent): "
            "Mann-Whitney U tests, two-sided, Holm-corrected over the table; bootstrap "
            "95% CI of the mean difference; A12 = P(a > b) + ½P(a = b)",
            _u_frame(game_tests, "game"),
            query,
        )
    )
    small = [x for x in seed_tests if not x.can_reach]
    if small:
        sizes = sorted({f"{x.n_a} vs {x.n_b}" for x in small})
        which = (
            f"{small[0].a} ({small[0].n_a}) vs {small[0].b} ({small[0].n_b})"
            if len(small) == 1
            else f"{len(small)} of {len(seed_tests)} comparisons ({', '.join(sizes)} agents)"
        )
        section.notes.append(
            f"Per seed, {which}: groups this small cannot reach p < 0.05 with any data "
            "(the exact test's smallest p); add seeds."
        )
    for x in game_tests + seed_tests:
        if x.note:
            section.notes.append(f"{x.a} vs {x.b}: {x.note}.")


def paired_section(
    section: Section, games: pd.DataFrame, agent: str, pairs: list[tuple[str, str]], query: str
) -> None:
    """The paired test beside the unpaired ones, where the seeds are paired (seed index i
    started every setting from the same networks and warm-up data)."""
    means = games.groupby(["setting", f"{agent}_seed"])["score"].mean()
    groups: dict[str, dict[int, float]] = {}
    for (setting, seed), value in means.items():
        groups.setdefault(str(setting), {})[int(seed)] = float(value)
    tests = wilcoxon_table(groups, pairs)
    if not tests:
        return
    rows = [
        {
            "a": x.a, "b": x.b, "seed pairs": x.pairs, "mean of a − b": x.mean_difference,
            "W": x.statistic, "p": x.p, "p (Holm)": x.p_holm, "method": x.method,
        }
        for x in tests
    ]  # fmt: skip
    section.tables.append(
        (
            "Paired seeds: Wilcoxon signed-rank tests, two-sided, of each seed's mean score "
            "in a against the same seed's in b (the settings started from identical "
            "networks and warm-up data); Holm over the table",
            pd.DataFrame(rows),
            query,
        )
    )


def ratings_section(data: ReportData) -> Section | None:
    if data.rated is None or data.rated.empty:
        return None

    table = with_agents(ratings(data.rated, data.pools), data.rated_agents)
    pooled = any(data.pools.values())  # else one scale: no pool column, always "-"
    section = Section("Ratings")
    section.notes.append(
        f"Bradley–Terry strengths with draws as ties (Davidson's model), fitted by maximum "
        f"likelihood on all {len(data.rated)} rated games ({_kinds(rated=True)} tournaments; "
        f"not {_kinds(rated=False)}), on the Elo scale (400 points: 10:1 odds), with 95% CIs "
        "from 200 bootstrap resamples of the games. "
        + (
            "Roles are centred separately (they are not interchangeable)."
            if pooled
            else "Both roles share one scale (a symmetric game)."
        )
    )
    final = table[table["final"].fillna(False).astype(bool)]
    if len(final) < table["setting"].notna().sum():
        section.notes.append(
            "The settings' mean ratings are over their runs' final agents; earlier "
            "checkpoints (a ladder's) are rated on the same scale, in the full table."
        )
    per_setting = (
        final.dropna(subset=["setting"])
        .groupby(["pool", "setting"] if pooled else ["setting"], as_index=False)["rating"]
        .agg(["count", "mean", "min", "max"])
    )
    section.tables.append(
        ("Mean rating of each setting's agents", per_setting, data.queries["ratings"])
    )
    shown = table[["agent", *(["pool"] if pooled else []), "final", "games", "rating",
                   "ci95_low", "ci95_high"]]  # fmt: skip
    section.tables.append(("Every agent's rating", shown, data.queries["ratings"]))
    section.figures.append(
        ("Ratings per setting", figures.ratings_plot(table, "Ratings of the trained agents"))
    )
    return section


def _exploit_row(t: UTest) -> dict[str, object]:
    return {
        "a": t.a,
        "b": t.b,
        "n": f"{t.n_a}/{t.n_b}",
        "mean_a": t.mean_a,
        "mean_b": t.mean_b,
        "p": t.p,
        "p_holm": t.p_holm,
        "A12": t.a12,
        "can reach 0.05": "yes" if t.can_reach else "no",
    }


def exploit_section(data: ReportData, baseline: str) -> Section | None:
    if not data.exploit:
        return None
    section = Section("Exploitability")
    section.notes.append(
        "Each trained agent, frozen, against a best response trained to beat it (platform "
        "exploit: MADDPG training only the other role, from the agent's final pair). Its "
        "exploitability is the best response's mean score: lower is more robust. Settings are "
        "compared per seed (one value per agent), two-sided Mann-Whitney U, Holm-corrected."
    )
    for role, frame in sorted(data.exploit.items()):
        summary = pd.DataFrame(
            [
                {
                    "setting": s,
                    **summarize(g["exploitability"].to_numpy()),
                    "partner mean": g["partner"].mean(),
                    "undertrained": f"{int(g['undertrained'].sum())}/{len(g)}",
                }
                for s, g in frame.groupby("setting")
            ]
        )
        weak = int(frame["undertrained"].sum())
        bound = " (lower bounds only)" if weak else ""
        if weak:
            section.notes.append(
                f"Role {role}: {weak} of {len(frame)} best responses do not beat the agent's "
                "co-trained partner (its own final pair's other role): they are undertrained, "
                "so their scores bound the agents' exploitability from below and the "
                f"comparisons of role {role} compare lower bounds only. More best-response "
                "steps (platform exploit --steps) would tighten them."
            )
        elif frame["partner"].isna().all():
            section.notes.append(
                f"Role {role}: no self games of the sweep's own pairs are stored, so whether "
                "each best response beats the agent's co-trained partner is not known."
            )
        source = f"games of kind 'self' in sweep {data.sweep['name']}-exploit{role}"
        section.tables.append((f"Exploitability of the role-{role} agents", summary, source))
        groups = {s: g["exploitability"].to_numpy() for s, g in frame.groupby("setting")}
        tests = u_table(groups, comparisons(sorted(groups), baseline=baseline))
        if tests:
            section.tables.append(
                (
                    f"Role {role}: U tests of exploitability per seed",
                    pd.DataFrame([_exploit_row(t) for t in tests]),
                    source,
                )
            )
            for t in tests:
                less = t.a if t.mean_a < t.mean_b else t.b
                verdict = "significant" if t.p_holm < 0.05 else "not significant"
                section.notes.append(
                    f"Role {role}: {less} is less exploitable{bound} ({t.a} {num(t.mean_a)} "
                    f"vs {t.b} {num(t.mean_b)}; p = {num(t.p)}, Holm {num(t.p_holm)}, "
                    f"{verdict})."
                )
    return section


# The training figures of the runs section: metrics, title, caption.
TRAINING_FIGURES = (
    (
        ["episode/score", "update/critic_loss"],
        "Training: player 0's episode return and the critic's TD loss",
        "Training curves (mean over a setting's runs; band: 95% interval of that mean, t)",
    ),
    (
        ["update/q_min", "update/q_max", "update/target_out_of_bound"],
        "Critic health: each log interval's extreme Q values and TD targets outside the "
        "return bound",
        "Critic health (mean over a setting's runs; band: 95% interval of that mean, t)",
    ),
    (
        ["update/truncated", "update/residual_own", "update/residual_true",
         "update/implicit_ratio"],
        "The Stackelberg solve: truncation, residuals (own system, H + λI), implicit/direct",
        "Stackelberg diagnostics of the Stackelberg runs",
    ),
)  # fmt: skip


def runs_section(data: ReportData) -> tuple[Section, list[str], pd.DataFrame]:
    """The runs by status, the training curves, the failed runs named, the critics' and
    the Stackelberg solves' health; with the health warnings and the solve diagnostics
    (for the headline)."""
    runs = Section("Runs")
    status = data.runs.groupby(["setting", "status"]).size().unstack(fill_value=0).reset_index()
    runs.tables.append(("Runs by setting and status", status, data.queries["runs"]))
    metrics = with_current_names(data.metrics)
    for names, title, caption in TRAINING_FIGURES:
        curves = figures.training_curves(metrics, names, title)
        if curves is not None:
            runs.figures.append((caption, curves))
    if data.metrics.empty:
        runs.notes.append("No metrics stored yet.")
    runs.notes += _failed_runs(data)
    health, critic_warnings, critic_notes = critic_health(
        data.metrics, data.runs, data.sweep["env_id"]
    )
    runs.notes += critic_notes
    if not health.empty:
        runs.tables.append(
            (
                "Critic health: how far each setting's critics went past the return bound "
                f"±r_max/(1−γ) (a run is flagged past {OUTSIDE:.0%} outside; batch extremes, "
                "not means)",
                health,
                data.queries["metrics"],
            )
        )
    checked, check_warnings = q_over_return_health(data.metrics, data.runs)
    if not checked.empty:
        runs.tables.append(
            (
                "Critic health against the returns earned: each final critic's mean Q over "
                "the states its final actors visit, against the mean discounted return from "
                "them (platform critic-check; any game, with or without a reward bound)",
                checked,
                data.queries["metrics"],
            )
        )
    critic_warnings = critic_warnings + check_warnings
    diagnostics, warnings = solve_health(data.metrics)
    if not diagnostics.empty:
        runs.tables.append(
            (
                "The Stackelberg term, measured (ST-MADDPG settings)",
                diagnostics,
                data.queries["metrics"],
            )
        )
    return runs, critic_warnings + warnings, diagnostics


def _failed_runs(data: ReportData) -> list[str]:
    """A note per failed run: why, and whether its agents' games are in the comparisons."""
    notes = []
    for r in data.runs[data.runs["status"] == "failed"].itertuples():
        played = sum(
            int(_involving(t.games, r.setting, r.seed_index).sum()) for t in data.tournaments
        )
        where = (
            f" {played} games of its agents, played before it failed, are in the comparisons."
            if played
            else " It has no final agents, so it plays in no comparison."
        )
        notes.append(
            f"Run {r.id} ({r.setting}, seed {r.seed_index}) failed: "
            f"{reason_of(r.error) or 'no reason kept'}.{where}"
        )
    return notes


def tournament_sections(data: ReportData) -> tuple[list[Section], list[Finding]]:
    """A section per tournament, and the comparisons the headline reports."""
    tournaments: list[Section] = []
    findings: list[Finding] = []
    for t in data.tournaments:
        section, found = tournament_section(
            t, data.baseline, data.paired_seeds, data.sweep["env_id"]
        )
        tournaments.append(section)
        if kind(t.kind).headline:  # it compares the settings' final agents
            findings += found
    findings = main_findings(findings, data.baseline)
    if not data.tournaments:
        tournaments.append(
            Section(
                "Tournaments",
                [
                    "No tournament of this sweep has been played yet "
                    "(platform tournament round-robin SWEEP)."
                ],
            )
        )
    return tournaments, findings


def headline_section(
    data: ReportData,
    findings: list[Finding],
    unit: str,
    warnings: list[str],
    diagnostics: pd.DataFrame,
) -> Section:
    """The first screen: a verdict per comparison, the score by setting, the learners'
    health."""
    headline = Section("Headline")
    unit_word = "per seed (each trained agent's mean score)" if unit == "seed" else "per game"
    if findings:
        headline.notes += [f.verdict() for f in findings]
        frames = [t.games for t in data.tournaments if kind(t.kind).headline and len(t.games)]
        if frames:
            first = next(t for t in data.tournaments if kind(t.kind).headline and len(t.games))
            role = int(first.config.get("role", 0) or 0)
            who = make(data.sweep["env_id"]).possible_agents[role]
            headline.figures.append(
                (
                    f"Score by setting, tournament {first.id}: each trained {who}'s mean "
                    "over its games (points) with the setting's bootstrap 95% CI (bar), every "
                    "game faint behind (the axis spans the means and intervals)",
                    figures.headline(first.games, role, who),
                )
            )
        headline.tables.append(
            (
                f"Who scores higher, by how much ({unit_word}; A12 = P(higher > lower) + ½P(=)),"
                " and whether it is significant at each unit (two-sided Mann-Whitney U, "
                "Holm-corrected, α = 0.05)",
                pd.DataFrame([f.row(unit) for f in findings]),
                GAMES_SQL,
            )
        )
        split = [f for f in findings if f.interval_and_test_disagree]
        if split:
            headline.notes.append(
                f"In {len(split)} comparison(s) ({'; '.join(f'{x.a} vs {x.b}' for x in split)}) "
                "the 95% interval and the test disagree on whether the difference is 0: the "
                "interval is of the difference of means (a few large scores move it), the U "
                "test of ranks (A12, P(higher > lower), near 0.5 means neither tends to "
                "score higher). Read both; neither alone is the result."
            )
        disagree = [f for f in findings if f.units_disagree]
        if disagree:
            headline.notes.append(
                f"The two units disagree in {len(disagree)} of {len(findings)} comparisons "
                f"({'; '.join(f'{x.a} vs {x.b}' for x in disagree)}): the per-game test counts "
                "every game as independent, but the games of one trained agent are not; the "
                "per-seed test (one value per agent) is the one to trust."
            )
    else:
        headline.notes.append("No comparison yet: play a tournament with two or more settings.")
    headline.notes += warnings
    if not warnings and not diagnostics.empty:
        limits = ", ".join(
            f"{d.label} {d.flag_above:g}" for d in DIAGNOSTICS if d.flag_above is not None
        )
        headline.notes.append(
            f"Learner health: every critic stayed within its return bound and no setting's "
            f"Stackelberg solve passed a threshold ({limits})."
        )

    return headline


def provenance_section(data: ReportData) -> Section:
    """What ran, with which code and packages, and how the report was made."""
    sweep = data.sweep
    grid = sweep["grid"]
    prov = Section("Provenance")
    prov.notes += [
        f"Sweep {sweep['name']} on {sweep['env_id']}, created {sweep['created']}, trained with "
        f"{sweep['code_version']}",
        f"Grid: algorithms {', '.join(grid['algos'])}; leaders "
        f"{', '.join(map(str, grid['leaders']))}; "
        f"λ {', '.join(f'{x:g}' for x in grid['lambdas'])}; "
        f"{grid['seeds']} seeds; {grid['steps']} steps; overrides {grid['overrides'] or '-'}",
        f"Sweep command: {sweep['command'] or '-'}",
        *data.extra_provenance,
        f"Report made {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M UTC} by {code_version()}",
        f"Packages: {package_versions()}",
    ]
    prov.notes.append("Every table's rows come from a query of the store; the appendix lists them.")
    return prov
