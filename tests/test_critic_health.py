"""The critic's health: the game's return bound, the TD-target clip, the loss and the
gradient-norm clip, and the per-sample metrics that show a critic leaving the bound."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from stackarena.agents.config import default_config
from stackarena.agents.maddpg import MADDPG, clip_member_grads
from stackarena.agents.protocols import GameSpec
from stackarena.envs import REGISTRY, make

SMALL = {"hidden": (8, 8), "batch_size": 16}


def learner(members: int = 2, **changes) -> MADDPG:
    configs = [
        default_config("cartpoles", "maddpg", seed=s, **{**SMALL, **changes})
        for s in range(members)
    ]
    return MADDPG(configs, GameSpec.from_env(make("cartpoles")))


def batch(members: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    spec = GameSpec.from_env(make("cartpoles"))
    b, k = 16, members

    def r(*shape):
        return torch.randn(k, b, *shape, generator=g)

    return {
        "state": r(spec.state_dim), "next_state": r(spec.state_dim),
        "obs0": r(spec.obs_dims[0]), "obs1": r(spec.obs_dims[1]),
        "next_obs0": r(spec.obs_dims[0]), "next_obs1": r(spec.obs_dims[1]),
        "act0": r(1).clamp(-1, 1), "act1": r(1).clamp(-1, 1),
        "reward": torch.randint(-1, 2, (k, b), generator=g).float(),
        "done": torch.zeros(k, b),
    }  # fmt: skip


def blow_up_target_critic(m: MADDPG, value: float) -> None:
    """Make every target Q equal `value` (the output layer's bias, weights 0)."""
    last = m.target_critic.net.layers()[-1]
    with torch.no_grad():
        last[0].zero_()
        last[1].fill_(value)


def test_every_game_declares_its_reward_bound_and_the_learner_derives_the_return_bound():
    bounds = {s.short_name: s.reward_bound for s in REGISTRY.values()}
    assert bounds == {"cartpoles": 1.0, "hopper": None, "fencing": 11.0}
    assert learner(gamma=0.99).return_bound == pytest.approx(100.0)
    hopper = MADDPG(
        [default_config("hopper", "maddpg", **SMALL)], GameSpec.from_env(make("hopper"))
    )
    assert hopper.return_bound == float("inf")


@pytest.mark.parametrize("value", [1e4, -1e4])
def test_the_target_clip_never_lets_a_target_leave_the_bound(value: float) -> None:
    clipped, plain = learner(target_clip=True), learner()
    for m in (clipped, plain):
        blow_up_target_critic(m, value)
    data = batch(2)
    target, outside = clipped.td_target(data)
    assert target.abs().max() <= clipped.return_bound
    assert torch.equal(outside, torch.ones(2))  # every target was out before the clip
    unclipped, _ = plain.td_target(data)
    assert unclipped.abs().min() > 100.0  # without the clip they stay out


def test_the_metrics_are_per_sample_extremes_and_shares() -> None:
    m = learner(target_clip=True)
    data = batch(2, seed=1)
    with torch.no_grad():
        q = m.critic(data["state"], data["act0"], data["act1"])
    metrics = m._update_critic(data)
    torch.testing.assert_close(metrics["q_min"], q.amin(-1))
    torch.testing.assert_close(metrics["q_max"], q.amax(-1))
    torch.testing.assert_close(metrics["q_out_of_bound"], (q.abs() > 100).float().mean(-1))
    blow_up_target_critic(m, 150.0)
    assert torch.equal(m._update_critic(data)["target_out_of_bound"], torch.ones(2))


def test_a_bounded_critic_head_keeps_every_q_inside_the_return_bound() -> None:
    """critic_head=bounded: Q = R·tanh(f/R) with R the return bound, for the online and
    the target critic; near 0 it is the linear head's f; a game without a reward bound
    refuses it in one line, naming the field."""
    from stackarena.platform.core.errors import ConfigError
    from stackarena.platform.experiments.grid import make_grid

    m, linear = learner(critic_head="bounded"), learner()
    assert m.critic.bound == m.target_critic.bound == pytest.approx(100.0)
    data = batch(2, seed=4)
    with torch.no_grad():
        f = linear.critic(data["state"], data["act0"], data["act1"])  # same seeds: same MLP
        q = m.critic(data["state"], data["act0"], data["act1"])
    torch.testing.assert_close(q, 100.0 * torch.tanh(f / 100.0))
    torch.testing.assert_close(q, f, rtol=1e-3, atol=1e-6)  # |f| ≪ R: the linear head
    blow_up_target_critic(m, 1e4)  # the MLP's output far outside: Q stays inside
    target, outside = m.td_target(data)
    assert target.abs().max() <= 100.0 + 1.0 and torch.equal(outside, torch.zeros(2))
    with pytest.raises(ConfigError, match="no reward bound") as error:
        MADDPG(
            [default_config("hopper", "maddpg", critic_head="bounded", **SMALL)],
            GameSpec.from_env(make("hopper")),
        )
    assert error.value.field == "critic_head"
    with pytest.raises(ConfigError, match="no reward bound"):  # a sweep refuses it first
        make_grid("hopper", ("maddpg",), overrides={"critic_head": "bounded"})
    with pytest.raises(ConfigError, match="no reward bound"):  # as one value of an axis
        make_grid("hopper", ("maddpg",), axes={"critic_head": ("linear", "bounded")})
    make_grid("hopper", ("maddpg",), axes={"critic_head": ("linear",)})
    with pytest.raises(ConfigError, match="critic_head must be one of linear, bounded"):
        default_config("cartpoles", "maddpg", critic_head="tanh")


def test_the_huber_loss_is_each_members_mean_huber() -> None:
    m = learner(critic_loss="huber")
    data = batch(2, seed=2)
    target, _ = m.td_target(data)
    with torch.no_grad():
        q = m.critic(data["state"], data["act0"], data["act1"])
    expected = torch.stack([F.huber_loss(q[k], target[k]) for k in range(2)])
    torch.testing.assert_close(m._update_critic(data)["critic_loss"], expected)


def test_each_members_critic_gradient_is_clipped_as_it_would_be_alone() -> None:
    g = torch.Generator().manual_seed(3)
    stacked = [torch.randn(3, 4, 5, generator=g), torch.randn(3, 5, generator=g)]
    params = [torch.zeros_like(t, requires_grad=True) for t in stacked]
    for p, grad in zip(params, stacked, strict=True):
        p.grad = grad.clone()
    stacked[0][1].mul_(1e-3)  # member 1: already below the norm, left as it is
    stacked[1][1].mul_(1e-3)
    params[0].grad[1].mul_(1e-3)
    params[1].grad[1].mul_(1e-3)
    clip_member_grads(params, 0.5)
    for k in range(3):
        alone = [torch.zeros_like(t[k], requires_grad=True) for t in stacked]
        for p, grad in zip(alone, stacked, strict=True):
            p.grad = grad[k].clone()
        torch.nn.utils.clip_grad_norm_(alone, 0.5)
        for p, a in zip(params, alone, strict=True):
            torch.testing.assert_close(p.grad[k], a.grad, rtol=1e-5, atol=1e-7)


def test_the_metric_log_keeps_extremes_and_averages_what_each_update_reports() -> None:
    from stackarena.agents.train import MetricLog

    emitted: list[dict[str, float]] = []
    log = MetricLog(3, lambda step, m: emitted.append(m))
    log.add({"q_min": -2.0, "q_max": 1.0, "loss": 1.0})
    log.add({"q_min": -5.0, "q_max": 0.5, "loss": 3.0, "residual_true": 0.2})
    saved = log.state()
    resumed = MetricLog(3, lambda step, m: emitted.append(m))
    resumed.load(saved)
    for each in (log, resumed):
        each.add({"q_min": -1.0, "q_max": 7.0, "loss": 5.0})
        each.flush(3, False, 1.0)
    assert emitted[0] == emitted[1]
    assert emitted[0] == {
        "update/q_min": -5.0, "update/q_max": 7.0, "update/loss": 3.0,
        "update/residual_true": 0.2, "perf/steps_per_s": 1.0,
    }  # fmt: skip


def test_the_report_flags_critics_that_over_estimate_the_returns_earned() -> None:
    import pandas as pd

    from stackarena.reports.health import q_over_return_health, solve_health

    rows = []
    for run_id, (setting, q, g) in enumerate(
        [("maddpg", 10.0, 9.0), ("maddpg", 12.0, 10.0), ("st", 40.0, 10.0), ("st", 11.0, 10.0)]
    ):
        rows += [(run_id, setting, 1000, "eval/q_mean", q), (run_id, setting, 1000,
                 "eval/mc_return", g), (run_id, setting, 1000, "eval/q_over_return", q / g),
                 (run_id, setting, 1000, "eval/q_states", 50.0)]  # fmt: skip
    metrics = pd.DataFrame(rows, columns=["run_id", "setting", "step", "name", "value"])
    runs = pd.DataFrame({"id": [0, 1, 2, 3], "seed_index": [0, 1, 0, 1]})
    table, warnings = q_over_return_health(metrics, runs)
    by = table.set_index("setting")
    assert by.loc["st", "Q / return (largest)"] == pytest.approx(4.0)
    assert by.loc["maddpg", "Q / return (median)"] == pytest.approx((10 / 9 + 1.2) / 2)
    assert by.loc["maddpg", "runs above 1.5"] == 0 and by.loc["st", "runs above 1.5"] == 1
    assert len(warnings) == 1 and "st: the final critics of 1 of 2" in warnings[0]
    assert "(seed 0)" in warnings[0] and "4.00×" in warnings[0]
    # the implicit/direct ratio's spread over log intervals, beside its median of run means
    ratios = [(0, "st", s, "update/implicit_ratio", v) for s, v in enumerate(range(1, 11))]
    ratios.append((0, "st", 0, "update/solver_iterations", 5.0))
    solves, _ = solve_health(pd.DataFrame(ratios, columns=metrics.columns))
    row = solves.iloc[0]
    assert row["implicit / direct norm, p10"] == pytest.approx(1.9)
    assert row["implicit / direct norm, p90"] == pytest.approx(9.1)
