"""What a kind's report hooks see of its tournament (`Kind.layout`, `Kind.report`).

The report provides it (`reports.parts.TournamentView`) with its drawing and its number
format, so that a kind says what to show and never imports the report: reports sit
above tournaments, and a new kind is still one class and one entry.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    import pandas as pd


class ReportView(Protocol):
    """One tournament in the report. `games` has a row per game: `p0`, `p1` (agent
    labels), `p0_setting`, `p0_seed`, `p0_step` and the same for player 1 (from the
    agents' checkpoints; empty for a scripted player), `setting` (the group the kind put
    the game in), `score` (the trained player's return), `stats` (the game's statistics
    and arguments, a dict)."""

    id: int
    title: str  # e.g. "heuristic against balancer"
    params: Any  # the kind's parameters (a `Params` dataclass)
    games: pd.DataFrame
    trained: str  # "p0" or "p1": the columns of the trained agent
    env_id: str  # the game the tournament was played on (its EnvSpec)

    def table(self, caption: str, frame: pd.DataFrame) -> None:
        """A table, shown with the query its games came from."""
        ...

    def note(self, text: str) -> None:
        """A sentence of the section."""
        ...

    def matrix(
        self, caption: str, values: pd.DataFrame, title: str, xlabel: str, ylabel: str, label: str
    ) -> None:
        """A heat map of `values` (rows × columns, each cell a mean score)."""
        ...

    def score_against(
        self, caption: str, per_agent: pd.DataFrame, stat: str, label: str, title: str
    ) -> None:
        """Each agent's mean score against its mean of the statistic `stat` (a column of
        `per_agent`, beside `setting`, `agent`, `score`), the best agents named."""
        ...

    def num(self, value: float | None) -> str:
        """A number as the report writes it (three significant digits, "–" for none)."""
        ...
