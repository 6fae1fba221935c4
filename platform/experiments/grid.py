"""Sweep grids: parsing the CLI's lists and enumerating runs (pure, no I/O).

The grid of a sweep is each algorithm once per point of the axes it spans (ST-MADDPG:
leader × λ) and of the grid's own axes (any config key, or a game option, with a list of
values), each for every seed. A run's seed derives from its setting and seed index (so
the same setting and seed index train the same run in any sweep; sweeps of earlier
releases keep the sweep name in it); a run is identified by the sha256 of its resolved
config. A stored grid grows: more seeds, settings or axis values add runs; a change to
what its runs share is refused with the difference.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import typing
from dataclasses import dataclass
from typing import Any

from stackarena.agents.config import (
    ALGORITHM_SPECS,
    AlgorithmConfig,
    algorithm,
    algorithms,
    config_class,
    config_fields,
    default_config,
    key_neutral,
)
from stackarena.envs import make, spec
from stackarena.platform.core.errors import ConfigError
from stackarena.platform.core.values import parse_assignments

# Fields the grid itself sets (or `--init` does); `--set` may change every other field.
MANAGED = {
    "algo",
    "leader",
    "lam",
    "seed",
    "device",
    "env_options",
    "steps",
    "init",
    "init_sha256",
}


def tuple_keys() -> set[str]:
    """Config keys whose value is a tuple (hidden): a list is their value, not an axis."""
    return {k for k, t in _field_types().items() if t == tuple[int, ...]}


def _field_types() -> dict[str, Any]:
    """Each config field's type, over every registered algorithm's config class."""
    configs = dict.fromkeys(s.config for s in ALGORITHM_SPECS.values())
    known = config_fields()
    return {k: t for c in configs for k, t in typing.get_type_hints(c).items() if k in known}


def _settable(algos: tuple[str, ...]) -> set[str]:
    """The keys `--set` may give `algos`' configs (any registered config's, without)."""
    fields_of = [{f.name for f in dataclasses.fields(config_class(a))} for a in algos]
    return (set().union(*fields_of) if algos else config_fields()) - MANAGED


def _check_settable(key: str, settable: set[str], algos: tuple[str, ...]) -> None:
    if key in ("init", "init_sha256"):
        raise ConfigError("--set init: a starting pair is chosen with --init NAME (a pre-training)")
    if key in config_fields() and key not in MANAGED and key not in settable:
        raise ConfigError(
            f"--set: {key!r} does not apply to {', '.join(algos)}; settable: "
            f"{', '.join(sorted(settable))}"
        )
    if key not in settable:
        raise ConfigError(f"--set: unknown key {key!r}; settable: {', '.join(sorted(settable))}")


def check_overrides(values: dict[str, Any], algos: tuple[str, ...] = ()) -> dict[str, Any]:
    """Config values (a study's `set`, the Python API's, `--set` once parsed) as their
    fields' types, each checked as its config checks it.

    With `algos`, a key that none of their configs has is refused, not dropped."""
    types, settable = _field_types(), _settable(algos)
    out: dict[str, Any] = {}
    for key, value in values.items():
        _check_settable(key, settable, algos)
        out[key] = _as_type(key, value, types[key])
    _check_values(out, algos)
    return out


def parse_overrides(pairs: list[str], algos: tuple[str, ...] = ()) -> dict[str, Any]:
    """`--set KEY=VALUE` pairs into checked config values (`check_overrides`)."""
    types, settable = _field_types(), _settable(algos)
    values: dict[str, Any] = {}
    for key, raw in parse_assignments(pairs, "--set").items():
        _check_settable(key, settable, algos)
        if not raw:
            raise ConfigError(f"--set {key}: empty value", key)
        values[key] = _coerce(key, raw, types[key])
    return check_overrides(values, algos)


def _check_values(values: dict[str, Any], algos: tuple[str, ...]) -> None:
    """Each value as its config checks it (choices, ranges), before anything is written."""
    for algo in algos or algorithms():
        cls = config_class(algo)
        own = {f.name for f in dataclasses.fields(cls)}
        for key, value in values.items():
            if key not in own:
                continue
            fields: dict[str, Any] = {"algo": algo, key: value}
            if algorithm(algo).stackelberg:
                fields["leader"] = 0
            try:
                cls(**fields)
            except ValueError as error:
                raise ConfigError(f"--set {key}={_shown(value)}: {error}", key) from None


def _shown(value: Any) -> str:
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


def _coerce(key: str, raw: str, kind: Any) -> Any:
    """Command-line text as the field's type."""
    try:
        if kind is int:
            return int(raw)
        if kind is float:
            return float(raw)
        if kind == tuple[int, ...]:
            return tuple(int(x) for x in raw.split(","))
        if kind == (float | None):
            return None if raw.lower() == "none" else float(raw)
        if kind is str:
            return raw
        if kind is bool:
            truth = {"true": True, "1": True, "false": False, "0": False}
            if raw.lower() not in truth:
                raise ValueError
            return truth[raw.lower()]
    except ValueError:
        raise ConfigError(
            f"--set {key}: {raw!r} is not a valid {getattr(kind, '__name__', kind)}", key
        ) from None
    raise ConfigError(f"--set {key}: cannot be set from the command line", key)


