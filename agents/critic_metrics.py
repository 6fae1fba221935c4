"""The names and threshold of the critic-against-returns check (`agents.critics`),
kept apart from it so that reports read them without PyTorch."""

from __future__ import annotations

Q_OVER_RETURN = "eval/q_over_return"  # mean Q / mean Monte-Carlo return, final actors' play
METRICS = (Q_OVER_RETURN, "eval/q_mean", "eval/mc_return", "eval/q_states")
FLAG_ABOVE = 1.5  # a run whose critic's ratio lies above this is flagged: it over-estimates
