"""StackArena: Stackelberg learning for competitive multi-agent RL.

Trained agents from Python, in three lines (a root that `make demo` filled):

    import stackarena
    leader = stackarena.load_policy("arena", "demo", "st-maddpg-leader0-lam1", seed=0, role=0)
    print(stackarena.evaluate(leader, "balancer", "cartpoles", games=10))

`load_policy` finds a stored actor by sweep, setting, seed and role (an index or the
game's agent name) and checks its file; `evaluate` plays games as a tournament does
(policies or scripted players' names) and returns their scores and outcomes;
`runs`, `metrics` and `games` return a sweep's results as pandas DataFrames (setting,
seed and role columns); `train` trains one run in this process. `python -m stackarena`
is the `platform` CLI.

Importing this package is light: the functions load what they need when first used.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

# In the repository (an editable install, or run from its root) the subpackages are
# this folder's siblings (`platform/`, `agents/`, …), mapped in pyproject's package-dir;
# installed from a wheel they lie inside it. Let the import system find them either way.
if not (Path(__file__).parent / "platform").is_dir():
    _repository = Path(__file__).resolve().parent.parent
    if (_repository / "platform" / "cli" / "main.py").is_file():
        __path__.append(str(_repository))

try:
    __version__ = version("stackarena")
except PackageNotFoundError:  # pragma: no cover - run from a tree that was never installed
    __version__ = "0+unknown"

__all__ = ["Evaluation", "__version__", "evaluate", "games", "load_policy", "metrics", "runs",
           "train"]  # fmt: skip


def __getattr__(name: str) -> Any:
    if name in ("Evaluation", "evaluate", "games", "load_policy", "metrics", "runs"):
        from stackarena import api

        return getattr(api, name)
    if name == "train":
        from stackarena.agents.train import train

        return train
    raise AttributeError(f"module 'stackarena' has no attribute {name!r}")
