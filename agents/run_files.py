"""A run's files: what a checkpoint writes, when, and which states are kept.

Every `checkpoint_every` env steps, after a stretch of wall time and at the end, two
files go to the run's folder, each written atomically:

- `actors-<step>.pt`: both actors with their architecture (small; kept; what
  tournaments load);
- `state-<step>.pt`: everything to continue identically: networks, optimizers, the
  replay buffer's filled part, step counters, the generators of exploration, replay
  sampling, torch and the env, and the env's mid-game state. The last two are kept.

At a run's last step the sweep's driver also writes `critic-<step>.pt`, the critic's
weights alone (no optimizer, target or replay): a few hundred KB, so that a committed
result, whose states are not kept, can still be probed and its critic checked
(`agents.critics`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stackarena.agents.checkpoint import load_checkpoint, save_checkpoint
from stackarena.agents.config import AlgorithmConfig

# Called after each checkpoint with (step, actors file, its sha256, the state file's
# sha256); may return the oldest step whose state must be kept (e.g. the last one a
# store has recorded); None keeps the last KEEP_STATES states.
CheckpointCallback = Callable[[int, Path, str, str], "int | None"]
KEEP_STATES = 2


def critic_path(actors: Path) -> Path:
    """The critic file beside an actors file (`actors-<step>.pt` → `critic-<step>.pt`)."""
    return actors.with_name(actors.name.replace("actors-", "critic-", 1))


def save_critic(path: Path, state: dict[str, Any]) -> str | None:
    """Write the critic of a saved state (`state-<step>.pt`'s payload) to `path`; None
    where the state holds no critic (PPO). Returns the file's sha256."""
    learner = state.get("learner", {})
    if "critic" not in learner:
        return None
    payload = {"step": state["step"], "config": state["config"], "critic": learner["critic"]}
    return save_checkpoint(path, payload)


def critic_from_state(state: Path, sha256: str | None = None) -> Path | None:
    """Write the critic file of a kept state file beside it (None: the state holds no
    critic); returns its path."""
    out = critic_path(state.with_name(state.name.replace("state-", "actors-", 1)))
    return out if save_critic(out, load_checkpoint(state, sha256)) is not None else None


def state_files(run_dir: Path) -> list[Path]:
    """The run's resumable states, oldest first."""
    return sorted(run_dir.glob("state-*.pt"))


def state_to_resume(run_dir: Path | None, resume: int | str | None) -> Path | None:
    if run_dir is None or resume is None:
        return None
    if resume == "latest":
        states = state_files(run_dir)
        return states[-1] if states else None
    path = run_dir / f"state-{int(resume):09d}.pt"
    if not path.exists():
        raise FileNotFoundError(f"no state to resume from at step {resume} in {run_dir}")
    return path


def prune_states(run_dir: Path, keep: int | None) -> None:
    """Delete states before step `keep` (None: all but the last KEEP_STATES)."""
    states = state_files(run_dir)
    if keep is None:
        old = states[:-KEEP_STATES]
    else:
        old = [p for p in states if int(p.stem.split("-")[1]) < keep]
    for path in old:
        path.unlink()


def write_checkpoint(
    run_dir: Path,
    step: int,
    config: AlgorithmConfig,
    arch: list[dict[str, Any]],
    actors: list[dict],
    learner_state: dict[str, Any],
    resume_state: dict[str, Any],
    on_checkpoint: CheckpointCallback | None,
) -> Path:
    """The actors file (what tournaments load), then the state file (what a resumed run
    loads: the learner and `resume_state`); report the pair, prune older states.
    Returns the actors file."""
    actors_file = f"actors-{step:09d}.pt"
    sha = save_checkpoint(
        run_dir / actors_file,
        {
            "step": step,
            "config": config.to_dict(),
            "actor_arch": arch,
            "learner": {"actors": actors},
        },
    )
    state_sha = save_checkpoint(
        run_dir / f"state-{step:09d}.pt",
        {
            "step": step,
            "actors_file": actors_file,
            "config": config.to_dict(),
            "learner": learner_state,
            **resume_state,
        },
    )
    keep = (
        on_checkpoint(step, run_dir / actors_file, sha, state_sha)
        if on_checkpoint is not None
        else None
    )
    prune_states(run_dir, keep)
    return run_dir / actors_file


class Checkpointer:
    """When to checkpoint: every `every` env steps, after `seconds` of wall time, and at
    the end (one decision for all the members of a population: they save together)."""

    def __init__(self, every: int, seconds: float | None) -> None:
        self.every, self.seconds = every, seconds
        self.last_save = time.perf_counter()
        self.next = 0

    def start(self, step: int) -> None:
        self.next = (step // self.every + 1) * self.every if self.every else 0

    def due(self, step: int, end: int) -> bool:
        late = self.seconds is not None and time.perf_counter() - self.last_save >= self.seconds
        return step >= end or (bool(self.every) and step >= self.next) or late

    def saved(self, step: int) -> None:
        while self.every and self.next <= step:
            self.next += self.every
        self.last_save = time.perf_counter()
