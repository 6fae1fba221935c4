"""Run mypy on the `stackarena.*` packages as they install.

The repository's folders are mapped into `stackarena.*` by setuptools' package-dir,
which mypy cannot follow through an editable install. This lays out a tree of links
(`.typecheck/stackarena/<sub> -> ../../<sub>`) and checks it as packages.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SUBPACKAGES = ["platform", "agents", "envs", "tournaments", "reports"]
TOP = ROOT / "stackarena"  # the top package: the Python API and `python -m stackarena`


def link_tree() -> Path:
    """`.typecheck/stackarena/<sub> -> ../../<sub>` and the top package's own modules
    (`stackarena/*.py`), made once; returns the package dir. `platform/`, which has no
    __init__.py (see pyproject), is a folder of links there with an empty one, so that
    the tools see the regular package it is once installed."""
    tree = ROOT / ".typecheck" / "stackarena"
    tree.mkdir(parents=True, exist_ok=True)
    links = {p.name: Path("..", "..", "stackarena", p.name) for p in TOP.glob("*.py")}
    for sub in SUBPACKAGES:
        if (ROOT / sub / "__init__.py").is_file():
            links[sub] = Path("..", "..", sub)
            continue
        (tree / sub).mkdir(exist_ok=True)
        (tree / sub / "__init__.py").touch()
        for entry in (ROOT / sub).iterdir():
            if entry.name != "__pycache__":
                links[f"{sub}/{entry.name}"] = Path("..", "..", "..", sub, entry.name)
    for name, target in links.items():
        link = tree / name
        if not link.is_symlink():
            link.symlink_to(target)
    return tree


def main() -> int:
    link_tree()
    args = [sys.executable, "-m", "mypy", "--explicit-package-bases", "-p", "stackarena"]
    return subprocess.call(args, cwd=ROOT / ".typecheck")


if __name__ == "__main__":
    sys.exit(main())
