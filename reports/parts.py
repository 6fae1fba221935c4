"""What a report is made of, below the report itself: its sections, the number format, and
the view of one tournament that its kind's report hooks (`tournaments.kinds`) fill in
(`tournaments.view.ReportView`, which this view keeps).

It knows nothing of the store or of the kinds.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from stackarena.reports import figures as draw


@dataclass
class Section:
    title: str
    notes: list[str] = field(default_factory=list)
    tables: list[tuple[str, pd.DataFrame, str]] = field(default_factory=list)  # caption, rows, SQL
    figures: list[tuple[str, Figure]] = field(default_factory=list)


@dataclass
class TournamentView:
    """One tournament as its kind's report hooks see it.

    `games` has a row per game: `p0`, `p1` (agent labels), `p0_setting`, `p0_seed`,
    `p0_step` and the same for player 1 (from the agents' checkpoints; empty for a scripted
    player), `setting` (the group the kind put the game in), `score` (the trained
    player's return), `stats` (the game's statistics and arguments, a dict)."""

    id: int
    title: str  # e.g. "heuristic against balancer"
    params: Any  # the kind's parameters (a `Params` dataclass)
    games: pd.DataFrame
    trained: str  # "p0" or "p1": the columns of the trained agent
    section: Section
    query: str  # the SQL the games came from
    env_id: str  # the game the tournament was played on (its EnvSpec)

    def table(self, caption: str, frame: pd.DataFrame) -> None:
        self.section.tables.append((caption, frame, self.query))

    def figure(self, caption: str, figure: Figure) -> None:
        self.section.figures.append((caption, figure))

    def note(self, text: str) -> None:
        self.section.notes.append(text)

    # What a kind's hooks draw with (`tournaments.view.ReportView`) -------------------
    def matrix(
        self, caption: str, values: pd.DataFrame, title: str, xlabel: str, ylabel: str, label: str
    ) -> None:
        self.figure(caption, draw.matrix(values, title, xlabel, ylabel, label))

    def score_against(
        self, caption: str, per_agent: pd.DataFrame, stat: str, label: str, title: str
    ) -> None:
        self.figure(caption, draw.score_against(per_agent, stat, label, title))

    def num(self, value: float | None) -> str:
        return num(value)


def fmt(value: object) -> str:
    """A number at three significant digits (a whole number from 1000 on), NaN as "–"."""
    if isinstance(value, float | np.floating):
        number = float(value)
        if np.isnan(number):
            return "–"
        text = f"{number:.0f}" if abs(number) >= 1000 else f"{number:.3g}"
        return "0" if text == "-0" else text  # a tiny negative, rounded, is no sign
    return str(value)


def num(value: float | None) -> str:
    return "–" if value is None or np.isnan(value) else fmt(float(value))


def json_dict(value: object) -> dict[str, Any]:
    return json.loads(value) if isinstance(value, str) else dict(value or {})  # type: ignore[call-overload]


def agent_name(setting: object, seed: object, label: str, step: object = None) -> str:
    """`setting #seed` (`@step` with a step) for a trained agent, the opponent's name for a
    scripted one."""
    if isinstance(setting, str) and setting:
        return f"{setting} #{int(seed)}" + (f" @{int(step)}" if step is not None else "")  # type: ignore[call-overload]
    return label.removeprefix("scripted:")
