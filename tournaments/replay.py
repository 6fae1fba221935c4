"""Draw one stored game from its trajectory file."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from sqlalchemy.orm import Session

from stackarena.platform.grid import GridError
from stackarena.platform.store import Game, open_store


def draw_game(url: str, root: Path, game_id: int, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stackarena.envs import make

    engine = open_store(url)
    with Session(engine) as session:
        game = session.get(Game, game_id)
        if game is None:
            raise GridError(f"no game {game_id} in the store")
        if game.trajectory is None:
            raise GridError(f"game {game_id} has no stored trajectory (see --trajectories)")
        path, sha, env_id = root / game.trajectory, game.sha256, game.env_id
        title = (
            f"game {game_id}: {game.p0} vs {game.p1} ({game.setting}), "
            f"score {game.score:+g}, {game.length} steps, {game.outcome}"
        )
    engine.dispose()
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != sha:
        raise GridError(f"trajectory {path} does not match its sha256")
    with np.load(path) as arrays:
        state, reward = arrays["state"], arrays["reward"]
    labels = getattr(type(make(env_id)), "state_labels", None) or [
        f"state[{i}]" for i in range(state.shape[1])
    ]
    dt = make(env_id).dt
    t = np.arange(len(state)) * dt
    shown = [i for i in range(state.shape[1]) if "fallen" not in labels[i]][:8]
    fig, axes = plt.subplots(len(shown) + 1, 1, figsize=(9, 1.4 * (len(shown) + 1)), sharex=True)
    for ax, i in zip(axes, shown, strict=False):
        ax.plot(t, state[:, i], lw=1)
        ax.set_ylabel(labels[i], rotation=0, ha="right", fontsize=8)
    axes[-1].plot(t, np.cumsum(reward), color="black", lw=1)
    axes[-1].set_ylabel("player 0\nscore", rotation=0, ha="right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
