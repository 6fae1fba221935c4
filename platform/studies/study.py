"""Studies: one of the paper's experiments as one TOML file and one resumable command.

A study file names its pre-trainings, sweeps, tournaments and report:

    [study]
    name = "cartpoles"
    title = "Competitive cartpoles (paper §5.1)"

    [[sweep]]                       # any number; `platform sweep` with these options
    name = "cartpoles-symmetric"
    game = "cartpoles"
    algos = ["maddpg", "st-maddpg"]
    leaders = [0]
    lambdas = [1]
    seeds = 4
    steps = 100000
    set = { hidden = [64, 64], cg_iters = [5, 20] }   # a list of values: a grid axis
    env = { force_ratio = 1.0 }                        # game options (a list: an axis)

    [[tournament]]                  # `platform tournament KIND SWEEP` with these options
    kind = "round-robin"
    sweep = "cartpoles-symmetric"
    games = 20

    [report]                        # `platform report` over the study's sweeps
    unit = "game"

    [scale.quick]                   # `--scale quick`: minutes instead of hours
    steps = 600
    seeds = 2
    games = 2
    set = { hidden = [16, 16], warmup_steps = 100 }

    [scale.machine]                 # `--scale machine`: what one 2-core machine does in
    algos = ["maddpg", "st-maddpg"] # about 2.5 hours (`--dry-run` estimates it); a
    seeds = 8                       # scale's keys: steps, seeds (at most the study's),
    steps = 200000                  # games, trials, max_steps, pretrain_steps, set,
                                    # algos (those of each sweep it keeps)

Each step is checked here, key by key, by the library's own checks (`check_overrides`,
`check_axes`, `make_grid`, the kinds' parameters), and run as the library request its
CLI command builds (`execute.py`; `commands` shows each as that command line), so a
study checks, stores and resumes exactly as those commands do: rerunning a study trains
and plays only what is missing, and a grown study (more seeds or settings) trains only
what is new. At a scale other than `paper`, every
sweep and pre-training is named `<name>-<scale>`, so that a smoke test never mixes with
the real runs in one store.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from stackarena.agents.config import (
    PRETRAIN_RESPONSE,
    algorithms,
    config_class,
    config_fields,
)
from stackarena.envs import UnknownEnvError, spec
from stackarena.platform.core.errors import ArtifactError, ConfigError, regular_file
from stackarena.platform.core.store import NoStoreError, Run, Sweep, open_store
from stackarena.platform.core.values import check_name
from stackarena.platform.experiments.grid import (
    check_axes,
    check_game_options,
    check_overrides,
    make_grid,
    runs,
    tuple_keys,
)
from stackarena.tournaments.kinds import KINDS, REQUIRED
from stackarena.tournaments.run import tournament_table

SCALES = ("paper", "quick", "machine")
MAX_STUDY_BYTES = 1 << 20  # a study file is a page of TOML: a larger one is no study


class StudyError(ConfigError):
    """A study file that does not validate: the message names the file, line and key."""


@dataclass(frozen=True)
class SweepStep:
    name: str
    game: str
    algos: tuple[str, ...]
    leaders: tuple[int, ...]
    lambdas: tuple[float, ...] | None
    seeds: int
    steps: int
    values: dict[str, Any]  # config values (--set)
    axes: dict[str, tuple[Any, ...]]  # grid axes (--axis), game options as env.NAME
    env: dict[str, Any]  # game options (--env-option)
    init: str | None  # a pre-training of the study that every run starts from
    pack: int | None
    paired_seeds: bool = False  # seed index i has one seed in every setting (--paired-seeds)


@dataclass(frozen=True)
class PretrainStep:
    name: str
    game: str
    rounds: int
    steps: int
    values: dict[str, Any]


@dataclass(frozen=True)
class TournamentStep:
    kind: str
    sweep: str
    options: dict[str, Any]  # the kind's parameters


@dataclass(frozen=True)
class ReportStep:
    sweeps: tuple[str, ...]
    unit: str  # the headline's unit: seed or game
    formats: tuple[str, ...]
    title: str
    name: str  # report-<name>.html


@dataclass(frozen=True)
class Study:
    path: Path
    name: str
    title: str
    scale: str
    pretrains: list[PretrainStep] = field(default_factory=list)
    sweeps: list[SweepStep] = field(default_factory=list)
    tournaments: list[TournamentStep] = field(default_factory=list)
    reports: list[ReportStep] = field(default_factory=list)  # one: the study's

    @property
    def label(self) -> str:
        """The study's name at its scale (`<name>-<scale>` but at the paper's)."""
        return self.name + ("" if self.scale == "paper" else f"-{self.scale}")

    def steps(self) -> list[PretrainStep | SweepStep | TournamentStep | ReportStep]:
        """The steps in the order they run: the pre-trainings, each sweep followed by the
        tournaments of its agents, then the report."""
        out: list[PretrainStep | SweepStep | TournamentStep | ReportStep] = [*self.pretrains]
        for sweep in self.sweeps:
            out += [sweep, *(t for t in self.tournaments if t.sweep == sweep.name)]
        return out + self.reports


# Reading and checking ---------------------------------------------------------------------
class _Where:
    """Line numbers of keys in a TOML text (tomllib gives values, not positions)."""

    def __init__(self, path: Path, text: str) -> None:
        self.path, self.lines = path, text.splitlines()

    def line(self, table: str | None, index: int | None, key: str | None) -> int:
        """The line of `key` in the `index`-th `[[table]]` (or `[table]`), else the table's."""
        seen, start = -1, 0
        if table is not None:
            header = re.compile(rf"^\s*\[\[?\s*{re.escape(table)}\s*\]\]?\s*(#.*)?$")
            for n, text in enumerate(self.lines):
                if header.match(text):
                    seen += 1
                    if index is None or seen == index:
                        start = n
                        break
        if key is not None:
            pattern = re.compile(rf"(^|[\s{{,]){re.escape(key)}\s*=")
            for n in range(start + (1 if table else 0), len(self.lines)):
                text = self.lines[n]
                if table is not None and n > start and text.lstrip().startswith("["):
                    break
                if pattern.search(text.split("#")[0]):
                    return n + 1
        return start + 1

    def error(
        self, message: str, table: str | None, index: int | None, key: str | None,
        within: str | None = None,
    ):  # fmt: skip
        """The error at `key` of a table (`within`: the inline table holding the key)."""
        where = f"{table}[{index}]" if index is not None else (table or "")
        label = ".".join(p for p in (where, within or "", key or "") if p)
        return StudyError(f"{self.path}:{self.line(table, index, key)}: {label}: {message}")


