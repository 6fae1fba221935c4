"""Populations: K members trained as one learner equal K runs trained alone."""

from __future__ import annotations

import pytest
import torch

from stackarena.agents.config import default_config
from stackarena.agents.maddpg import MADDPG
from stackarena.agents.protocols import GameSpec
from stackarena.agents.solvers import STAT_NAMES
from stackarena.agents.train import Member, train, train_population
from stackarena.envs import make

SETTINGS = [
    ("maddpg", None, 1.0),
    ("st-maddpg", 0, 1.0),
    ("st-maddpg", 0, 500.0),
    ("st-maddpg", 1, 1.0),
    ("st-maddpg", 1, 500.0),
]


@pytest.fixture
def double_precision():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def random_batch(spec: GameSpec, members: int, size: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    dims = {
        "state": spec.state_dim,
        "obs0": spec.obs_dims[0],
        "obs1": spec.obs_dims[1],
        "act0": spec.act_dims[0],
        "act1": spec.act_dims[1],
        "next_state": spec.state_dim,
        "next_obs0": spec.obs_dims[0],
        "next_obs1": spec.obs_dims[1],
    }
    batch = {k: torch.randn(members, size, n, generator=g) for k, n in dims.items()}
    batch["reward"] = torch.randn(members, size, generator=g)
    batch["done"] = (torch.rand(members, size, generator=g) < 0.1).to(torch.get_default_dtype())
    return batch


def member_numbers(learner: MADDPG, k: int) -> list[torch.Tensor]:
    """Every parameter and optimizer moment of member k, as one list."""
    state = learner.member_state(k)
    nets = [*state["actors"], state["critic"], *state["target_actors"], state["target_critic"]]
    out = [t for net in nets for t in net.values()]
    for optim in [*state["actor_optims"], state["critic_optim"]]:
        for entry in optim["state"].values():
            out += [entry["exp_avg"], entry["exp_avg_sq"]]
    return out


@pytest.mark.parametrize("act_dims", [(1, 1), (7, 7)])
@pytest.mark.parametrize(("algo", "leader", "lam"), SETTINGS)
def test_updates_of_k_members_equal_k_single_updates(
    algo, leader, lam, act_dims, double_precision
) -> None:
    """Three updates of a 3-member learner against three single-member learners, in
    float64, for ReLU actors (1-D actions take the rank-one tail) and tanh ones."""
    spec = GameSpec(("a", "b"), (5, 6), act_dims, (1.0, 2.0), 9)
    for activation in ("relu", "tanh"):
        config = default_config(
            "CompetitiveCartpoles-v0",
            algo,
            leader=leader,
            lam=lam,
            hidden=(16, 12),
            activation=activation,
            cg_iters=8,
        )
        configs = [config.replace(seed=s) for s in (3, 4, 5)]
        population = MADDPG(configs, spec)
        alone = [MADDPG([c], spec) for c in configs]
        for step in range(3):
            batch = random_batch(spec, 3, 32, seed=step)
            together = population.update(batch)
            for k, single in enumerate(alone):
                (metrics,) = single.update({n: v[k : k + 1] for n, v in batch.items()})
                assert together[k].keys() == metrics.keys()
                for name, value in metrics.items():  # the CG diagnostics among them
                    assert together[k][name] == pytest.approx(value, rel=1e-10, abs=1e-12), name
        for k, single in enumerate(alone):
            for got, expected in zip(
                member_numbers(population, k), member_numbers(single, 0), strict=True
            ):
                torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-12)


def test_the_reference_backend_trains_a_population_as_the_fast_one(double_precision) -> None:
    spec = GameSpec(("a", "b"), (5, 6), (2, 3), (1.0, 2.0), 9)
    configs = [
        default_config("CompetitiveCartpoles-v0", "st-maddpg", hidden=(8, 8), seed=s)
        for s in (0, 1)
    ]
    fast = MADDPG(configs, spec)
    reference = MADDPG([c.replace(stackelberg_backend="reference") for c in configs], spec)
    for step in range(2):
        batch = random_batch(spec, 2, 16, seed=step)
        for a, b in zip(fast.update(batch), reference.update(batch), strict=True):
            assert a == pytest.approx(b, rel=1e-8, abs=1e-12)
    for k in range(2):
        for got, expected in zip(
            member_numbers(fast, k), member_numbers(reference, k), strict=True
        ):
            torch.testing.assert_close(got, expected, rtol=1e-8, atol=1e-12)


