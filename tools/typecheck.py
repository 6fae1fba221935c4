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


def link_tree() -> Path:
    """`.typecheck/stackarena/<sub> -> ../../<sub>`, made once; returns the package dir."""
    tree = ROOT / ".typecheck" / "stackarena"
    tree.mkdir(parents=True, exist_ok=True)
    for sub in SUBPACKAGES:
        link = tree / sub
        if not link.is_symlink():
            link.symlink_to(Path("..", "..", sub))
    return tree


def main() -> int:
    link_tree()
    args = [sys.executable, "-m", "mypy", "--explicit-package-bases"]
    args += [arg for sub in SUBPACKAGES for arg in ("-p", f"stackarena.{sub}")]
    return subprocess.call(args, cwd=ROOT / ".typecheck")


if __name__ == "__main__":
    sys.exit(main())