@dataclass(frozen=True)
class Key:
    """One key of a study file's table: its types, its default (`_REQUIRED`: it must be
    there) and what it means (the README's study-file reference is made from these)."""

    types: type | tuple[type, ...]
    default: Any
    help: str


_REQUIRED = object()

# Every table of a study file and its keys, in the order the reference lists them.
SCHEMA: dict[str, dict[str, Key]] = {
    "study": {
        "name": Key(str, _REQUIRED, "the study's name (its report is `report-<name>.html`)"),
        "title": Key(str, "", "the report's title"),
        "description": Key(str, "", "free text"),
    },
    "pretrain": {
        "name": Key(str, _REQUIRED, "the pre-training's name (`platform pretrain --name`)"),
        "game": Key(str, _REQUIRED, "a game's short name or versioned id"),
        "rounds": Key(int, 2, "rounds of best responses, each player once a round"),
        "steps": Key(int, 20_000, "env steps of each best response"),
        "set": Key(dict, {}, "config values (`--set`), e.g. `{ lr = 8e-4 }`"),
    },
    "sweep": {
        "name": Key(str, _REQUIRED, "the sweep's name (`platform sweep --name`)"),
        "game": Key(str, _REQUIRED, "a game's short name or versioned id"),
        "algos": Key(list, ["maddpg", "st-maddpg"], "algorithms (`--algo`)"),
        "leaders": Key(list, [0, 1], "the Stackelberg algorithms' leaders (`--leader`)"),
        "lambdas": Key(list, None, "λ values (`--lambda`; default: the game's, the paper's)"),
        "seeds": Key(int, 3, "seeds per setting"),
        "steps": Key(int, 100_000, "env steps per run"),
        "set": Key(dict, {}, "config values (`--set`); a list of values is a grid axis "
                   "(`--axis`), e.g. `{ cg_iters = [5, 20] }`"),
        "env": Key(dict, {}, "game options (`--env-option`); a list is an axis"),
        "init": Key(str, None, "a pre-training of this study both players start from"),
        "pack": Key(int, None, "runs trained together as one population (`--pack`)"),
        "paired_seeds": Key(bool, False, "seed index i the same seed in every setting "
                            "(`--paired-seeds`), for paired tests"),
    },
    "tournament": {
        "kind": Key(str, _REQUIRED, "a tournament kind (the README's kinds table)"),
        "sweep": Key(str, _REQUIRED, "a sweep of this study"),
    },
    "report": {
        "sweeps": Key(list, None, "the sweeps reported (default: all of the study's)"),
        "unit": Key(str, "seed", "the unit of the headline's verdicts: seed or game"),
        "format": Key(str, "html,pdf", "html, pdf or html,pdf"),
    },
    "scale.NAME": {
        "steps": Key(int, None, "env steps per run, instead of each sweep's"),
        "seeds": Key(int, None, "seeds per setting, at most each sweep's"),
        "games": Key(int, None, "games per pairing, at most each tournament's"),
        "trials": Key(int, None, "disturbance trials, at most each tournament's"),
        "max_steps": Key(int, None, "steps per disturbance trial, at most each tournament's"),
        "pretrain_steps": Key(int, None, "env steps of each pre-training stage"),
        "set": Key(dict, {}, "config values over every sweep's and pre-training's own"),
        "algos": Key(list, None, "the algorithms kept (of those each sweep has)"),
    },
}  # fmt: skip
TOP: dict[str, tuple[type | tuple[type, ...], Any]] = {
    "study": (dict, _REQUIRED), "sweep": (list, []), "pretrain": (list, []),
    "tournament": (list, []), "report": (dict, {}), "scale": (dict, {}),
}  # fmt: skip


