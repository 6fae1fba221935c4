"""`platform demo`: a few games of a StackArena game between its scripted players."""

from __future__ import annotations

from typing import Annotated

import typer

from stackarena.envs import UnknownEnvError, make, spec
from stackarena.platform.cli.common import MORE, UsageError
from stackarena.platform.experiments.grid import ConfigError, parse_env_options


def register(app: typer.Typer) -> None:
    app.command("demo", rich_help_panel=MORE)(demo)


def demo(
    env: Annotated[str, typer.Argument(help="Env id or short name.")] = "cartpoles",
    games: Annotated[int, typer.Option(min=1, help="Games to play.")] = 5,
    seed: Annotated[int, typer.Option(help="Seed of the first game.")] = 0,
    env_option: Annotated[
        list[str] | None, typer.Option("--env-option", help="Game argument KEY=VALUE (repeatable).")
    ] = None,
) -> None:
    """Play GAMES games between the game's two scripted players; print scores.

    cartpoles: random pushes against the balancer; hopper: a motionless hopper against
    random pushes on its foot; fencing: the heuristic protector against the straight-in
    attacker. Example: platform demo cartpoles --games 2 --env-option force_ratio=0.3
    """
    # (loads PyTorch: imported here so that --help does without)
    from stackarena.agents.scripted import make_scripted  # imports torch: not for --help

    try:
        env_spec = spec(env)
        game = make(env_spec.id, **parse_env_options(env_option or []))
    except (UnknownEnvError, ConfigError) as error:
        raise UsageError(str(error)) from None
    except (TypeError, ValueError) as error:
        raise UsageError(f"--env-option: {error}") from None
    agents = game.possible_agents
    names = env_spec.demo_players
    for index in range(games):
        game_seed = seed + index
        players = [
            make_scripted(name, env_spec.id, game.action_space(agent), 2 * game_seed + i)
            for i, (name, agent) in enumerate(zip(names, agents, strict=True))
        ]
        obs, _ = game.reset(seed=game_seed)
        score = 0.0
        infos: dict = {}
        while game.agents:
            actions = {a: p.act(obs[a][None])[0] for a, p in zip(agents, players, strict=True)}
            obs, rewards, _, _, infos = game.step(actions)
            score += float(rewards[agents[0]])
        outcome = infos[agents[0]]["outcome"]
        typer.echo(
            f"game {index}: {names[0]} vs {names[1]}  score {score:+9.1f}  "
            f"length {game.steps:4d}  winner {outcome}"
        )
