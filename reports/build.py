"""Building a report: statistics and figures from the store, as HTML and PDF.

One self-contained HTML file (figures embedded as PNG, no network, readable on a phone)
and a PDF with the same sections. The first section is the provenance: code and package
versions, the command lines, and the SQL each table and figure came from.
"""

from __future__ import annotations

import base64
import contextlib
import datetime as dt
import html
import io
import subprocess
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure

from stackarena.platform.store import open_store
from stackarena.reports import figures
from stackarena.reports.data import ReportData, TournamentData, load
from stackarena.reports.stats import comparisons, per_seed, summarize, u_table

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


@dataclass
class Section:
    title: str
    notes: list[str] = field(default_factory=list)
    tables: list[tuple[str, pd.DataFrame, str]] = field(default_factory=list)  # caption, rows, SQL
    figures: list[tuple[str, Figure]] = field(default_factory=list)


def code_version() -> str:
    here = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return f"stackarena {version('stackarena')}" + (f" (git {commit})" if commit else "")


def package_versions() -> str:
    out = []
    for name in PACKAGES[1:]:
        with contextlib.suppress(PackageNotFoundError):
            out.append(f"{name} {version(name)}")
    return ", ".join(out)


def tournament_section(t: TournamentData, unit: str, agents: dict[str, int]) -> Section:
    role = t.trained_role
    sign = -1.0 if role == 1 else 1.0  # scores of the trained player
    opponent = f" against {t.config.get('opponent')}" if t.kind == "heuristic" else ""
    section = Section(f"Tournament {t.id}: {t.kind}{opponent}")
    section.notes.append(f"{t.name}; command: {t.command or '-'}")
    stored = len(t.games)
    if stored == 0:
        section.notes.append(f"No games stored yet (0 of {t.games_expected}): nothing to report.")
        return section
    if stored < t.games_expected:
        section.notes.append(
            f"Half-finished: {stored} of {t.games_expected} games stored; "
            "the statistics cover the stored games only."
        )
    games = t.games.assign(score=sign * t.games["score"])
    who = "player 1's" if role == 1 else "player 0's"
    section.notes.append(f"Scores are the trained agents' ({who} return; zero-sum).")
    levels: dict[str, float] = {}
    if t.kind == "disturbance":  # one group per setting and strength, as the paper's table
        force = games["stats"].map(lambda s: float(_json_dict(s).get("max_force", 0.0)))
        games["setting"] = games["setting"] + force.map(lambda f: f" @ {f:g} N")
        levels = dict(zip(games["setting"], force, strict=True))
        section.tables.append(
            (
                "Score per strength, mean ± std (the paper's layout)",
                disturbance_layout(games, force),
                t.query,
            )
        )
    summary = pd.DataFrame(
        [{"setting": s, **summarize(g["score"].to_numpy())} for s, g in games.groupby("setting")]
    )
    section.tables.append(("Score per game, by setting", summary, t.query))
    agent = "p1" if role == 1 else "p0"
    if unit == "seed":
        units = per_seed(games, agent)
        unit_note = "per seed (each agent's mean score over its games)"
    else:
        units = games
        unit_note = "per game, as the paper (games of one agent are not independent)"
    groups = {s: g["score"].to_numpy() for s, g in units.groupby("setting")}
    if levels:  # compare settings at the same strength only
        pairs = [
            p
            for f in sorted(set(levels.values()))
            for p in comparisons(
                sorted(s for s in groups if levels[s] == f), baseline=f"maddpg @ {f:g} N"
            )
        ]
    else:
        pairs = comparisons(sorted(groups))
    tests = u_table(groups, pairs)
    if tests:
        frame = pd.DataFrame(
            [
                {
                    "a": x.a,
                    "b": x.b,
                    "n_a": x.n_a,
                    "n_b": x.n_b,
                    "mean_a": x.mean_a,
                    "mean_b": x.mean_b,
                    "U": x.u,
                    "p": x.p,
                    "method": x.method,
                    "p_holm": x.p_holm,
                    "A12": x.a12,
                    "cliffs_delta": x.cliffs_delta,
                    "ci95_low": x.ci_low,
                    "ci95_high": x.ci_high,
                }
                for x in tests
            ]
        )
        section.tables.append(
            (
                f"Mann-Whitney U tests, two-sided, unit: {unit_note}; Holm over "
                "the table; bootstrap 95% CI of the mean difference",
                frame,
                t.query,
            )
        )
        for x in tests:
            if not x.can_reach:
                section.notes.append(
                    f"Warning: {x.a} ({x.n_a}) vs {x.b} ({x.n_b}): groups this "
                    "small cannot reach p < 0.05 with the exact test."
                )
    else:
        section.notes.append("One setting only: no comparison to test.")
    attacks = games["stats"].map(lambda s: _json_dict(s).get("attacks"))
    if t.kind == "heuristic" and attacks.notna().all():
        per_agent = (
            games.assign(attacks=attacks.astype(float), agent=games[agent])
            .groupby(["setting", "agent"], as_index=False)[["score", "attacks"]]
            .mean()
        )
        per_agent["seed_index"] = per_agent["agent"].map(agents).fillna(-1).astype(int)
        top = per_agent.nlargest(5, "score")[["setting", "seed_index", "score", "attacks"]]
        section.tables.append(
            ("The five best agents: average score and attacks per game", top, t.query)
        )
        title = f"{t.kind}{opponent}: each agent's average over its games"
        section.figures.append(
            (
                f"Score against aggressiveness, tournament {t.id}",
                figures.aggressiveness(per_agent, title),
            )
        )
    section.figures.append(
        (
            f"Score distributions, tournament {t.id} ({stored} games)",
            figures.score_distributions(games, f"{t.kind}{opponent}: trained player's score"),
        )
    )
    return section