def tiny(algo: str = "st-maddpg", **changes):
    return default_config(
        "CompetitiveCartpoles-v0",
        algo,
        steps=400,
        warmup_steps=100,
        update_after=50,
        batch_size=16,
        hidden=(16, 16),
        log_every=100,
        checkpoint_every=200,
        buffer_size=1000,
        **changes,
    )


def test_a_population_trains_every_member_as_it_trains_alone(tmp_path) -> None:
    """Same files, same metric names and steps; values equal up to float32 rounding of
    the batched products (the kernels sum in another order), by which CG's early stop
    (‖r‖ ≤ 1e-10‖b‖) may come one iteration apart in an update."""
    configs = [tiny(seed=s) for s in (0, 1, 2)]
    logs: list[list] = [[], [], []]
    members = [
        Member(c, make("cartpoles"), tmp_path / "pop" / str(k), on_metrics=_log_to(logs[k]))
        for k, c in enumerate(configs)
    ]
    for m in members:
        m.run_dir.mkdir(parents=True)
    results = train_population(members)
    for k, c in enumerate(configs):
        alone: list = []
        run_dir = tmp_path / "alone" / str(k)
        result = train(c, make("cartpoles"), run_dir=run_dir, on_metrics=_log_to(alone))
        assert results[k].error is None and results[k].steps == result.steps == 400
        assert results[k].episodes == result.episodes
        assert sorted(p.name for p in run_dir.iterdir()) == sorted(
            p.name for p in members[k].run_dir.iterdir()
        )
        assert [(s, n) for s, n, _ in logs[k]] == [(s, n) for s, n, _ in alone]
        for (_, name, got), (_, _, expected) in zip(logs[k], alone, strict=True):
            if not name.startswith("perf/"):
                assert got == pytest.approx(expected, **tolerance(name)), name


def tolerance(name: str) -> dict[str, float]:
    """float32 rounding; a solver's averaged stats may differ by an iteration's share."""
    return {"rel": 2e-3, "abs": 0.05 if name.removeprefix("update/") in STAT_NAMES else 1e-4}


def test_a_diverged_member_fails_alone(tmp_path, monkeypatch) -> None:
    from stackarena.agents import failpoints

    monkeypatch.setattr(failpoints, "_SPEC", "train:nan@20")
    monkeypatch.setattr(failpoints, "_NAME", "train:nan")
    monkeypatch.setattr(failpoints, "_COUNT", 20)
    monkeypatch.setitem(failpoints._hits, "n", 0)
    configs = [tiny(seed=s) for s in (0, 1, 2)]
    members = [Member(c, make("cartpoles"), tmp_path / str(k)) for k, c in enumerate(configs)]
    for m in members:
        m.run_dir.mkdir()
    results = train_population(members)
    assert [r.error is None for r in results] == [True, True, False]
    assert "non-finite" in results[2].error and "critic_loss" in results[2].error
    assert all(r.steps == 400 for r in results)
    assert (members[0].run_dir / "actors-000000400.pt").is_file()
    assert not (members[2].run_dir / "actors-000000400.pt").exists()  # it stopped saving


