"""Check the import layering of `pyproject.toml`'s [tool.importlinter] (import-linter).

import-linter reads the installed packages' files; the editable install maps the
repository's folders into `stackarena.*` in a way it cannot follow, so this checks the
same link tree that tools/typecheck.py lays out (`.typecheck/stackarena/<sub>`).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from typecheck import ROOT, link_tree


def main() -> int:
    tree = link_tree()
    env = {**os.environ, "PYTHONPATH": str(tree.parent)}
    lint = Path(sys.executable).with_name("lint-imports")
    return subprocess.call([str(lint), str(ROOT / "pyproject.toml")], cwd=tree.parent, env=env)


if __name__ == "__main__":
    sys.exit(main())
