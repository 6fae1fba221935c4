"""MADDPG and ST-MADDPG training on cartpoles: finite losses, checkpoints, resume."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from stackarena.agents.actor_policy import ActorPolicy
from stackarena.agents.checkpoint import CorruptCheckpointError, load_checkpoint
from stackarena.agents.config import MADDPGConfig, default_config
from stackarena.agents.policies import Policy, RandomPolicy, ZeroPolicy
from stackarena.agents.train import train
from stackarena.envs import make

SMALL = {
    "hidden": (32, 32),
    "warmup_steps": 300,
    "update_after": 200,
    "batch_size": 32,
    "log_every": 250,
    "buffer_size": 10_000,
}


def config(algo: str, **kw) -> MADDPGConfig:
    return default_config("CompetitiveCartpoles-v0", algo, **{**SMALL, **kw})


@pytest.mark.parametrize("algo", ["maddpg", "st-maddpg"])
def test_a_few_thousand_steps_train_with_finite_losses(algo: str, tmp_path: Path) -> None:
    logged: list[tuple[int, dict[str, float]]] = []
    result = train(
        config(algo, steps=2000, checkpoint_every=1000),
        make("cartpoles"),
        run_dir=tmp_path,
        on_metrics=lambda step, m: logged.append((step, m)),
    )
    assert result.steps == 2000 and result.episodes > 0
    updates = [m for _, m in logged if "update/critic_loss" in m]
    assert len(updates) >= 7
    for m in updates:
        assert all(math.isfinite(v) for v in m.values())
    # the actors' objective (their losses: −J for player 0, J for player 1) is logged
    assert all(math.isfinite(m["update/actor_objective"]) for m in updates)
    if algo == "st-maddpg":
        assert all(m["update/solver_iterations"] > 0 for m in updates)
        assert any(m["update/implicit_norm"] > 0 for m in updates)
    else:
        assert "update/solver_iterations" not in updates[-1]
    assert sorted(p.name for p in tmp_path.glob("actors-*.pt")) == [
        "actors-000001000.pt",
        "actors-000002000.pt",
    ]


RESUMED = [
    ("maddpg", {}),
    ("st-maddpg", {}),
    # the damped solver's shifts are part of the state (λ = 0: it raises them throughout)
    ("st-maddpg", {"solver": "damped", "lam": 0.0, "target_clip": True,
                   "critic_loss": "huber", "critic_grad_clip": 1.0, "residual_every": 3}),
    ("st-maddpg", {"solver": "minres", "critic_head": "bounded"}),
]  # fmt: skip


@pytest.mark.parametrize(("algo", "extra"), RESUMED)
def test_interrupted_run_resumes_with_the_same_numbers(
    algo: str, extra: dict, tmp_path: Path
) -> None:
    cfg = config(algo, steps=900, checkpoint_every=300, **extra)
    straight = train(cfg, make("cartpoles"), run_dir=tmp_path / "straight")

    class Interrupt(Exception):
        pass

    def stop_at_750(step: int, metrics: dict) -> None:
        if step == 750:
            raise Interrupt

    with pytest.raises(Interrupt):
        train(cfg, make("cartpoles"), run_dir=tmp_path / "resumed", on_metrics=stop_at_750)
    assert sorted(p.name for p in (tmp_path / "resumed").glob("state-*.pt")) == [
        "state-000000300.pt",
        "state-000000600.pt",
    ]
    resumed = train(cfg, make("cartpoles"), run_dir=tmp_path / "resumed")
    assert resumed.steps == straight.steps == 900
    a = load_checkpoint(straight.last_checkpoint)["learner"]["actors"]
    b = load_checkpoint(resumed.last_checkpoint)["learner"]["actors"]
    for sa, sb in zip(a, b, strict=True):
        for key in sa:
            assert torch.equal(sa[key], sb[key]), key
    final = [
        {k: v for k, v in r.final_metrics.items() if not k.startswith("perf/")}
        for r in (straight, resumed)
    ]
    assert final[0] == final[1]
    shifts = [
        load_checkpoint(d / "state-000000900.pt")["learner"]["solver"]
        for d in (tmp_path / "straight", tmp_path / "resumed")
    ]
    assert shifts[0].keys() == shifts[1].keys()
    for name in shifts[0]:
        assert torch.equal(shifts[0][name], shifts[1][name])
    if extra.get("solver") == "damped":
        assert float(shifts[0]["shift"].max()) > 0  # it did raise a shift


def test_checkpoint_round_trip_and_corruption(tmp_path: Path) -> None:
    result = train(
        config("maddpg", steps=400, checkpoint_every=0), make("cartpoles"), run_dir=tmp_path
    )
    assert result.last_checkpoint is not None
    policy = ActorPolicy.from_checkpoint(result.last_checkpoint, player=1)
    saved = load_checkpoint(result.last_checkpoint)["learner"]["actors"][1]
    for key, value in policy.actor.state_dict().items():
        assert torch.equal(value, saved[key])
    obs = np.random.default_rng(0).standard_normal((5, 10)).astype(np.float32)
    assert policy.act(obs).shape == (5, 1)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(result.last_checkpoint.read_bytes()[:100])
    with pytest.raises(CorruptCheckpointError):
        load_checkpoint(bad)
    with pytest.raises(CorruptCheckpointError, match="sha256"):
        load_checkpoint(result.last_checkpoint, sha256="0" * 64)


def test_a_player_a_checkpoint_does_not_hold_is_a_clear_error(tmp_path: Path) -> None:
    result = train(config("maddpg", steps=300, checkpoint_every=300), make("cartpoles"),
                   run_dir=tmp_path)  # fmt: skip
    with pytest.raises(ValueError, match="player must be 0 … 1"):
        ActorPolicy.from_checkpoint(result.last_checkpoint, player=2)


def test_policies_are_interchangeable() -> None:
    env = make("cartpoles")
    space = env.action_space("player_0")
    obs = np.zeros((3, 10), np.float32)
    for policy in [RandomPolicy(space, seed=1), ZeroPolicy(space)]:
        assert isinstance(policy, Policy)
        actions = policy.act(obs)
        assert actions.shape == (3, 1) and space.contains(actions[0])
    np.testing.assert_array_equal(RandomPolicy(space, 4).act(obs), RandomPolicy(space, 4).act(obs))


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"algo": "st-maddpg", "leader": 2}, "leader 0 or 1"),
        ({"algo": "maddpg", "leader": 0}, "maddpg has no leader"),
        ({"steps": 0}, "steps must be an integer"),
        ({"lam": float("nan")}, "lam must be a finite number"),
        ({"algo": "dqn"}, "unknown algo"),
    ],
)
def test_bad_config_is_refused(changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MADDPGConfig(**changes)
