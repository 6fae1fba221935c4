"""`platform critic-check`: every finished MADDPG-family run's final critic against the
Monte-Carlo returns of its final actors (`agents.critics`), stored as `eval/*` metrics
at the run's last step. Idempotent: a run that has its check is skipped."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from stackarena.agents.config import config_from_dict
from stackarena.agents.critic_metrics import METRICS, Q_OVER_RETURN
from stackarena.agents.run_files import critic_from_state, critic_path
from stackarena.envs import make
from stackarena.platform.core.errors import ConfigError
from stackarena.platform.core.lease import lease
from stackarena.platform.core.store import Metric, Sweep, confined, open_store

CHECKED = METRICS[-1]  # eval/q_states: stored by every check (the ratio is not, at G ≤ 0)


@dataclass(frozen=True)
class CriticCheck:
    """One run's check: its final critic's Q against its actors' returns (None: the run
    keeps no critic, `note` says why)."""

    run_id: int
    setting: str
    seed_index: int
    step: int
    metrics: dict[str, float] | None
    note: str = ""

    @property
    def ratio(self) -> float:
        """Mean Q over mean return (nan: no critic, or a mean return ≤ 0)."""
        return math.nan if self.metrics is None else self.metrics.get(Q_OVER_RETURN, math.nan)


def check_critics(
    root: Path,
    url: str,
    sweep_name: str,
    episodes: int = 5,
    progress: Callable[[str], None] | None = None,
) -> list[CriticCheck]:
    """Check every done run of `sweep_name` that has a critic (its `critic-<step>.pt`,
    or written now from a kept state), under the sweep's lease; returns each run's."""
    from stackarena.agents.critics import load_learner, q_over_return  # (PyTorch)

    engine = open_store(url)
    out: list[CriticCheck] = []
    try:
        with lease(engine, f"sweep:{sweep_name}", "critic-check"), Session(engine) as session:
            sweep = session.scalar(select(Sweep).where(Sweep.name == sweep_name))
            if sweep is None:
                raise ConfigError(f"no sweep named {sweep_name!r}")
            for run in sweep.runs:
                if run.status != "done" or not run.checkpoints or "cg_iters" not in run.config:
                    continue
                last = run.checkpoints[-1]
                found = _stored(session, run.id, last.step)
                if found is not None:
                    out.append(CriticCheck(run.id, run.setting, run.seed_index, last.step, found))
                    continue
                actors = confined(root, last.path)
                critic = critic_path(actors)
                state = actors.with_name(f"state-{last.step:09d}.pt")
                if not critic.is_file() and state.is_file():
                    critic_from_state(state, last.state_sha256)
                if not critic.is_file():
                    note = "no critic kept (its run predates critic files and its state is gone)"
                    out.append(CriticCheck(run.id, run.setting, run.seed_index, last.step, None,
                                           note))  # fmt: skip
                    continue
                config = config_from_dict(run.config)
                env = make(sweep.env_id, **config.env_options)
                learner = load_learner(config, env, actors, critic)
                metrics = q_over_return(learner, env, episodes, seed=run.seed).metrics()
                session.add_all(
                    Metric(run_id=run.id, step=last.step, name=n, value=v)
                    for n, v in metrics.items()
                )
                session.commit()
                check = CriticCheck(run.id, run.setting, run.seed_index, last.step, metrics)
                out.append(check)
                if progress is not None:
                    progress(
                        f"run {run.id} ({run.setting} #{run.seed_index}): Q/return "
                        f"{check.ratio:.3g}"
                    )
    finally:
        engine.dispose()
    return out


def _stored(session: Session, run_id: int, step: int) -> dict[str, float] | None:
    rows = session.execute(
        select(Metric.name, Metric.value).where(
            Metric.run_id == run_id, Metric.step == step, Metric.name.in_(METRICS)
        )
    ).all()
    found = {n: float(v) for n, v in rows}
    return found if CHECKED in found else None
