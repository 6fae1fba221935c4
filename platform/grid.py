"""Sweep grids: parsing the CLI's lists and enumerating runs (pure, no I/O).

The grid of a sweep is the MADDPG baseline plus ST-MADDPG for each leader × λ, each for
every seed. Run seeds derive from the sweep name, the setting and the seed index; a run
is identified by the sha256 of its resolved config.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import typing
from dataclasses import dataclass
from typing import Any

from stackarena.agents.config import (
    ALGORITHMS,
    CONFIG_FIELDS,
    KEY_NEUTRAL,
    MADDPGConfig,
    PPOConfig,
    algorithm,
    config_class,
    default_config,
)
from stackarena.platform.errors import GridError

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
_NUMBER = re.compile(r"[0-9]+(\.[0-9]*)?([eE][+-]?[0-9]+)?|\.[0-9]+([eE][+-]?[0-9]+)?")


def parse_number_list(text: str, what: str, integer: bool = False) -> list[float]:
    """'50,500,1000' → [50.0, 500.0, 1000.0]; ASCII digits only, finite, ≥ 0, no repeats."""
    items = text.split(",")
    values: list[float] = []
    for item in items:
        item = item.strip()
        if not item:
            raise GridError(f"{what}: empty entry in {text!r}")
        if not item.isascii() or not _NUMBER.fullmatch(item):
            raise GridError(f"{what}: {item!r} is not a non-negative number (ASCII digits)")
        value = float(item)
        if not math.isfinite(value):
            raise GridError(f"{what}: {item!r} is not finite")
        if integer and value != int(value):
            raise GridError(f"{what}: {item!r} is not an integer")
        if value in values:
            raise GridError(f"{what}: {item!r} appears twice")
        values.append(value)
    return values


def parse_assignments(pairs: list[str], what: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise GridError(f"{what}: expected KEY=VALUE, got {pair!r}")
        out[key.strip()] = value.strip()
    return out


def _field_types() -> dict[str, Any]:
    return {**typing.get_type_hints(PPOConfig), **typing.get_type_hints(MADDPGConfig)}


def parse_overrides(pairs: list[str], algos: tuple[str, ...] = ()) -> dict[str, Any]:
    """`--set KEY=VALUE` pairs into typed config values.

    With `algos`, a key that none of their configs has is refused, not dropped."""
    types = _field_types()
    fields_of = {a: {f.name for f in dataclasses.fields(config_class(a))} for a in algos}
    settable = set().union(*fields_of.values()) - MANAGED if algos else CONFIG_FIELDS - MANAGED
    out: dict[str, Any] = {}
    for key, raw in parse_assignments(pairs, "--set").items():
        if key in ("init", "init_sha256"):
            raise GridError(
                "--set init: a starting pair is chosen with --init NAME (a pre-training)"
            )
        if key in CONFIG_FIELDS and key not in MANAGED and key not in settable:
            raise GridError(
                f"--set: {key!r} does not apply to {', '.join(algos)}; settable: "
                f"{', '.join(sorted(settable))}"
            )
        if key not in settable:
            raise GridError(f"--set: unknown key {key!r}; settable: {', '.join(sorted(settable))}")
        if not raw:
            raise GridError(f"--set {key}: empty value")
        out[key] = _coerce(key, raw, types[key])
    _check_values(out, algos)
    return out


def _check_values(values: dict[str, Any], algos: tuple[str, ...]) -> None:
    """Each value as its config checks it (choices, ranges), before anything is written."""
    for algo in algos or ALGORITHMS:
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
                raise GridError(f"--set {key}={value}: {error}") from None


def _coerce(key: str, raw: str, kind: Any) -> Any:
    try:
        if kind is int:
            return int(raw)
        if kind is float:
            value = float(raw)
            if not math.isfinite(value):
                raise ValueError
            return value
        if kind == tuple[int, ...]:
            return tuple(int(x) for x in raw.split(","))
        if kind == (float | None):
            return None if raw.lower() == "none" else float(raw)
        if kind is str:
            return raw
    except ValueError:
        raise GridError(
            f"--set {key}: {raw!r} is not a valid {getattr(kind, '__name__', kind)}"
        ) from None
    raise GridError(f"--set {key}: cannot be set from the command line")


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
    """One algorithm setting of the grid."""

    algo: str
    leader: int | None = None
    lam: float | None = None

    @property
    def name(self) -> str:
        if self.leader is None:
            return self.algo
        if self.lam is None:
            return f"{self.algo}-leader{self.leader}"
        return f"{self.algo}-leader{self.leader}-lam{self.lam:g}"


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: its setting, seed and fully resolved config."""

    setting: Setting
    seed_index: int
    config: MADDPGConfig | PPOConfig
    env_id: str

    @property
    def key(self) -> str:
        config = self.config.to_dict()
        config.pop("device")  # the same run on CPU or GPU
        for name, neutral in KEY_NEUTRAL.items():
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

    def settings(self) -> list[Setting]:
        """Each algorithm once per point of the axes it spans (its registry entry)."""
        out = []
        for algo in self.algos:
            axes = algorithm(algo).axes
            leaders: tuple[int | None, ...] = self.leaders if "leader" in axes else (None,)
            lambdas: tuple[float | None, ...] = self.lambdas if "lam" in axes else (None,)
            out += [Setting(algo, leader, lam) for leader in leaders for lam in lambdas]
        return out

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["overrides"] = {
            k: list(v) if isinstance(v, tuple) else v for k, v in self.overrides.items()
        }
        return json.loads(json.dumps(out))


def single_grid_json(
    env_id: str, steps: int, overrides: dict[str, Any], **identity: Any
) -> dict[str, Any]:
    """The grid row of a sweep whose runs are not a grid's (pre-training stages, best
    responses): MADDPG runs of `steps` with `overrides`, and what identifies it."""
    return {
        **identity,
        "env_id": env_id,
        "steps": steps,
        "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()},
        "algos": ["maddpg"],
        "leaders": [],
        "lambdas": [],
        "seeds": 1,
        "env_options": {},
    }


def exploit_name(sweep: str, role: int) -> str:
    """The sweep of the best responses against `sweep`'s role-`role` agents."""
    return f"{sweep}-exploit{role}"


def derive_seed(*parts: object) -> int:
    """A 31-bit seed from the sweep name, setting and seed index (stable across runs)."""
    digest = hashlib.sha256("/".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def runs(grid: Grid, sweep_name: str, device: str = "cpu") -> list[RunSpec]:
    out = []
    for setting in grid.settings():
        for index in range(grid.seeds):
            values: dict[str, Any] = {
                **grid.overrides,
                "steps": grid.steps,
                "seed": derive_seed(sweep_name, setting.name, index),
                "device": device,
                "env_options": dict(grid.env_options),
            }
            if setting.leader is not None:
                values["leader"] = setting.leader
            if setting.lam is not None:
                values["lam"] = setting.lam
            try:
                config = default_config(grid.env_id, setting.algo, **values)
            except (TypeError, ValueError) as error:
                raise GridError(str(error)) from None
            out.append(RunSpec(setting, index, config, grid.env_id))
    return out
