"""Tournament schedules: pure, deterministic enumerations of matches (no I/O).

A match is one game between a player-0 agent and a player-1 agent, with its own seed
derived from the tournament, the pairing and the game index. Agents are named by
`AgentRef`s: a stored checkpoint's actor, or a scripted opponent by name.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, order=True)
class AgentRef:
    """A player: `checkpoint:<id>` (a stored actor) or `scripted:<name>`."""

    kind: str  # "checkpoint" or "scripted"
    name: str  # checkpoint id, or the scripted opponent's name
    setting: str = ""  # the sweep setting a checkpoint comes from
    seed_index: int = -1
    identity: str = ""  # what game seeds derive from: `<run key>@<step>` for a checkpoint

    @property
    def seed_name(self) -> str:
        """Stable across stores (a row id is not: it depends on the store's history)."""
        return self.identity or self.label

    @property
    def label(self) -> str:
        return f"{self.kind}:{self.name}"


@dataclass(frozen=True)
class TrainedAgent:
    """The final actor pair of one finished run."""

    checkpoint_id: int
    setting: str
    seed_index: int
    identity: str = ""  # `<run key>@<step>`

    def ref(self) -> AgentRef:
        return AgentRef(
            "checkpoint", str(self.checkpoint_id), self.setting, self.seed_index, self.identity
        )


@dataclass(frozen=True)
class Match:
    p0: AgentRef
    p1: AgentRef
    game_index: int
    seed: int
    setting: str  # the setting the match belongs to (for reports)
    env_options: tuple[tuple[str, Any], ...] = ()  # game arguments of this match alone
    p1_suffix: str = ""  # added to player 1's label: a disturbance's strength ("@10N")

    @property
    def key(self) -> tuple[str, str, int]:
        """Unique within a tournament (a disturbance level names its opponent)."""
        return (self.p0.label, self.p1_label, self.game_index)

    @property
    def p1_label(self) -> str:
        return self.p1.label + self.p1_suffix


def match_seed(tournament: str, p0: AgentRef, p1: AgentRef, game_index: int) -> int:
    text = f"{tournament}/{p0.seed_name}/{p1.seed_name}/{game_index}"
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little") & 0x7FFFFFFF


def pairing(tournament: str, p0: AgentRef, p1: AgentRef, games: int, setting: str) -> list[Match]:
    """The games of one pairing, each with its own seed (what a kind's schedule is made of)."""
    return [Match(p0, p1, g, match_seed(tournament, p0, p1, g), setting) for g in range(games)]


def cross_seed_round_robin(
    tournament: str, agents: Sequence[TrainedAgent], games: int, settings: Sequence[str] = ()
) -> list[Match]:
    """Within each setting, every seed's player 0 against every seed's player 1."""
    by_setting: dict[str, list[TrainedAgent]] = {}
    for agent in sorted(agents, key=lambda a: (a.setting, a.seed_index)):
        if not settings or agent.setting in settings:
            by_setting.setdefault(agent.setting, []).append(agent)
    out: list[Match] = []
    for setting, members in by_setting.items():
        for a in members:
            for b in members:
                out += pairing(tournament, a.ref(), b.ref(), games, setting)
    return out


def heuristic_opponent(
    tournament: str, agents: Sequence[TrainedAgent], opponent: str, role: int, games: int
) -> list[Match]:
    """Every trained agent, playing `role`, against the scripted `opponent`."""
    scripted = AgentRef("scripted", opponent)
    out: list[Match] = []
    for agent in sorted(agents, key=lambda a: (a.setting, a.seed_index)):
        ref = agent.ref()
        p0, p1 = (ref, scripted) if role == 0 else (scripted, ref)
        out += pairing(tournament, p0, p1, games, agent.setting)
    return out


def disturbance(
    tournament: str,
    agents: Sequence[TrainedAgent],
    option: str,
    forces: Sequence[float],
    trials: int,
    max_steps: int,
) -> list[Match]:
    """Every trained player 0 against i.i.d. uniform random forces of each strength, the
    game's argument `option` (its EnvSpec's `disturbance`) set to the strength."""
    scripted = AgentRef("scripted", "random")
    out: list[Match] = []
    for force in forces:
        options = ((option, float(force)), ("max_steps", int(max_steps)))
        for agent in sorted(agents, key=lambda a: (a.setting, a.seed_index)):
            ref = agent.ref()
            for g in range(trials):
                seed = match_seed(f"{tournament}/{force:g}", ref, scripted, g)
                out.append(Match(ref, scripted, g, seed, agent.setting, options, f"@{force:g}N"))
    return out


def cross_setting_matrix(
    tournament: str, agents: Sequence[TrainedAgent], games: int
) -> list[Match]:
    """Every setting's player 0 against every other setting's player 1, seed by seed."""
    ordered = sorted(agents, key=lambda a: (a.setting, a.seed_index))
    out: list[Match] = []
    for a in ordered:
        for b in ordered:
            if a.setting != b.setting and a.seed_index == b.seed_index:
                out += pairing(tournament, a.ref(), b.ref(), games, f"{a.setting} vs {b.setting}")
    return out


def all_pairs(tournament: str, agents: Sequence[TrainedAgent], games: int) -> list[Match]:
    """Every player 0 of every setting and seed against every player 1: the full
    cross-play matrix (its diagonal blocks are the cross-seed round-robins)."""
    ordered = sorted(agents, key=lambda a: (a.setting, a.seed_index))
    out: list[Match] = []
    for a in ordered:
        for b in ordered:
            setting = a.setting if a.setting == b.setting else f"{a.setting} vs {b.setting}"
            out += pairing(tournament, a.ref(), b.ref(), games, setting)
    return out


def ladder(tournament: str, runs: Sequence[Sequence[TrainedAgent]], games: int) -> list[Match]:
    """Within each run (its checkpoints in step order), player 0 at checkpoint i against
    player 1 at checkpoint j, for every i and j: does the curriculum progress or cycle?"""
    out: list[Match] = []
    for checkpoints in runs:
        for a in checkpoints:
            for b in checkpoints:
                out += pairing(tournament, a.ref(), b.ref(), games, a.setting)
    return out


def self_play(tournament: str, agents: Sequence[TrainedAgent], games: int) -> list[Match]:
    """Each run's own final pair, player 0 against player 1 (for best-response runs:
    the best response against the frozen agent it was trained to exploit)."""
    out: list[Match] = []
    for agent in sorted(agents, key=lambda a: (a.setting, a.seed_index)):
        out += pairing(tournament, agent.ref(), agent.ref(), games, agent.setting)
    return out


def agent_name(setting: object, seed: object, label: str, step: object = None) -> str:
    """`setting #seed` (`@step` with a step) for a trained agent, the opponent's name for a
    scripted one."""
    if isinstance(setting, str) and setting:
        return f"{setting} #{int(seed)}" + (f" @{int(step)}" if step is not None else "")  # type: ignore[call-overload]
    return label.removeprefix("scripted:")
