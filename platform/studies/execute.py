"""Running a study: each step built as its library request from the checked study file
(no command line in between) and run in order. Every step resumes as its command does,
so rerunning a study trains and plays only what is missing."""

from __future__ import annotations

import shlex
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stackarena.envs import UnknownEnvError
from stackarena.platform.core.errors import ArtifactError, ConfigError, StoreError
from stackarena.platform.core.launch import existing_store
from stackarena.platform.core.progress import CountProgress, Progress
from stackarena.platform.core.ray_session import RayStartError, shared_ray
from stackarena.platform.core.store import confined
from stackarena.platform.experiments.prepare import (
    announce,
    pretrain_request,
    pretrain_summary,
    summary,
    sweep_request,
)
from stackarena.platform.experiments.pretrain import run_pretrain
from stackarena.platform.experiments.sweep import run_sweep
from stackarena.platform.studies.study import (
    PretrainStep,
    ReportStep,
    Study,
    SweepStep,
    TournamentStep,
    command_line,
    grid_of,
)
from stackarena.reports.build import make_study_report
from stackarena.tournaments import run as tournaments
from stackarena.tournaments.kinds import kind

Say = Callable[[str, bool], None]  # a line, and whether it goes to standard error


@dataclass(frozen=True)
class Running:
    """Where and how a study's steps run."""

    root: Path
    db: str | None = None
    workers: int | None = None  # runs or chunks at once (None: each step's default, 2)
    no_ray: bool = False


def run_step(
    step: PretrainStep | SweepStep | TournamentStep | ReportStep, running: Running, say: Say
) -> bool:
    """Run one step; False when a part of it failed (a run, a chunk of games), which a
    rerun retries. Bad input raises (ConfigError, StoreError, …) before anything is
    written, as the step's command would."""
    command = "platform " + shlex.join(command_line(step))
    if isinstance(step, PretrainStep):
        return _pretrain(step, running, say, command)
    if isinstance(step, SweepStep):
        return _sweep(step, running, say, command)
    if isinstance(step, TournamentStep):
        return _tournament(step, running, say, command)
    return _report(step, running, say)


def _pretrain(step: PretrainStep, running: Running, say: Say, command: str) -> bool:
    request = pretrain_request(
        step.game, step.name, running.root, running.db, rounds=step.rounds, steps=step.steps,
        overrides=step.values, command=command,
    )  # fmt: skip
    path, sha = run_pretrain(request, Progress())
    say(pretrain_summary(request, path, sha), False)
    return True


def _sweep(step: SweepStep, running: Running, say: Say, command: str) -> bool:
    request = sweep_request(
        grid_of(step), step.name, running.root, running.db, init=step.init,
        workers=running.workers or 2, no_ray=running.no_ray, pack=step.pack, command=command,
    )  # fmt: skip
    say(announce(request), True)
    outcome = run_sweep(request, Progress(), use_ray=not running.no_ray)
    for line, to_stderr in summary(step.name, outcome):
        say(line, to_stderr)
    return not outcome.failed


def _tournament(step: TournamentStep, running: Running, say: Say, command: str) -> bool:
    request = tournaments.tournament_request(
        step.sweep, step.kind, running.root, running.db, params=tournament_params(step),
        workers=running.workers or 2, no_ray=running.no_ray, command=command,
    )  # fmt: skip
    outcome = tournaments.run_tournament(request, CountProgress(), use_ray=not running.no_ray)
    for line, to_stderr in tournaments.summary(outcome, step.sweep):
        say(line, to_stderr)
    return not outcome.problems


def tournament_params(step: TournamentStep) -> Any:
    """The kind's parameters from the study's options (checked by the loader): each
    option's value as its field takes it."""
    chosen = kind(step.kind)
    options = {o.name: o for o in chosen.options()}
    values: dict[str, Any] = {}
    for name, value in step.options.items():
        option = options[name]
        if option.parse is not None:
            value = option.parse(value)
        values[option.field] = tuple(value) if isinstance(value, list) else value
    return chosen.make_params(**values)


def _report(step: ReportStep, running: Running, say: Say) -> bool:
    paths = make_study_report(
        existing_store(running.root, running.db), list(step.sweeps),
        confined(running.root, "reports"), step.formats, step.unit, step.title, step.name,
    )  # fmt: skip
    for path in paths:
        say(f"report: {path.resolve()}", False)
    return True


class StepFailed(Exception):
    """A study's step that did not finish: refused (`cause`: bad input, an unreachable
    store; code 2) or done in part (a run or chunk failed; code 1). A rerun resumes."""

    def __init__(self, study: Study, index: int, step: str, cause: Exception | None) -> None:
        self.cause, self.code = cause, 2 if cause is not None else 1
        self.where = f"study {study.name}, step {index} ({step})"
        super().__init__(
            f"study {study.name}: step {index} ({step}) exited {self.code}; rerun the study "
            "to resume once it is fixed"
        )


def run_study(study: Study, running: Running, say: Say) -> None:
    """Every step in order (StepFailed at the first that does not finish). A rerun
    resumes: finished work is skipped, interrupted work continues."""
    steps = study.steps()
    with shared_ray():  # one Ray session for the whole study, started by its first need
        for i, step in enumerate(steps, 1):
            line = command_line(step)
            say(f"study {study.name} [{i}/{len(steps)}]: platform {shlex.join(line)}", True)
            try:
                finished = run_step(step, running, say)
            except (ConfigError, StoreError, ArtifactError, RayStartError, UnknownEnvError) as e:
                raise StepFailed(study, i, line[0], e) from e
            if not finished:
                raise StepFailed(study, i, line[0], None)