def _as_type(key: str, value: Any, kind: Any) -> Any:
    """A typed value (TOML's, Python's) as the field's type: an integer where a number
    is asked for becomes a float, a list of integers a tuple; anything else is refused."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is int and number and float(value).is_integer():
        return int(value)
    if kind in (float, float | None) and number and math.isfinite(value):
        return float(value)
    if kind == (float | None) and value is None:
        return None
    if kind == tuple[int, ...] and _integers(value):
        return tuple(value)
    if kind in (str, bool) and type(value) is kind:
        return value
    raise ConfigError(
        f"--set {key}: {_shown(value)!r} is not a valid {getattr(kind, '__name__', kind)}", key
    )


def _integers(value: Any) -> bool:
    """A non-empty list or tuple of integers (not booleans)."""
    return (
        isinstance(value, (list, tuple))
        and bool(value)
        and all(isinstance(x, int) and not isinstance(x, bool) for x in value)
    )


def check_axes(
    axes: dict[str, tuple[Any, ...]], algos: tuple[str, ...] = ()
) -> dict[str, tuple[Any, ...]]:
    """Grid axes (a config key, or `env.OPTION`: a game option) and their typed values,
    each value checked as `check_overrides` checks a `--set` value (a game option's values
    are the game's to check: `check_game_options`). One value is an axis too: a sweep
    grows along it later (more values add runs)."""
    out: dict[str, tuple[Any, ...]] = {}
    for key, values in axes.items():
        if key.startswith(ENV_AXIS):
            if not key.removeprefix(ENV_AXIS):
                raise ConfigError(f"--axis {key}: name the game option, e.g. env.force_ratio", key)
        elif key in MANAGED:
            raise ConfigError(f"--axis {key}: the grid sets {key} itself (--algo, --leader, "
                              "--lambda, --seeds, --steps)")  # fmt: skip
        else:
            try:
                values = tuple(check_overrides({key: v}, algos)[key] for v in values)
            except ConfigError as error:  # said as the axis's, not as a --set's
                raise ConfigError(f"--axis {key}: {str(error).split(': ', 1)[-1]}", key) from None
        if not values:
            raise ConfigError(f"--axis {key}: give at least one value", key)
        if len(set(values)) != len(values):
            shown = ", ".join(map(_shown, values))
            raise ConfigError(f"--axis {key}: give each value once, got {shown}", key)
        out[key] = tuple(values)
    return out


def parse_axes(pairs: list[str], algos: tuple[str, ...] = ()) -> dict[str, tuple[Any, ...]]:
    """`--axis KEY=V1,V2` pairs into checked axes (`check_axes`). Values of a
    tuple-valued key (hidden) are separated by '/' (`hidden=64,64/256,256`), others by ','."""
    types = _field_types()
    keys = [pair.partition("=")[0].strip() for pair in pairs]
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        raise ConfigError(f"--axis {twice[0]} given twice: give its values in one --axis "
                        f"{twice[0]}=A,B")  # fmt: skip
    axes: dict[str, tuple[Any, ...]] = {}
    for key, raw in parse_assignments(pairs, "--axis").items():
        if key.startswith(ENV_AXIS):
            items = raw.split(",")
            axes[key] = tuple(parse_env_options([f"x={v.strip()}"])["x"] for v in items)
        elif key in MANAGED or key not in types:
            axes[key] = tuple(raw.split(","))  # refused by check_axes, in its words
        else:
            items = raw.split("/") if types[key] == tuple[int, ...] else raw.split(",")
            try:
                axes[key] = tuple(_coerce(key, v.strip(), types[key]) for v in items)
            except ConfigError as error:
                raise ConfigError(f"--axis {key}: {str(error).split(': ', 1)[-1]}", key) from None
    return check_axes(axes, algos)


def check_game_options(
    env_id: str, options: dict[str, Any], axes: dict[str, tuple[Any, ...]] | None = None
) -> None:
    """The game options (`--env-option`) and each value of a game-option axis
    (`--axis env.NAME=…`) as the game itself checks them, in one line."""
    trials = [("--env-option", options)]
    for key, values in (axes or {}).items():
        if key.startswith(ENV_AXIS):
            trials += [(f"--axis {key}", {**options, _axis_label(key): v}) for v in values]
    for what, given in trials:
        try:
            make(env_id, **given).close()
        except (TypeError, ValueError) as error:
            raise ConfigError(f"{what}: {error}") from None


def make_grid(
    game: str,
    algos: tuple[str, ...],
    leaders: tuple[int, ...] = (0, 1),
    lambdas: tuple[float, ...] | None = None,
    seeds: int = 3,
    steps: int = 100_000,
    overrides: dict[str, Any] | None = None,
    env_options: dict[str, Any] | None = None,
    axes: dict[str, tuple[Any, ...]] | None = None,
    paired_seeds: bool = False,
) -> Grid:
    """A sweep's grid from typed values, every value checked (one ConfigError, or
    UnknownEnvError for the game, naming the option): what `platform sweep` parses its
    options into and a study's sweep gives. `lambdas` None: the game's (the paper's)."""
    env_id = spec(game).id
    for algo in algos:
        if algo not in algorithms():
            raise ConfigError(
                f"--algo: unknown algorithm {algo!r}; known: {', '.join(algorithms())}"
            )
    if not algos:
        raise ConfigError("--algo: name at least one algorithm")
    if any(isinstance(x, bool) or x not in (0, 1) for x in leaders):
        raise ConfigError(f"--leader: leaders are 0 and 1, got {','.join(map(str, leaders))}")
    lams = spec(env_id).lambdas if lambdas is None else lambdas
    for lam in lams:
        if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not 0 <= lam < math.inf:
            raise ConfigError(f"--lambda: a λ is a number ≥ 0, got {lam!r}")
    if len(set(lams)) != len(lams):
        raise ConfigError("--lambda: give each λ once")
    for what, value in (("--seeds", seeds), ("--steps", steps)):
        if value < 1:
            raise ConfigError(f"{what} must be ≥ 1, got {value}")
    values = check_overrides(overrides or {}, algos)
    options = dict(env_options or {})
    spanned = check_axes(axes or {}, algos)
    for key in spanned:
        if key in values or key.removeprefix(ENV_AXIS) in options:
            raise ConfigError(f"--axis {key}: also given a single value (--set/--env-option)")
    check_game_options(env_id, options, spanned)
    scheme = "paired" if paired_seeds else "setting"
    grid = Grid(env_id, algos, tuple(int(x) for x in leaders), tuple(float(x) for x in lams),
                seeds, steps, values, options, spanned, scheme)  # fmt: skip
    # the game-dependent checks, before anything is stored: every setting's first seed (a
    # grid of one seed: the checks take time and memory by settings, not by runs)
    for run in runs(dataclasses.replace(grid, seeds=1), ""):
        run.config.check_for_game(spec(env_id).reward_bound)
    return grid


def parse_env_options(pairs: list[str]) -> dict[str, Any]:
    """`--env-option KEY=VALUE` pairs; numbers become numbers."""
    out: dict[str, Any] = {}
    for key, raw in parse_assignments(pairs, "--env-option").items():
        try:
            number = float(raw)
            out[key] = int(number) if number.is_integer() and "." not in raw else number
        except ValueError:
            out[key] = raw
    return out


@dataclass(frozen=True)
class Setting:
    """One algorithm setting of the grid, with its values of the grid's own axes."""

    algo: str
    leader: int | None = None
    lam: float | None = None
    extra: tuple[tuple[str, Any], ...] = ()  # (axis, value) of the grid's own axes

    @property
    def name(self) -> str:
        if self.leader is None:
            base = self.algo
        elif self.lam is None:
            base = f"{self.algo}-leader{self.leader}"
        else:
            base = f"{self.algo}-leader{self.leader}-lam{self.lam:g}"
        return base + "".join(f"-{_axis_label(k)}{_value_label(v)}" for k, v in self.extra)


ENV_AXIS = "env."  # an axis over a game option: "env.force_ratio"
# a run's seed from its setting and seed index (or, before, its sweep's name too), or, for
# paired seeds, from its seed index alone: seed index i has one seed in every setting, so
# the settings of an ablation start from the same networks and warm-up data


def _axis_label(axis: str) -> str:
    return axis.removeprefix(ENV_AXIS)


def _value_label(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return "x".join(map(str, value))
    return f"{value:g}" if isinstance(value, float) else str(value)


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: its setting, seed and fully resolved config."""

    setting: Setting
    seed_index: int
    config: AlgorithmConfig
    env_id: str

    @property
    def key(self) -> str:
        config = self.config.to_dict()
        config.pop("device")  # the same run on CPU or GPU
        for name, neutral in key_neutral(type(self.config)).items():
            if config.get(name) == neutral:
                config.pop(name)
        payload = {"env_id": self.env_id, "config": config}
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class Grid:
    env_id: str
    algos: tuple[str, ...]
    leaders: tuple[int, ...]
    lambdas: tuple[float, ...]
    seeds: int
    steps: int
    overrides: dict[str, Any]
    env_options: dict[str, Any]
    # the grid's own axes: a config key or "env.<game option>" → its values
    axes: dict[str, tuple[Any, ...]] = dataclasses.field(default_factory=dict)
    seed_scheme: str = "setting"

    def settings(self) -> list[Setting]:
        """Each algorithm once per point of the axes it spans (its registry entry) and of
        the grid's own axes that it reads."""
        out = []
        for algo in self.algos:
            # the grid's own axes, but those over a key the algorithm never reads (the
            # Stackelberg solve's, for MADDPG): it trains once, at that key's default
            points: list[tuple[tuple[str, Any], ...]] = [()]
            for axis, values in self.axes.items():
                if axis not in algorithm(algo).ignores:
                    points = [(*p, (axis, v)) for p in points for v in values]
            axes = algorithm(algo).axes
            leaders: tuple[int | None, ...] = self.leaders if "leader" in axes else (None,)
            lambdas: tuple[float | None, ...] = self.lambdas if "lam" in axes else (None,)
            out += [
                Setting(algo, leader, lam, point)
                for leader in leaders
                for lam in lambdas
                for point in points
            ]
        return out

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["overrides"] = _plain(self.overrides)
        out["axes"] = {k: [_plain(v) for v in vs] for k, vs in self.axes.items()}
        return json.loads(json.dumps(out))

    @classmethod
    def from_json(cls, stored: dict[str, Any]) -> Grid:
        """A stored grid (`to_json`; a store's migrations make an earlier release's
        grid name its axes and seed scheme)."""
        return cls(
            stored["env_id"],
            tuple(stored["algos"]),
            tuple(int(x) for x in stored["leaders"]),
            tuple(float(x) for x in stored["lambdas"]),
            int(stored["seeds"]),
            int(stored["steps"]),
            _typed(stored["overrides"]),
            dict(stored["env_options"]),
            {k: tuple(_typed({k: v})[k] for v in vs) for k, vs in stored["axes"].items()},
            stored["seed_scheme"],
        )


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return list(value) if isinstance(value, tuple) else value


def _typed(overrides: dict[str, Any]) -> dict[str, Any]:
    """Stored override values back as their config types (lists → tuples)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}


def merge_grids(stored: dict[str, Any], grid: Grid) -> Grid:
    """The stored grid grown by `grid`: more seeds, algorithms, leaders, λs or axis values
    are added (the stored grid's seed scheme kept). A change to what the existing runs
    share is refused with the difference: ConfigError."""
    old = Grid.from_json(stored)
    new = dataclasses.replace(grid, seed_scheme=old.seed_scheme)
    differences = []
    if grid.seed_scheme == "paired" != old.seed_scheme:
        differences.append("--paired-seeds: the stored sweep's seeds are not paired")
    differences += [
        f"{label}: {before!r} → {after!r}"
        for label, before, after in [
            ("game", old.env_id, new.env_id),
            ("steps", old.steps, new.steps),
            ("axes", sorted(old.axes), sorted(new.axes)),
        ]
        if before != after
    ]
    for what, before, after in [("--set", old.overrides, new.overrides),
                                ("game option", old.env_options, new.env_options)]:  # fmt: skip
        for key in sorted(set(before) | set(after)):
            if before.get(key) != after.get(key):
                differences.append(
                    f"{what} {key}: {before.get(key, '(default)')!r} → "
                    f"{after.get(key, '(default)')!r}"
                )
    if differences:
        raise ConfigError("; ".join(differences))
    return dataclasses.replace(
        old,
        algos=_union(old.algos, new.algos),
        leaders=_union(old.leaders, new.leaders),
        lambdas=_union(old.lambdas, new.lambdas),
        seeds=max(old.seeds, new.seeds),
        axes={k: _union(v, new.axes[k]) for k, v in old.axes.items()},
    )


def _union(a: tuple, b: tuple) -> tuple:
    return tuple(dict.fromkeys((*a, *b)))


def single_grid_json(
    env_id: str, steps: int, overrides: dict[str, Any], algo: str, **identity: Any
) -> dict[str, Any]:
    """The grid row of a sweep whose runs are not a grid's (pre-training stages, best
    responses): `algo` runs of `steps` with `overrides`, and what identifies it."""
    return {
        **identity,
        "env_id": env_id,
        "steps": steps,
        "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()},
        "algos": [algo],
        "leaders": [],
        "lambdas": [],
        "seeds": 1,
        "env_options": {},
    }


def exploit_name(sweep: str, role: int) -> str:
    """The sweep of the best responses against `sweep`'s role-`role` agents."""
    return f"{sweep}-exploit{role}"


def derive_seed(*parts: object) -> int:
    """A 31-bit seed from its parts (a setting and a seed index, a stage, …): the same on
    every machine and in every process."""
    digest = hashlib.sha256("/".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def runs(grid: Grid, sweep_name: str, device: str = "cpu") -> list[RunSpec]:
    """Every run of the grid: each setting × seed index, with its seed drawn by the
    grid's seed scheme ("setting": from the setting and the index; "paired": from the
    index alone, the same in every setting; "sweep": also from the sweep's name, as the
    sweeps of the first releases drew theirs) and its full config."""
    out = []
    for setting in grid.settings():
        config_axes = {k: v for k, v in setting.extra if not k.startswith(ENV_AXIS)}
        env_axes = {_axis_label(k): v for k, v in setting.extra if k.startswith(ENV_AXIS)}
        for index in range(grid.seeds):
            seed_of: tuple[object, ...] = (setting.name, index)
            if grid.seed_scheme == "sweep":
                seed_of = (sweep_name, *seed_of)
            elif grid.seed_scheme == "paired":
                seed_of = ("paired", index)
            values: dict[str, Any] = {
                **grid.overrides,
                **config_axes,
                "steps": grid.steps,
                "seed": derive_seed(*seed_of),
                "device": device,
                "env_options": {**grid.env_options, **env_axes},
            }
            if setting.leader is not None:
                values["leader"] = setting.leader
            if setting.lam is not None:
                values["lam"] = setting.lam
            try:
                config = default_config(grid.env_id, setting.algo, **values)
            except (TypeError, ValueError) as error:
                raise ConfigError(str(error), getattr(error, "field", None)) from None
            out.append(RunSpec(setting, index, config, grid.env_id))
    return out
