"""`platform demo`: a few games of a StackArena game between scripted players."""

from __future__ import annotations

from typing import Annotated

import numpy as np
import typer

from stackarena.envs import UnknownEnvError, make


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)


def demo(
    env: Annotated[str, typer.Argument(help="Env id or short name.")] = "cartpoles",
    games: Annotated[int, typer.Option(min=1, help="Games to play.")] = 5,
    seed: Annotated[int, typer.Option(help="Seed of the first game.")] = 0,
    force_ratio: Annotated[float, typer.Option(help="Player 0's max force / player 1's.")] = 1.0,
) -> None:
    """Play GAMES games of random pushes against a balancing controller; print scores."""
    from stackarena.agents.scripted import CartpoleBalancer  # imports torch: not for --help
    from stackarena.platform.cli import UsageError

    try:
        game = make(env, force_ratio=force_ratio)
    except (UnknownEnvError, ValueError) as error:
        raise UsageError(str(error)) from None
    rng = np.random.default_rng(seed)
    balancer = CartpoleBalancer(game.action_space("player_1"))
    for index in range(games):
        obs, _ = game.reset(seed=seed + index)
        score = 0.0
        infos: dict = {}
        while game.agents:
            push = rng.uniform(-1, 1, 1).astype(np.float32)
            hold = balancer.act(obs["player_1"][None])[0]
            obs, rewards, _, _, infos = game.step({"player_0": push, "player_1": hold})
            score += rewards["player_0"]
        outcome = infos["player_0"]["outcome"]
        typer.echo(
            f"game {index}: random pusher vs balancer  score {score:+7.0f}  "
            f"length {game.steps:4d}  winner {outcome}"
        )
