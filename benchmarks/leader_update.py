"""Time of one ST-MADDPG leader update over one plain actor update, same run.

    python benchmarks/leader_update.py [--device cpu] [--repeats 400]

Leader update: the regularized total derivative with 5 CG iterations (the follower's
plain gradient comes with it) + the optimizer step. Plain actor update: the gradient
of J for one actor + the optimizer step. Batch 100, 2×256 networks, one thread,
CompetitiveCartpoles-v0 dimensions, a learner of one member (`--members K`: K members,
times per member). The ratio is printed last (goal ≤ 4).
"""

from __future__ import annotations

import argparse
import time

import torch

from stackarena.agents.config import default_config
from stackarena.agents.maddpg import MADDPG, GameSpec
from stackarena.agents.stackelberg import critic_game_gradients
from stackarena.envs import make


def timed(fn, repeats: int, device: torch.device) -> float:
    for _ in range(10):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=400)
    parser.add_argument("--batch", type=int, default=100)
    parser.add_argument("--members", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(1)
    device = torch.device(args.device)
    spec = GameSpec.from_env(make("cartpoles"))
    config = default_config("CompetitiveCartpoles-v0", "st-maddpg", device=args.device)
    k = args.members
    learner = MADDPG([config.replace(seed=s) for s in range(k)], spec)
    g = torch.Generator(device="cpu").manual_seed(0)
    state = torch.randn(k, args.batch, spec.state_dim, generator=g).to(device)
    obs = tuple(torch.randn(k, args.batch, d, generator=g).to(device) for d in spec.obs_dims)
    actor, optim = learner.actors[0], learner.actor_optims[0]
    params = list(actor.parameters())

    def plain() -> None:
        j = learner.critic(state, actor(obs[0]), learner.actors[1](obs[1]).detach()).mean(-1).sum()
        for p, grad in zip(params, torch.autograd.grad(-j, params), strict=True):
            p.grad = grad
        optim.step()

    def leader() -> None:
        grads, _ = critic_game_gradients(
            learner.critic,
            (learner.actors[0], learner.actors[1]),
            state,
            obs,  # type: ignore[arg-type]
            leader=0,
            lam=1.0,
            cg_iters=5,
            cg_tol=0.0,
        )
        for p, grad in zip(params, grads[0], strict=True):
            p.grad = grad.contiguous()
        optim.step()

    # Interleaved rounds, best of each: a shared machine's noise hits both alike.
    rounds = 20
    plain_times, leader_times = [], []
    for _ in range(rounds):
        plain_times.append(timed(plain, args.repeats // rounds, device))
        leader_times.append(timed(leader, args.repeats // rounds, device))
    t_plain, t_leader = min(plain_times) / k, min(leader_times) / k
    print(f"plain actor update:   {t_plain * 1e3:8.3f} ms")
    print(f"ST-MADDPG leader update (5 CG iterations): {t_leader * 1e3:8.3f} ms")
    print(f"ratio leader/plain: {t_leader / t_plain:.2f}")


if __name__ == "__main__":
    main()
