"""Replaying one stored game: a picture of its state over time, or a video of the scene.

A video re-plays the game in MuJoCo from its seed and stored actions (the physics is
deterministic, so the replay retraces the stored states; this is checked as it goes)
and draws each step with MuJoCo's renderer.
"""

from __future__ import annotations

import hashlib
import io
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from stackarena.envs import arguments, env_class, make
from stackarena.platform.core.errors import ArtifactError, ConfigError, regular_file
from stackarena.platform.core.store import Game, confined, open_store

PICTURES = (".png", ".pdf", ".svg")
VIDEOS = (".mp4", ".gif")
TRAJECTORY_KEYS = ("state", "act0", "act1", "reward")  # what a replay reads (play writes obs too)


@dataclass(frozen=True)
class StoredGame:
    id: int
    env_id: str
    env_options: dict[str, Any]
    seed: int
    title: str
    arrays: dict[str, np.ndarray]


def load_game(url: str, root: Path, game_id: int) -> StoredGame:
    """A stored game's trajectory (its sha256 checked) and what is needed to replay it."""
    engine = open_store(url, create=False)
    with Session(engine) as session:
        game = session.get(Game, game_id)
        if game is None:
            raise ConfigError(f"no game {game_id} in the store (see `platform games TOURNAMENT`)")
        if game.trajectory is None:
            raise ConfigError(f"game {game_id} has no stored trajectory (see --trajectories)")
        path, sha, env_id = confined(root, game.trajectory), game.sha256, game.env_id
        size = game.bytes
        takes = set(arguments(env_id))
        options = {
            **game.tournament.sweep.grid.get("env_options", {}),
            **{k: v for k, v in (game.stats or {}).items() if k in takes},
        }
        title = (
            f"game {game_id}: {game.p0} vs {game.p1} ({game.setting}), "
            f"score {game.score:+g}, {game.length} steps, {game.outcome}"
        )
        seed = game.seed
    engine.dispose()
    regular_file(path, "trajectory")
    if not path.is_file():
        raise ArtifactError(f"trajectory {path} is missing")
    if size and path.stat().st_size != size:  # before reading or hashing it
        raise ArtifactError(
            f"trajectory {path} holds {path.stat().st_size:,} bytes, not the {size:,} stored"
        )
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != sha:
        raise ArtifactError(f"trajectory {path} does not match its sha256")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (ValueError, OSError, zipfile.BadZipFile) as error:  # object arrays: not executed
        reason = str(error).strip().splitlines()[0] if str(error).strip() else "unreadable"
        raise ArtifactError(f"trajectory {path} is no trajectory file: {reason}") from None
    check_trajectory(arrays, env_id, options, path)
    return StoredGame(game_id, env_id, options, seed, title, arrays)


def check_trajectory(
    arrays: dict[str, np.ndarray], env_id: str, options: dict[str, Any], path: Path
) -> None:
    """Refuse, in one line, a trajectory that is not one game of `env_id` as `play`
    writes it: its keys, float dtypes, shapes (T steps of the game's state, actions and
    player 0's rewards) and finite values."""
    missing = [k for k in TRAJECTORY_KEYS if k not in arrays]
    if missing:
        raise ArtifactError(f"trajectory {path} lacks {', '.join(missing)}")
    env = make(env_id, **options)
    try:
        a0, a1 = env.possible_agents
        env.reset(seed=0)
        widths = {
            "state": env.state().shape,
            "act0": env.action_space(a0).shape,
            "act1": env.action_space(a1).shape,
            "reward": (),
            "obs0": env.observation_space(a0).shape,
            "obs1": env.observation_space(a1).shape,
        }
    finally:
        env.close()
    steps = len(arrays["reward"]) if arrays["reward"].ndim == 1 else -1
    for key, width in widths.items():
        if key not in arrays and key not in TRAJECTORY_KEYS:
            continue  # (observations: what play writes beside what a replay reads)
        array = arrays[key]
        if array.dtype.kind != "f":
            raise ArtifactError(f"trajectory {path}: {key} holds {array.dtype}, not floats")
        if steps < 1 or array.shape != (steps, *width):
            raise ArtifactError(
                f"trajectory {path}: {key} has shape {array.shape}, "
                f"expected {(max(steps, 1), *width)} for {env_id}"
            )
        if not np.isfinite(array).all():
            raise ArtifactError(f"trajectory {path}: {key} holds values that are not finite")