def schema_of(table: str) -> dict[str, tuple[type | tuple[type, ...], Any]]:
    return {k: (key.types, key.default) for k, key in SCHEMA[table].items()}


def reference_markdown() -> str:
    """The study-file reference: every table's keys, types, defaults and meaning, and
    each tournament kind's own keys (the README shows this; its test checks it)."""

    def row(name: str, types: str, default: Any, meaning: str) -> str:
        shown = "required" if default in (_REQUIRED, REQUIRED) else f"`{default!r}`"
        return f"| `{name}` | {types} | {shown} | {meaning} |"

    head = ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
    lines = []
    for table, keys in SCHEMA.items():
        header = f"[{table}]" if table in ("study", "report", "scale.NAME") else f"[[{table}]]"
        lines += [f"`{header}`", "", *head]
        lines += [row(k, _type_names(key.types), key.default, key.help) for k, key in keys.items()]
        lines.append("")
        if table == "tournament":  # then each kind's own keys
            for kind in (k for k in KINDS.values() if k.on_cli):
                lines += [f'`[[tournament]]` with `kind = "{kind.name}"`', "", *head]
                lines += [
                    row(o.name, "a list" if "list" in str(o.type) else _type_names(o.type),
                        list(o.default) if isinstance(o.default, tuple) else o.default, o.help)
                    for o in kind.options()
                ]  # fmt: skip
                lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _take(
    where: _Where,
    table: dict[str, Any],
    name: str,
    index: int | None,
    schema: dict[str, tuple[type | tuple[type, ...], Any]],
) -> dict[str, Any]:
    """The table's values by `schema` (key → (types, default; REQUIRED: must be there))."""
    unknown = sorted(set(table) - set(schema))
    if unknown:
        known = ", ".join(schema)
        raise where.error(f"unknown key (known: {known})", name, index, unknown[0])
    out = {}
    for key, (types, default) in schema.items():
        if key not in table:
            if default is _REQUIRED:
                raise where.error("missing", name, index, key)
            out[key] = default
            continue
        value = table[key]
        allowed = types if isinstance(types, tuple) else (types,)
        if not isinstance(value, allowed) or (isinstance(value, bool) and bool not in allowed):
            raise where.error(f"expected {_type_names(types)}, got {value!r}", name, index, key)
        out[key] = value
    return out


