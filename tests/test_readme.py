"""Every `platform` line of the README and of the commands' help examples runs.

The lines run in the README's order, through the CLI's entry point (`main`, which the
console script calls) in this process, on a store that holds a tiny sweep named `demo`
(what `make demo` makes, at test size). Lines that
would train or play for long run with tiny overrides (fewer steps, seeds and games;
small networks; in-process instead of Ray); lines marked `# refused` must exit 2 with
exactly one line on stderr and change nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import re
import shlex
import subprocess
import sys
import traceback
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"
STUDIES = README.parent / "studies"
TINY_SET = {
    "hidden": "16,16",
    "warmup_steps": "50",
    "update_after": "50",
    "batch_size": "16",
    "buffer_size": "5000",
    "log_every": "100",
    "checkpoint_every": "300",
    "rollout_steps": "150",
    "pi_iters": "5",
    "v_iters": "5",
}
TINY_VALUES = {"--steps": "300", "--seeds": "1", "--games": "2", "--trials": "2",
               "--max-steps": "40", "--rounds": "1"}  # fmt: skip
PPO_ONLY = {"rollout_steps", "pi_iters", "v_iters"}


def readme_lines() -> list[str]:
    """The `platform` lines of the README's bash blocks, in order."""
    lines, inside = [], False
    for line in README.read_text().splitlines():
        if line.startswith("```"):
            inside = line.strip() == "```bash" and not inside
            continue
        if inside and line.strip().startswith("platform "):
            lines.append(line.strip())
    return lines


def readme_python() -> list[str]:
    """The README's python blocks."""
    blocks, current = [], None
    for line in README.read_text().splitlines():
        if line.strip() == "```python":
            current = []
        elif line.startswith("```") and current is not None:
            blocks.append("\n".join(current))
            current = None
        elif current is not None:
            current.append(line)
    return blocks


def help_examples() -> list[str]:
    """Each command's `Example: platform ...` lines, from its help text."""
    from stackarena.platform.cli.main import _register, app

    _register()
    docs = [c.callback.__doc__ or "" for c in app.registered_commands]
    for group in app.registered_groups:
        docs += [c.callback.__doc__ or "" for c in group.typer_instance.registered_commands]
    return [m.group(1).strip() for d in docs for m in re.finditer(r"Example: (platform .+)", d)]


def tiny(argv: list[str]) -> list[str]:
    """The same command at test size."""
    command = argv[1] if len(argv) > 1 else ""
    trains = command in ("sweep", "pretrain", "exploit") and "--dry-run" not in argv
    plays = command in ("tournament", "demo", "exploit")
    out = list(argv)
    if trains or plays:
        for i, word in enumerate(out[:-1]):
            if word in TINY_VALUES:
                out[i + 1] = TINY_VALUES[word]
    if trains:
        if command == "sweep" and "--steps" not in out:
            out += ["--steps", "300"]
        if command == "sweep" and "--seeds" not in out:
            out += ["--seeds", "1"]
        given = {out[i + 1].split("=")[0] for i, w in enumerate(out[:-1]) if w == "--set"}
        algos = out[out.index("--algo") + 1] if "--algo" in out else "maddpg"
        for key, value in TINY_SET.items():
            if key in given or (key in PPO_ONLY and "ppo" not in algos):
                continue
            if command == "exploit" and key in ("hidden", "activation"):
                continue  # a best response keeps its agent's architecture
            out += ["--set", f"{key}={value}"]
        if command in ("sweep", "exploit") and "--no-ray" not in out and "--address" not in out:
            out.append("--no-ray")
    if command == "tournament" and argv[2] != "list" and "--no-ray" not in out:
        out.append("--no-ray")
    if command == "study":  # the shipped study files, at their quick scale, in-process
        out = [str(STUDIES / Path(w).name) if w.startswith("studies/") else w for w in out]
        if argv[2] in ("run", "status") and "--scale" not in out:
            out += ["--scale", "quick"]
        if argv[2] == "run" and "--no-ray" not in out:
            out.append("--no-ray")
    return out


