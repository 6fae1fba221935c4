"""Every registered algorithm trains on every registered game (a few hundred steps): the
registries are the list, so a new entry is tested without naming it here."""

from __future__ import annotations

import math

import pytest

from stackarena.agents.config import ALGORITHM_SPECS, default_config
from stackarena.agents.solvers import SOLVERS
from stackarena.agents.train import train
from stackarena.envs import REGISTRY, make

TINY = {
    "hidden": (8, 8), "warmup_steps": 40, "update_after": 40, "batch_size": 16,
    "buffer_size": 2000, "log_every": 100, "checkpoint_every": 0, "rollout_steps": 100,
    "pi_iters": 2, "v_iters": 2, "residual_every": 2,
}  # fmt: skip


@pytest.mark.parametrize("env_id", list(REGISTRY))
@pytest.mark.parametrize("algo", list(ALGORITHM_SPECS))
def test_every_algorithm_trains_on_every_game(algo: str, env_id: str) -> None:
    config = default_config(env_id, algo, steps=200, **TINY)
    result = train(config, make(env_id, **config.env_options))
    assert result.steps == 200 and result.error is None
    updates = {k: v for k, v in result.final_metrics.items() if k.startswith("update/")}
    assert updates and all(math.isfinite(v) for v in updates.values())
    if ALGORITHM_SPECS[algo].stackelberg and "solver" in {f for f in config.to_dict()}:
        assert updates["update/solver_iterations"] > 0


@pytest.mark.parametrize("solver", list(SOLVERS))
def test_every_solver_trains_a_stackelberg_learner(solver: str) -> None:
    config = default_config("cartpoles", "st-maddpg", steps=200, solver=solver, **TINY)
    result = train(config, make("cartpoles"))
    metrics = result.final_metrics
    assert math.isfinite(metrics["update/residual_true"]) and metrics["update/lam_eff"] >= 1.0