def test_a_population_resumes_with_the_numbers_of_an_uninterrupted_one(tmp_path) -> None:
    configs = [tiny(seed=s) for s in (0, 1)]
    full: list[list] = [[], []]
    whole = [
        Member(c, make("cartpoles"), tmp_path / "whole" / str(k), on_metrics=_log_to(full[k]))
        for k, c in enumerate(configs)
    ]
    for m in whole:
        m.run_dir.mkdir(parents=True)
    train_population(whole)
    halves: list[list] = [[], []]
    first = [c.replace(steps=200) for c in configs]
    dirs = [tmp_path / "halves" / str(k) for k in range(2)]
    for d in dirs:
        d.mkdir(parents=True)
    train_population([Member(c, make("cartpoles"), d) for c, d in zip(first, dirs, strict=True)])
    rest = [
        Member(c, make("cartpoles"), d, on_metrics=_log_to(halves[k]))
        for k, (c, d) in enumerate(zip(configs, dirs, strict=True))
    ]
    train_population(rest)  # resumes both from step 200
    for k in range(2):
        later = [(s, n, v) for s, n, v in full[k] if s > 200 and not n.startswith("perf/")]
        assert later == [(s, n, v) for s, n, v in halves[k] if not n.startswith("perf/")]


def _log_to(log: list):
    return lambda step, metrics: log.extend((step, n, v) for n, v in sorted(metrics.items()))


@pytest.mark.parametrize(("algo", "leader"), [("ppo", None), ("st-ppo", 0), ("st-ppo", 1)])
@pytest.mark.parametrize("act_dims", [(1, 1), (7, 7)])
def test_ppo_updates_of_k_members_equal_k_single_updates(
    algo, leader, act_dims, double_precision
) -> None:
    from stackarena.agents.ppo import PPO, PPOConfig

    base = PPOConfig(algo=algo, leader=leader, k=2, pi_iters=4, v_iters=3, hidden=(16, 12))
    configs = [base.replace(seed=s) for s in (3, 4, 5)]
    obs_dims, limits = (5, 6), (1.0, 2.0)
    population = PPO(configs, obs_dims, act_dims, limits)
    alone = [PPO([c], obs_dims, act_dims, limits) for c in configs]
    g = torch.Generator().manual_seed(0)
    for _ in range(2):
        batches = [
            {
                "obs": torch.randn(3, 40, obs_dims[i], generator=g),
                "act": torch.randn(3, 40, act_dims[i], generator=g),
                "logp": torch.randn(3, 40, generator=g),
                "adv": torch.randn(3, 40, generator=g),
                "ret": torch.randn(3, 40, generator=g),
            }
            for i in range(2)
        ]
        together = population.update(batches)
        for k, single in enumerate(alone):
            (metrics,) = single.update([{n: v[k : k + 1] for n, v in b.items()} for b in batches])
            assert together[k] == pytest.approx(metrics, rel=1e-10, abs=1e-12)
    for k, single in enumerate(alone):
        got, expected = population.member_state(k), single.member_state(0)
        for i in range(2):
            for name, value in expected["players"][i].items():
                torch.testing.assert_close(got["players"][i][name], value, rtol=1e-10, atol=1e-12)


def test_a_ppo_population_trains_every_member_as_it_trains_alone(tmp_path) -> None:
    from stackarena.agents.ppo import PPOConfig

    configs = [
        PPOConfig(
            algo="st-ppo",
            leader=0,
            k=2,
            steps=300,
            rollout_steps=150,
            pi_iters=4,
            v_iters=3,
            hidden=(16, 16),
            checkpoint_every=150,
            seed=s,
        )
        for s in (0, 1)
    ]
    logs: list[list] = [[], []]
    members = [
        Member(c, make("cartpoles"), tmp_path / "pop" / str(k), on_metrics=_log_to(logs[k]))
        for k, c in enumerate(configs)
    ]
    for m in members:
        m.run_dir.mkdir(parents=True)
    train_population(members)
    for k, c in enumerate(configs):
        alone: list = []
        train(c, make("cartpoles"), run_dir=tmp_path / "alone" / str(k), on_metrics=_log_to(alone))
        assert [(s, n) for s, n, _ in logs[k]] == [(s, n) for s, n, _ in alone]
        for (_, name, got), (_, _, expected) in zip(logs[k], alone, strict=True):
            if not name.startswith("perf/"):
                assert got == pytest.approx(expected, rel=1e-3, abs=1e-4), name