def _type_names(types: type | tuple[type, ...]) -> str:
    names = {str: "a string", int: "an integer", float: "a number", list: "a list",
             dict: "a table", bool: "true or false"}  # fmt: skip
    return " or ".join(
        names.get(t, t.__name__) for t in (types if isinstance(types, tuple) else (types,))
    )


def load_study(path: str | Path, scale: str = "paper") -> Study:
    """Read and check a study file; `scale` applies its `[scale.<name>]` table."""
    path = Path(path)
    if scale not in SCALES:
        raise StudyError(f"--scale must be one of {', '.join(SCALES)}, got {scale!r}")
    try:
        regular_file(path, "study file", max_bytes=MAX_STUDY_BYTES)
        text = path.read_text(encoding="utf-8")
    except ArtifactError as error:
        raise StudyError(str(error)) from None
    except OSError as error:
        raise StudyError(f"{path}: cannot read ({error.strerror or error})") from None
    except UnicodeDecodeError:
        raise StudyError(f"{path}: not a text file (not UTF-8)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise StudyError(f"{path}: not valid TOML: {error}") from None
    where = _Where(path, text)
    top = _take(where, data, "", None, TOP)
    head = _take(where, top["study"], "study", None, schema_of("study"))
    for name in top["scale"]:
        if name not in SCALES or name == "paper":
            raise where.error(
                f"unknown scale (known: {', '.join(SCALES[1:])})", "scale", None, name
            )
    study = Study(path, _name(where, head["name"], "study", None), head["title"], scale)
    reader = _Reader(where, study, top["scale"].get(scale, {}))
    for i, table in enumerate(top["pretrain"]):
        study.pretrains.append(reader.pretrain(i, table))
    for i, table in enumerate(top["sweep"]):
        study.sweeps.append(reader.sweep(i, table))
    for i, table in enumerate(top["tournament"]):
        study.tournaments.append(reader.tournament(i, table))
    study.reports.append(reader.report(top["report"]))
    return study


class _Reader:
    """A study file's tables as steps, each checked where it is written, at one scale
    (the scale's table shrinks and sets over each step's own values)."""

    def __init__(self, where: _Where, study: Study, scale_table: dict[str, Any]) -> None:
        self.where, self.study, self.scale = where, study, f"scale.{study.scale}"
        self.shrink = _take(where, scale_table, self.scale, None, schema_of("scale.NAME"))
        for key in self.shrink["set"]:  # each applies to some algorithm (and its sweeps)
            if key not in config_fields():
                known = ", ".join(sorted(config_fields()))
                raise where.error(f"--set: unknown key {key!r}; settable: {known}", self.scale,
                                  None, key, within="set")  # fmt: skip
        self.suffix = "" if study.scale == "paper" else f"-{study.scale}"

    def _own(self, steps: list[Any]) -> set[str]:
        """The names of `steps` as the file writes them (without the scale's suffix)."""
        return {step.name.removesuffix(self.suffix) for step in steps}

    def pretrain(self, i: int, table: dict[str, Any]) -> PretrainStep:
        where, shrink = self.where, self.shrink
        p = _take(where, table, "pretrain", i, schema_of("pretrain"))
        values = {**p["set"], **shrink["set"]}
        steps = shrink["pretrain_steps"] or p["steps"]
        _positive(where, "pretrain", i, rounds=p["rounds"], steps=steps)
        origin = _Origin(("pretrain", i), (self.scale, None), set(shrink["set"]))
        _check_values(where, origin, values, {}, (PRETRAIN_RESPONSE.algo,))
        name = _name(where, p["name"], "pretrain", i) + self.suffix
        game = _game(where, p["game"], "pretrain", i)
        return PretrainStep(name, game, p["rounds"], steps, values)

    def sweep(self, i: int, table: dict[str, Any]) -> SweepStep:
        where, shrink = self.where, self.shrink
        s = _take(where, table, "sweep", i, schema_of("sweep"))
        game = _game(where, s["game"], "sweep", i)
        if shrink["algos"] is not None:  # the scale's algorithms, where the sweep has them
            s["algos"] = [a for a in s["algos"] if a in shrink["algos"]] or s["algos"]
        # the scale's values where they apply: a PPO key shrinks the sweeps that train PPO
        reads = {f.name for a in s["algos"] if a in algorithms()
                 for f in dataclasses.fields(config_class(a))}  # fmt: skip
        scaled = {k: v for k, v in shrink["set"].items() if k in reads or not reads}
        values, axes = _split_axes({**s["set"], **scaled})
        env, env_axes = _split_axes(s["env"])
        axes.update({f"env.{k}": v for k, v in env_axes.items()})
        seeds = min(s["seeds"], shrink["seeds"]) if shrink["seeds"] else s["seeds"]
        steps = shrink["steps"] or s["steps"]
        _positive(where, "sweep", i, seeds=seeds, steps=steps)
        if s["init"] is not None and s["init"] not in self._own(self.study.pretrains):
            raise where.error(
                f"no pre-training named {s['init']!r} in this study", "sweep", i, "init"
            )
        step = SweepStep(
            _name(where, s["name"], "sweep", i) + self.suffix, game, tuple(map(str, s["algos"])),
            tuple(s["leaders"]), tuple(s["lambdas"]) if s["lambdas"] is not None else None,
            seeds, steps, values, axes, env, s["init"] + self.suffix if s["init"] else None,
            s["pack"], s["paired_seeds"],
        )  # fmt: skip
        _check_sweep(where, i, step, set(scaled), self.scale)
        if step.name in {x.name for x in self.study.sweeps}:
            raise where.error("another sweep has this name", "sweep", i, "name")
        return step

    def tournament(self, i: int, table: dict[str, Any]) -> TournamentStep:
        where = self.where
        named = {k: v for k, v in table.items() if k in ("kind", "sweep")}
        t = _take(where, named, "tournament", i, schema_of("tournament"))
        if t["sweep"] not in self._own(self.study.sweeps):
            raise where.error(
                f"no sweep named {t['sweep']!r} in this study", "tournament", i, "sweep"
            )
        options = {k: v for k, v in table.items() if k not in ("kind", "sweep")}
        options = _check_tournament(where, i, str(t["kind"]), options, self.shrink)
        return TournamentStep(t["kind"], t["sweep"] + self.suffix, options)

    def report(self, table: dict[str, Any]) -> ReportStep:
        where, study = self.where, self.study
        report = _take(where, table, "report", None, schema_of("report"))
        if report["unit"] not in ("seed", "game"):
            raise where.error("must be seed or game", "report", None, "unit")
        formats = [f.strip() for f in report["format"].split(",")]
        if not all(f in ("html", "pdf") for f in formats):
            raise where.error(f"use html, pdf or html,pdf, got {report['format']!r}", "report",
                              None, "format")  # fmt: skip
        for name in report["sweeps"] or []:
            if name not in self._own(study.sweeps):
                raise where.error(
                    f"no sweep named {name!r} in this study", "report", None, "sweeps"
                )
        names = report["sweeps"] or [s.name.removesuffix(self.suffix) for s in study.sweeps]
        title = study.title or study.name
        if study.scale == "quick":  # said on the first screen, not only in the provenance
            title = f"Smoke test, not a result: {title} (--scale quick)"
        return ReportStep(tuple(n + self.suffix for n in names), report["unit"], tuple(formats),
                          title, study.label)  # fmt: skip


def _name(where: _Where, value: str, table: str, index: int | None) -> str:
    try:
        return check_name(value)
    except ConfigError as error:
        raise where.error(str(error), table, index, "name") from None


def _game(where: _Where, value: str, table: str, index: int) -> str:
    try:
        return spec(value).id
    except UnknownEnvError as error:
        raise where.error(str(error), table, index, "game") from None


def _positive(where: _Where, table: str, index: int, **values: int) -> None:
    for key, value in values.items():
        if value < 1:
            raise where.error(f"must be ≥ 1, got {value}", table, index, key)


def _split_axes(values: dict[str, Any]) -> tuple[dict[str, Any], dict[str, tuple[Any, ...]]]:
    """Values and axes: a list is an axis, except a list of numbers for a tuple-valued
    key (hidden = [64, 64]), whose axis is a list of lists."""
    single, axes = {}, {}
    for key, value in values.items():
        if key in tuple_keys():
            if value and all(isinstance(v, list) for v in value):
                axes[key] = tuple(tuple(v) for v in value)
            else:
                single[key] = tuple(value) if isinstance(value, list) else value
        elif isinstance(value, list):
            axes[key] = tuple(value)
        else:
            single[key] = value
    return single, axes


@dataclass(frozen=True)
class _Origin:
    """Where a step's `set` values come from: its own table, or the scale's `set` for
    the keys the scale gives (so that an error names the line the value is on)."""

    own: tuple[str, int | None]
    scale: tuple[str, None]
    scale_keys: set[str]

    def of(self, key: str) -> tuple[str, int | None]:
        return self.scale if key in self.scale_keys else self.own


def _check_values(
    where: _Where,
    origin: _Origin,
    values: dict[str, Any],
    axes: dict[str, tuple[Any, ...]],
    algos: tuple[str, ...],
) -> None:
    """Each `set` value and axis as the library checks it, one key at a time, so that an
    error is reported at the key's own line."""
    for key, value in values.items():
        try:
            check_overrides({key: value}, algos)
        except ConfigError as error:
            raise where.error(str(error), *origin.of(key), key, "set") from None
    for key, choices in axes.items():
        if key.startswith("env."):
            continue
        try:
            check_axes({key: choices}, algos)
        except ConfigError as error:
            raise where.error(str(error), *origin.of(key), key, "set") from None


def _check_sweep(
    where: _Where, index: int, step: SweepStep, scale_keys: set[str], scale_table: str
) -> None:
    """The sweep's values as the library checks a sweep's grid, before anything runs."""
    for algo in step.algos:
        if algo not in algorithms():
            raise where.error(f"unknown algorithm {algo!r}; known: {', '.join(algorithms())}",
                              "sweep", index, "algos")  # fmt: skip
    if any(isinstance(x, bool) or x not in (0, 1) for x in step.leaders):
        raise where.error("leaders are 0 and 1", "sweep", index, "leaders")
    for lam in step.lambdas or ():
        if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not 0 <= lam < math.inf:
            raise where.error(f"a λ is a number ≥ 0, got {lam!r}", "sweep", index, "lambdas")
    if step.lambdas is not None and len(set(step.lambdas)) != len(step.lambdas):
        raise where.error("each λ once", "sweep", index, "lambdas")
    origin = _Origin(("sweep", index), (scale_table, None), scale_keys)
    _check_values(where, origin, step.values, step.axes, step.algos)
    for key, values in step.axes.items():
        if not key.startswith("env."):
            continue
        try:
            check_axes({key: values}, step.algos)
        except ConfigError as error:
            raise where.error(str(error), "sweep", index, key.removeprefix("env.")) from None
    try:
        check_game_options(step.game, step.env, step.axes)
    except ConfigError as error:
        raise where.error(str(error), "sweep", index, "env") from None
    try:  # all together too: a value may be refused beside another (an axis and a value)
        grid_of(step)
    except ConfigError as error:
        raise where.error(str(error), "sweep", index, "set") from None


def _check_tournament(
    where: _Where, index: int, kind_name: str, options: dict[str, Any], shrink: dict[str, Any]
) -> dict[str, Any]:
    kind = KINDS.get(kind_name)
    if kind is None or not kind.on_cli:
        known = ", ".join(k for k, v in KINDS.items() if v.on_cli)
        raise where.error(
            f"unknown kind {kind_name!r}; known: {known}", "tournament", index, "kind"
        )
    params = {o.name: o for o in kind.options()}
    for key, value in options.items():
        param = params.get(key)
        if param is None:
            raise where.error(f"{kind_name} takes no {key!r} (it takes {', '.join(params)})",
                              "tournament", index, key)  # fmt: skip
        expected = (
            (list,)
            if param.field == "settings"
            else (str, list)
            if key == "forces"
            else (param.type,)
        )
        if not isinstance(value, expected) or isinstance(value, bool):
            raise where.error(f"expected {_type_names(expected)}, got {value!r}",
                              "tournament", index, key)  # fmt: skip
        if param.field in ("games", "max_steps") and isinstance(value, int) and value < 1:
            raise where.error(f"must be ≥ 1, got {value}", "tournament", index, key)
    for name in ("games", "trials", "max_steps"):
        if shrink.get(name) and name in params:
            options[name] = min(options.get(name, params[name].default), shrink[name])
    return options


# Command lines ----------------------------------------------------------------------------
def _cli_value(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return ",".join(map(str, value))
    return str(value)


def _cli_axis(values: tuple[Any, ...]) -> str:
    if values and isinstance(values[0], tuple):
        return "/".join(",".join(map(str, v)) for v in values)
    return ",".join(map(str, values))


def command_line(step: PretrainStep | SweepStep | TournamentStep | ReportStep) -> list[str]:
    """A step as the `platform` command line that does the same (without --root, --db and
    the options of how it runs): what `study check` and `--dry-run` show."""
    if isinstance(step, PretrainStep):
        return ["pretrain", spec(step.game).short_name, "--name", step.name, "--rounds",
                str(step.rounds), "--steps", str(step.steps),
                *(f"--set={k}={_cli_value(v)}" for k, v in step.values.items())]  # fmt: skip
    if isinstance(step, SweepStep):
        line = ["sweep", spec(step.game).short_name, "--name", step.name, "--algo",
                ",".join(step.algos), "--leader", ",".join(map(str, step.leaders)), "--seeds",
                str(step.seeds), "--steps", str(step.steps)]  # fmt: skip
        if step.lambdas is not None:
            line += ["--lambda", ",".join(f"{x:g}" for x in step.lambdas)]
        line += [f"--set={k}={_cli_value(v)}" for k, v in step.values.items()]
        line += [f"--axis={k}={_cli_axis(v)}" for k, v in step.axes.items()]
        line += [f"--env-option={k}={v}" for k, v in step.env.items()]
        line += ["--init", step.init] if step.init else []
        line += ["--pack", str(step.pack)] if step.pack else []
        return line + (["--paired-seeds"] if step.paired_seeds else [])
    if isinstance(step, TournamentStep):
        line = ["tournament", step.kind, step.sweep]
        for key, value in step.options.items():
            flag = "--" + key.replace("_", "-")
            if isinstance(value, list) and key != "forces":
                line += [f"{flag}={v}" for v in value]
            else:
                line += [f"{flag}={_cli_value(value)}"]
        return line
    return ["report", *step.sweeps, "--separate", "--unit", step.unit, "--format",
            ",".join(step.formats), "--title", step.title, "--name", step.name]  # fmt: skip


def commands(study: Study, workers: int | None = None, no_ray: bool = False) -> list[list[str]]:
    """The study's steps as `platform` command lines, in order (`Study.steps`); the steps
    that train or play with the options of how they run."""
    run = (["--no-ray"] if no_ray else []) + ([f"--workers={workers}"] if workers else [])
    return [
        command_line(step) + (run if isinstance(step, (SweepStep, TournamentStep)) else [])
        for step in study.steps()
    ]


# Where a study stands -------------------------------------------------------------------
def study_status(study: Study, url: str | None, root: Path) -> list[dict[str, Any]]:
    """Each step: what it is, and how far the store has it (nothing is written)."""
    from sqlalchemy import select
    from sqlalchemy.orm import Session

    engine = None
    if url is not None:
        try:
            engine = open_store(url, create=False)
        except NoStoreError:  # nothing run yet: every step to do (other store errors: raised)
            engine = None
    rows: list[dict[str, Any]] = []
    try:
        stored: dict[str, Any] = {}
        if engine is not None:
            with Session(engine) as session:
                for sweep in session.scalars(select(Sweep)):
                    done = session.execute(
                        select(Run.setting, Run.seed_index).where(
                            Run.sweep_id == sweep.id, Run.status == "done"
                        )
                    ).all()
                    stored[sweep.name] = (sweep.grid, {tuple(row) for row in done})
        for p in study.pretrains:
            _, done = stored.get(p.name, ({}, set()))
            rows.append(_row("pretrain", p.name, len(done), 2 * p.rounds, "stages"))
        for s in study.sweeps:
            keys = {(r.setting.name, r.seed_index) for r in _sweep_runs(s)}
            done = stored.get(s.name, ({}, set()))[1] & keys
            rows.append(_row("sweep", s.name, len(done), len(keys), "runs"))
        tables = _tournaments(url) if engine is not None else []
        for t in study.tournaments:
            mine = [r for r in tables if r["kind"] == t.kind and r["sweep"] == t.sweep]
            stored_games = max((r["games_stored"] for r in mine), default=0)
            expected = max((r["games_expected"] for r in mine), default=0)
            row = _row("tournament", f"{t.kind} {t.sweep}", stored_games, expected, "games")
            if not mine:  # not started: how many games it will play is not known yet
                row.update(state="to do", progress="")
            rows.append(row)
        report = root / "reports" / f"report-{study.label}.html"
        rows.append({"step": "report", "what": str(report), "progress": "",
                     "state": "done" if report.is_file() else "to do"})  # fmt: skip
    finally:
        if engine is not None:
            engine.dispose()
    return rows


def _row(step: str, what: str, done: int, total: int, unit: str) -> dict[str, Any]:
    state = "done" if total and done >= total else ("to do" if done == 0 else "partly done")
    return {"step": step, "what": what, "progress": f"{done}/{total} {unit}", "state": state}


def grid_of(step: SweepStep) -> Any:
    """The sweep's grid (`make_grid`: checked as `platform sweep` checks its own); its
    seed scheme and starting pair are the store's (`sweep_request`)."""
    return make_grid(step.game, step.algos, step.leaders, step.lambdas, step.seeds, step.steps,
                     step.values, step.env, step.axes, step.paired_seeds)  # fmt: skip


def _sweep_runs(step: SweepStep) -> list[Any]:
    """The runs `platform sweep` makes of this step (a run is known here by its setting
    and seed index: its seed scheme and starting pair are the store's)."""
    return runs(grid_of(step), step.name)


def _tournaments(url: str | None) -> list[dict[str, Any]]:
    return tournament_table(url) if url is not None else []