def with_root(argv: list[str], root: Path) -> list[str]:
    reads_no_store = argv[1:2] in (["--help"], ["demo"], ["config"])
    if reads_no_store or "--help" in argv or argv[1:3] == ["study", "check"]:
        return argv
    return [*argv, "--root", str(root)]


def run_cli(argv: list[str], cwd: Path) -> tuple[int, str]:
    """`platform ARGV` from `cwd` through the console script's function, `main(argv)`,
    in this process (what a subprocess would run, without importing everything again
    for each of a hundred lines): its exit code and stderr."""
    from stackarena.platform.cli.main import main

    err, here = io.StringIO(), os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            try:
                main(argv)
                code = 0
            except SystemExit as exit_info:
                status = exit_info.code
                code = status if isinstance(status, int) else int(bool(status))
            except Exception:  # a traceback is a failure of the line, reported as such
                traceback.print_exc(file=err)
                code = 1
    finally:
        os.chdir(here)
    return code, err.getvalue()


def tree_digest(root: Path) -> str:
    """The file tree and every file's bytes, for 'nothing written'."""
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(root)).encode())
        if path.suffix not in (".db-wal", ".db-shm"):
            digest.update(path.read_bytes())
    return digest.hexdigest()


@pytest.mark.slow
def test_every_documented_command_line_runs(tmp_path: Path) -> None:
    root = tmp_path / "arena"
    make_demo = (
        "platform sweep cartpoles --name demo --lambda 1 --seeds 2 --steps 300 --no-ray "
        + " ".join(f"--set {k}={v}" for k, v in TINY_SET.items() if k not in PPO_ONLY)
    )
    lines = [make_demo, *readme_lines(), *help_examples()]
    assert len(lines) > 40 and len(help_examples()) >= 3
    failures = []
    for line in lines:
        text, _, comment = line.partition("#")
        refused = comment.strip().startswith("refused")
        argv = with_root(tiny(shlex.split(text)), root)
        before = tree_digest(root) if refused else None
        code, err = run_cli(argv[1:], tmp_path)
        stderr = [s for s in err.splitlines() if s.strip()]
        if refused:
            ok = code == 2 and len(stderr) == 1 and tree_digest(root) == before
        else:
            ok = code == 0
        if not ok:
            failures.append(f"{line}\n  → exit {code}: {err.strip()[-800:]}")
    # The python blocks, from the folder that holds the root `arena` of the lines above.
    assert readme_python()
    for block in readme_python():
        done = subprocess.run([sys.executable, "-c", block], capture_output=True, text=True,
                              cwd=tmp_path, timeout=600)  # fmt: skip
        if done.returncode != 0 or ("evaluate(" in block and "over 10 games" not in done.stdout):
            failures.append(f"{block}\n  → exit {done.returncode}: {done.stderr.strip()[-800:]}")
    (tmp_path / "failures.txt").write_text("\n".join(failures))
    assert not failures, "\n".join(failures)
    assert (tmp_path / "game.mp4").stat().st_size > 1000
    assert (tmp_path / "runs.parquet").exists() and (root / "reports" / "report-demo.pdf").exists()


def test_the_readme_lists_every_tournament_kind_as_the_registry_has_it() -> None:
    from stackarena.tournaments.kinds import KINDS

    text = README.read_text()
    table = text.split("<!-- kinds:")[1].split("<!-- /kinds -->")[0]
    rows = [line for line in table.splitlines() if line.startswith("| `")]
    assert rows == [f"| `{k.name}` | {k.help} |" for k in KINDS.values()]


def test_the_readme_study_file_reference_is_the_schemas() -> None:
    from stackarena.platform.studies.study import reference_markdown

    text = README.read_text()
    shown = text.split("<!-- study-reference:")[1].split("-->", 1)[1]
    assert shown.split("<!-- /study-reference -->")[0].strip() == reference_markdown().strip()
