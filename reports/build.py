"""Building a report: statistics and figures from the store, as HTML and PDF.

One self-contained HTML file and a PDF with the same sections (`sections.py` makes
them, `render.py` lays them out). The first section is the headline; the last is the
provenance: code and package versions, the command lines, and the SQL each table and
figure came from.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd

from stackarena.platform.core.store import open_store
from stackarena.reports import figures
from stackarena.reports.aggregate import compare, tasks_of
from stackarena.reports.data import ReportData, load_many
from stackarena.reports.parts import Section
from stackarena.reports.render import to_html, to_pdf
from stackarena.reports.sections import (
    exploit_section,
    headline_section,
    provenance_section,
    ratings_section,
    runs_section,
    tournament_sections,
)


def build(data: ReportData, unit: str = "seed") -> list[Section]:
    """The report's sections: headline, runs and diagnostics, tournaments, provenance,
    and the judging sections (ratings, exploitability) where their games are stored.

    `unit` is the unit of the headline's verdict (seed: the independent unit; game:
    the paper's). Every U table shows both."""
    runs, warnings, diagnostics = runs_section(data)
    tournaments, findings = tournament_sections(data)
    headline = headline_section(data, findings, unit, warnings, diagnostics)
    judged = [x for x in (ratings_section(data), exploit_section(data, data.baseline)) if x]
    return [headline, runs, *tournaments, *judged, provenance_section(data)]


def write_report(
    title: str, sections: list[Section], out: Path, label: str, formats: tuple[str, ...]
) -> list[Path]:
    """`report-<label>.html` and/or `.pdf` under `out`, from one page; the figures are
    closed once written."""
    out.mkdir(parents=True, exist_ok=True)
    page = to_html(title, sections)
    written = []
    if "html" in formats:
        path = out / f"report-{label}.html"
        path.write_text(page, encoding="utf-8")
        written.append(path)
    if "pdf" in formats:
        path = out / f"report-{label}.pdf"
        to_pdf(path, page)
        written.append(path)
    for s in sections:
        for _, fig in s.figures:
            plt.close(fig)
    return written


def make_report(
    url: str,
    sweeps: str | list[str],
    out: Path,
    formats: tuple[str, ...] = ("html", "pdf"),
    tournaments: list[int] | None = None,
    unit: str = "seed",
    title: str | None = None,
    label: str | None = None,
) -> list[Path]:
    """Write the report of one sweep, or of several sweeps of one game (an ablation:
    their settings are named `<sweep>:<setting>`), as HTML and/or PDF under `out`
    (`report-<label>.html`; the label defaults to the sweeps' names)."""
    names = [sweeps] if isinstance(sweeps, str) else list(sweeps)
    engine = open_store(url, create=False)
    try:
        data = load_many(engine, names, tournaments)
    finally:
        engine.dispose()
    sections = build(data, unit)
    label = label or (names[0] if len(names) == 1 else "+".join(names))
    what = f"sweep {names[0]}" if len(names) == 1 else f"sweeps {', '.join(names)}"
    title = f"{title or 'StackArena report'}: {what} ({data.sweep['env_id']})"
    return write_report(title, sections, out, label, formats)


def aggregate_view(loaded: list[tuple[str, ReportData]]) -> tuple[pd.DataFrame, list[dict]]:
    """Per sweep, each setting against its baseline by the aggregate estimators: the
    table's rows, and the points of the improvement figure."""
    rows, points = [], []
    for name, data in loaded:
        tasks = tasks_of(data.tournaments)
        base = data.baseline
        for setting in sorted(s for s in tasks if s != base and base in tasks):
            a = compare(setting, tasks[setting], base, tasks[base])
            rows.append({
                "sweep": name, "setting": setting, "vs": base, "tasks": a.tasks,
                "seeds": a.seeds, "IQM": a.iqm, "IQM 95% CI": _interval(a.iqm_ci),
                "baseline IQM": a.baseline_iqm, "baseline 95% CI": _interval(a.baseline_ci),
                "P(improvement)": a.improvement, "P 95% CI": _interval(a.improvement_ci),
            })  # fmt: skip
            points.append({"label": f"{name}: {setting}", "p": a.improvement,
                           "ci": a.improvement_ci})  # fmt: skip
    return pd.DataFrame(rows), points


def _interval(ci: tuple[float, float]) -> str:
    return f"{ci[0]:.3g} to {ci[1]:.3g}"


def make_study_report(
    url: str,
    sweeps: list[str],
    out: Path,
    formats: tuple[str, ...] = ("html", "pdf"),
    unit: str = "seed",
    title: str = "StackArena study",
    label: str = "study",
) -> list[Path]:
    """One report over a study's sweeps, each reported on its own (its settings compared
    within it, never across games), under a first section that gathers the experiment's
    result as the paper shows it: per sweep, the scores of its first tournament by
    setting, its U tests and its score distributions."""
    engine = open_store(url, create=False)
    try:
        loaded = [(name, load_many(engine, [name])) for name in sweeps]
    finally:
        engine.dispose()
    top = Section("The experiment")
    top.notes.append(
        "Per sweep (one game each): the verdict of each comparison at the "
        f"{unit} unit with the other unit beside it, and the score of each setting. The "
        "sweeps' own sections follow, with every tournament's tables."
    )
    aggregate, points = aggregate_view(loaded)
    if not aggregate.empty:
        top.tables.append((
            "Aggregate over seeds (Agarwal et al. 2021): each setting against its sweep's "
            "baseline over the sweep's evaluations (tasks: each tournament, each disturbance "
            "level); IQM of the per-seed scores and the probability of improvement, each "
            "with its 95% bootstrap interval over seeds (a seed's scores on all tasks "
            "resampled together: the same agents play every task)",
            aggregate, "reports.aggregate over the games of each sweep's tournaments",
        ))  # fmt: skip
        top.figures.append((
            "Probability of improvement on the baseline, per sweep and setting (per seed; "
            "0.5: neither tends to score higher)", figures.improvement_plot(points),
        ))  # fmt: skip
    sections: list[Section] = [top]
    provenance: Section | None = None
    for name, data in loaded:
        built = build(data, unit)
        headline = next(s for s in built if s.title == "Headline")
        runs = next(s for s in built if s.title == "Runs")
        warnings = [note for note in headline.notes if note.startswith("Warning")]
        top.notes += [f"{name}: {note}" for note in headline.notes if note not in warnings]
        if warnings:  # in full in the sweep's Runs section
            top.notes.append(
                f"Warning, {name}: {len(warnings)} warnings about its learners' health "
                f"(critic past its return bound, Stackelberg solve truncated or inexact); "
                f"see {name}: Runs."
            )
            runs.notes[:0] = warnings
        top.tables += [(f"{name}: {caption}", rows, sql) for caption, rows, sql in headline.tables]
        top.figures += [(f"{name}: {caption}", fig) for caption, fig in headline.figures]
        for s in built:
            if s is headline:  # gathered above
                continue
            if s.title == "Provenance":
                provenance = s
                continue
            s.title = f"{name}: {s.title}"
            sections.append(s)
    if provenance is not None:
        sections.append(provenance)
    return write_report(f"{title} ({', '.join(sweeps)})", sections, out, label, formats)