def _json_dict(value: object) -> dict:
    import json

    return json.loads(value) if isinstance(value, str) else dict(value or {})  # type: ignore[call-overload]


def disturbance_layout(games: pd.DataFrame, force: pd.Series) -> pd.DataFrame:
    """Rows: settings; columns: strengths; cells: mean ± std of the trained player's score."""
    base = games["setting"].str.replace(r" @ .* N$", "", regex=True)
    frame = pd.DataFrame({"setting": base, "force": force, "score": games["score"]})
    cells = frame.groupby(["setting", "force"])["score"].agg(["mean", "std"]).reset_index()
    cells["cell"] = [
        f"{m:.1f} ± {0.0 if np.isnan(s) else s:.1f}"
        for m, s in zip(cells["mean"], cells["std"], strict=True)
    ]
    table = cells.pivot(index="setting", columns="force", values="cell")
    table.columns = [f"{f:g} N" for f in table.columns]
    return table.reset_index()


def build(data: ReportData, unit: str = "game") -> list[Section]:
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
        f"Report made {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M UTC} by {code_version()}",
        f"Packages: {package_versions()}",
    ]
    prov.notes += [f"Query {name}: {sql}" for name, sql in data.queries.items()]
    sections = [prov]

    runs = Section("Runs")
    status = data.runs.groupby(["setting", "status"]).size().unstack(fill_value=0).reset_index()
    runs.tables.append(("Runs by setting and status", status, data.queries["runs"]))
    for names, title, caption in (
        (
            ["episode/score", "update/critic_loss"],
            "Training: player 0's episode score and critic loss",
            "Training curves (mean over a setting's runs; band: min–max)",
        ),
        (
            ["update/cg_residual", "update/implicit_ratio"],
            "Stackelberg diagnostics: CG residual, implicit/direct norm",
            "Stackelberg diagnostics of the ST-MADDPG runs",
        ),
    ):
        curves = figures.training_curves(data.metrics, names, title)
        if curves is not None:
            runs.figures.append((caption, curves))
    if data.metrics.empty:
        runs.notes.append("No metrics stored yet.")
    sections.append(runs)
    if not data.tournaments:
        sections.append(
            Section(
                "Tournaments",
                [
                    "No tournament of this sweep has been played yet "
                    "(platform tournament round-robin SWEEP)."
                ],
            )
        )
    sections += [tournament_section(t, unit, data.agents) for t in data.tournaments]
    return sections


# Rendering ----------------------------------------------------------------------------
def _fmt(value: object) -> str:
    if isinstance(value, float | np.floating):
        number = float(value)
        if np.isnan(number):
            return "–"
        if number != 0 and abs(number) < 1e-2:
            return f"{number:.3g}"
        return f"{number:.3f}".rstrip("0").rstrip(".")
    return str(value)


