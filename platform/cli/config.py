"""`platform config`: the config a sweep would train with, each value with its source."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from stackarena.agents.config import algorithms, config_sources
from stackarena.envs import UnknownEnvError, spec
from stackarena.platform.cli.common import MORE, UsageError
from stackarena.platform.core.errors import ConfigError
from stackarena.platform.experiments.grid import parse_overrides


def register(app: typer.Typer) -> None:
    app.command("config", rich_help_panel=MORE)(config)


def config(
    game: Annotated[str, typer.Argument(help="cartpoles, hopper or fencing.")],
    algo: Annotated[str, typer.Option(help=f"{', '.join(algorithms())}.")] = algorithms()[0],
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="KEY=VALUE, as `platform sweep --set`.")
    ] = None,
    study: Annotated[
        Path | None, typer.Option(help="A study file whose sweep's `set` applies too.")
    ] = None,
    scale: Annotated[str, typer.Option(help="The study's scale (paper, quick, machine).")] = (
        "paper"
    ),
    sweep: Annotated[
        str | None,
        typer.Option(help="The study's sweep (default: its first of GAME that trains --algo)."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON rows instead.")] = False,
) -> None:
    """Print every config key of --algo on GAME as a sweep would resolve it, and where
    each value comes from: the config's default, the game (the paper's values), a study
    (--study, --scale, --sweep) or --set. λ and the leader are the setting's
    (`platform sweep --lambda/--leader`), shown at their defaults.

    Example: platform config cartpoles --algo st-maddpg --set lr=3e-4
    """
    try:
        env_id = spec(game).id
        if algo not in algorithms():
            raise ConfigError(
                f"--algo: unknown algorithm {algo!r}; known: {', '.join(algorithms())}"
            )
        layers: list[tuple[str, dict[str, Any]]] = []
        if study is not None:
            layers.append(_study_layer(study, scale, sweep, env_id, algo))
        elif sweep is not None:
            raise ConfigError("--sweep names a sweep of --study")
        layers.append(("--set", parse_overrides(list(set_ or []), (algo,))))
        rows = config_sources(env_id, algo, layers)
    except (ConfigError, UnknownEnvError, ValueError) as error:
        raise UsageError(str(error)) from None
    if as_json:
        typer.echo(json.dumps([{"key": k, "value": _plain(v), "from": s} for k, v, s in rows]))
        return
    typer.echo(f"{algo} on {env_id}:")
    width = max(len(k) for k, _, _ in rows)
    for key, value, source in rows:
        typer.echo(f"  {key:{width}s}  {_plain(value)!s:24s}  {source}")


def _study_layer(
    path: Path, scale: str, name: str | None, env_id: str, algo: str
) -> tuple[str, dict[str, Any]]:
    # (loads PyTorch, Ray: imported here so that --help does without)
    from stackarena.platform.studies.study import load_study

    loaded = load_study(path, scale)
    for step in loaded.sweeps:
        values = {**step.values, "steps": step.steps}
        if step.env:
            values["env_options"] = step.env
        if name is not None and step.name == name:
            if spec(step.game).id != env_id:
                raise ConfigError(f"--sweep {name} trains {step.game}, not {env_id}")
            return f"study {step.name}", values
        if name is None and spec(step.game).id == env_id and algo in step.algos:
            return f"study {step.name}", values
    which = f"no sweep {name!r}" if name else f"no sweep of {env_id} that trains {algo}"
    raise ConfigError(f"--study {path.name} (scale {scale}): {which}")


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value
