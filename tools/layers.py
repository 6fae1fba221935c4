"""Check the import layering of `pyproject.toml`'s [tool.importlinter] (import-linter),
and that no import cycle is left: none between packages (`stackarena.<sub>`, and inside
`platform/` each of its subpackages), none between modules, counting the imports made
inside functions and under TYPE_CHECKING as import-linter does.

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


def package(module: str) -> str:
    """The package a module belongs to for the package-level check: `stackarena.<sub>`,
    or `stackarena.platform.<sub>` inside the platform folder (which is no package of its
    own, only its layers)."""
    parts = module.split(".")
    return ".".join(parts[: 3 if parts[:2] == ["stackarena", "platform"] else 2])


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for start in sorted(edges):
        if start in index:
            continue
        work = [(start, iter(sorted(edges[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def import_cycles(tree: Path) -> list[str]:
    """One line per package cycle and per module cycle of the link tree's package."""
    import grimp

    sys.path.insert(0, str(tree.parent))
    graph = grimp.build_graph("stackarena", cache_dir=None)
    modules = {m: set(graph.find_modules_directly_imported_by(m)) for m in graph.modules}
    packages: dict[str, set[str]] = {}
    for module, imported in modules.items():
        packages.setdefault(package(module), set()).update(
            package(m) for m in imported if package(m) != package(module)
        )
    return [f"package cycle: {' ⇄ '.join(c)}" for c in cycles(packages)] + [
        f"module cycle: {' ⇄ '.join(c)}" for c in cycles(modules)
    ]


def main() -> int:
    tree = link_tree()
    env = {**os.environ, "PYTHONPATH": str(tree.parent)}
    lint = Path(sys.executable).with_name("lint-imports")
    code = subprocess.call(
        [str(lint), "--no-cache", "--config", str(ROOT / "pyproject.toml")],
        cwd=tree.parent,
        env=env,
    )
    found = import_cycles(tree)
    for line in found:
        print(line, file=sys.stderr)
    print(f"import cycles: {len(found)}")
    return code or (1 if found else 0)


if __name__ == "__main__":
    sys.exit(main())