def _png(fig: Figure) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    return base64.b64encode(buffer.getvalue()).decode()


CSS = """
body{font-family:system-ui,-apple-system,sans-serif;margin:0 auto;max-width:1100px;padding:12px;
color:#222;line-height:1.4} h1{font-size:1.5em} h2{font-size:1.2em;border-bottom:1px solid #ccc}
.scroll{overflow-x:auto} table{border-collapse:collapse;font-size:.85em;margin:.5em 0}
td,th{border:1px solid #ddd;padding:3px 6px;text-align:right} th{background:#f3f3f3}
td:first-child,th:first-child{text-align:left} img{max-width:100%;height:auto}
.note{margin:.2em 0} .sql{font-family:monospace;font-size:.75em;color:#555}
figcaption{font-size:.85em;color:#444}
"""


def to_html(title: str, sections: list[Section]) -> str:
    parts = [
        f"<!doctype html><html lang='en'><head><meta charset='utf-8'><meta name='viewport' "
        f"content='width=device-width, initial-scale=1'><title>{html.escape(title)}</title>"
        f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>"
    ]
    for s in sections:
        parts.append(f"<h2>{html.escape(s.title)}</h2>")
        parts += [f"<p class='note'>{html.escape(n)}</p>" for n in s.notes]
        for caption, frame, sql in s.tables:
            head = "".join(f"<th>{html.escape(str(c))}</th>" for c in frame.columns)
            body = "".join(
                "<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in row) + "</tr>"
                for row in frame.itertuples(index=False)
            )
            parts.append(
                f"<p><b>{html.escape(caption)}</b></p><div class='scroll'><table>"
                f"<tr>{head}</tr>{body}</table></div>"
                f"<p class='sql'>from: {html.escape(sql)}</p>"
            )
        for caption, fig in s.figures:
            parts.append(
                f"<figure><img alt='{html.escape(caption)}' "
                f"src='data:image/png;base64,{_png(fig)}'><figcaption>"
                f"{html.escape(caption)}</figcaption></figure>"
            )
    parts.append("</body></html>")
    return "\n".join(parts)


def to_pdf(path: Path, title: str, sections: list[Section]) -> None:
    import textwrap

    with PdfPages(path) as pdf:
        for s in sections:
            lines = [s.title, ""] + [w for n in s.notes for w in textwrap.wrap(n, 150) or [""]]
            for caption, frame, sql in s.tables:
                lines += ["", caption, *textwrap.wrap(f"from: {sql}", 150)]
                table = frame.map(_fmt).to_string(index=False)
                lines += table.splitlines()
            for start in range(0, len(lines), 48):  # A4 landscape: wide tables fit
                fig = plt.figure(figsize=(11.69, 8.27))
                if start == 0 and s is sections[0]:
                    fig.text(0.04, 0.97, title, fontsize=13, weight="bold", va="top")
                fig.text(
                    0.04,
                    0.93,
                    "\n".join(lines[start : start + 48]),
                    fontsize=7,
                    family="monospace",
                    va="top",
                )
                pdf.savefig(fig)
                plt.close(fig)
            for caption, fig in s.figures:
                fig.text(0.01, 0.005, caption, fontsize=7)
                pdf.savefig(fig)


def make_report(
    url: str,
    sweep: str,
    out: Path,
    formats: tuple[str, ...] = ("html", "pdf"),
    tournaments: list[int] | None = None,
    unit: str = "game",
) -> list[Path]:
    engine = open_store(url, create=False)
    try:
        data = load(engine, sweep, tournaments)
    finally:
        engine.dispose()
    sections = build(data, unit)
    title = f"StackArena report: sweep {sweep} ({data.sweep['env_id']})"
    out.mkdir(parents=True, exist_ok=True)
    written = []
    if "html" in formats:
        path = out / f"report-{sweep}.html"
        path.write_text(to_html(title, sections), encoding="utf-8")
        written.append(path)
    if "pdf" in formats:
        path = out / f"report-{sweep}.pdf"
        to_pdf(path, title, sections)
        written.append(path)
    for s in sections:
        for _, fig in s.figures:
            plt.close(fig)
    return written