def replay(url: str, root: Path, game_id: int, out: Path, fps: float | None = None) -> Path:
    """Write game `game_id` to `out`: a picture (.png, .pdf, .svg) or a video (.mp4, .gif)."""
    suffix = out.suffix.lower()
    if suffix not in PICTURES + VIDEOS:
        raise ConfigError(f"--out: use one of {', '.join(PICTURES + VIDEOS)}, got {out.name!r}")
    game = load_game(url, root, game_id)
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix in VIDEOS:
        return write_video(game, out, fps)
    return draw_game(game, out)


def draw_game(game: StoredGame, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    state, reward = game.arrays["state"], game.arrays["reward"]
    cls = env_class(game.env_id)
    labels = getattr(cls, "state_labels", None) or [f"state[{i}]" for i in range(state.shape[1])]
    dt = cls(**game.env_options).dt
    t = np.arange(len(state)) * dt
    shown = [i for i in range(state.shape[1]) if "fallen" not in labels[i]][:8]
    fig, axes = plt.subplots(len(shown) + 1, 1, figsize=(9, 1.4 * (len(shown) + 1)), sharex=True)
    for ax, i in zip(axes, shown, strict=False):
        ax.plot(t, state[:, i], lw=1)
        ax.set_ylabel(labels[i], rotation=0, ha="right", fontsize=8)
    axes[-1].plot(t, np.cumsum(reward), color="black", lw=1)
    axes[-1].set_ylabel("player 0's\nscore", rotation=0, ha="right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(game.title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def replay_frames(game: StoredGame, width: int = 480, height: int = 360):
    """Re-play the game in MuJoCo and yield one RGB frame per step (the first: the start).

    Raises ConfigError if the replay leaves the stored states (a changed game or file)."""
    env = make(game.env_id, render_mode="rgb_array", **game.env_options)
    env.width, env.height = width, height
    a0, a1 = env.possible_agents
    act0, act1, states = game.arrays["act0"], game.arrays["act1"], game.arrays["state"]
    try:
        env.reset(seed=game.seed)
        for t in range(len(act0)):
            if not np.allclose(env.state(), states[t], rtol=1e-4, atol=1e-4):
                raise ConfigError(
                    f"game {game.id} does not replay: step {t} leaves the stored states "
                    f"(was {game.env_id} changed since it was played?)"
                )
            yield env.render()
            env.step({a0: act0[t], a1: act1[t]})
        yield env.render()
    finally:
        env.close()


def video_rate(step_fps: float, fps: float | None = None) -> tuple[int, float]:
    """(every, frames per second): keep one step in `every` and play the frames at
    step_fps / every, so that a video runs at real time; `every` is the one that brings
    the rate nearest `fps` (default: the largest rate up to 30)."""
    every = max(1, round(step_fps / fps)) if fps else max(1, math.ceil(step_fps / 30.0))
    return every, step_fps / every


def write_video(game: StoredGame, out: Path, fps: float | None = None) -> Path:
    """An .mp4 (H.264 through the ffmpeg that imageio-ffmpeg ships) or a .gif."""
    import imageio.v2 as imageio
    import imageio.v3 as iio

    dt = env_class(game.env_id)(**game.env_options).dt
    every, fps = video_rate(1.0 / dt, fps)
    frames = [f for i, f in enumerate(replay_frames(game)) if i % every == 0]
    if out.suffix.lower() == ".gif":
        iio.imwrite(out, frames, extension=".gif", duration=1000.0 / fps, loop=0)
    else:
        writer: Any = imageio.get_writer(  # the ffmpeg writer (typed as its base class)
            out, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=8, quality=7
        )
        with writer:
            for frame in frames:
                writer.append_data(frame)
    return out
