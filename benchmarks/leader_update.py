"""Time of one ST-MADDPG leader update over one plain actor update, same run.

    python benchmarks/leader_update.py [--solver cg] [--products 5] [--critic-head linear]

Leader update: the regularized total derivative with a budget of `--products` (5)
Hessian-vector products (the follower's plain gradient comes with it) + the optimizer
step, by the registered solver `--solver` and, as the reference, by `cg`, through a
critic of `--critic-head` (with `bounded`, the same update through the linear head is
timed too, and the line `critic head bounded: <h>x linear` printed). Plain actor update: the
gradient of J for one actor + the optimizer step. Batch 100, 2×256 networks, one
thread, CompetitiveCartpoles-v0 dimensions, a learner of one member (`--members K`: K
members, times per member). Before it, the arithmetic of each update, counted rather
than timed: the multiply-adds of its matrix products (read from the profiler's record of
the operators and their shapes), over the plain update's. The last line is
`solver NAME: <r>x plain, <s>x cg` (goals: r ≤ 4 for cg; s ≤ 1.3 for the chosen solver).
"""

from __future__ import annotations

import argparse
import time

import torch

from stackarena.agents.config import default_config
from stackarena.agents.maddpg import MADDPG
from stackarena.agents.protocols import GameSpec
from stackarena.agents.solvers import SOLVERS, solver
from stackarena.agents.stackelberg import LeaderSolve, critic_game_gradients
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


# The matrix-product operators and where their two factors are among the inputs.
PRODUCTS = {"aten::mm": 0, "aten::bmm": 0, "aten::addmm": 1, "aten::baddbmm": 1,
            "aten::addmm_": 1, "aten::baddbmm_": 1}  # fmt: skip


def multiply_adds(fn) -> int:
    """The multiply-adds of the matrix products one call of `fn` runs."""
    from torch.profiler import ProfilerActivity, profile

    fn()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        fn()
    total = 0
    for event in prof.events():
        first = PRODUCTS.get(event.name)
        if first is None:
            continue
        a, b = event.input_shapes[first : first + 2]
        batch = 1
        for d in a[:-2]:
            batch *= d
        total += batch * a[-2] * a[-1] * b[-1]
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=400)
    parser.add_argument("--batch", type=int, default=100)
    parser.add_argument("--members", type=int, default=1)
    parser.add_argument("--solver", default="cg", choices=sorted(SOLVERS))
    parser.add_argument("--products", type=int, default=5)
    parser.add_argument("--critic-head", default="linear", choices=["linear", "bounded"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    device = torch.device(args.device)
    spec = GameSpec.from_env(make("cartpoles"))
    config = default_config(
        "CompetitiveCartpoles-v0", "st-maddpg", device=args.device, critic_head=args.critic_head
    )
    k = args.members
    learner = MADDPG([config.replace(seed=s) for s in range(k)], spec)
    linear = MADDPG([config.replace(seed=s, critic_head="linear") for s in range(k)], spec)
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

    def leader_update(name: str, critic=learner.critic):
        request = LeaderSolve(1.0, args.products, 0.0, name, solver(name).initial_state(k, 1.0))

        def update() -> None:
            grads, _ = critic_game_gradients(
                critic,
                (learner.actors[0], learner.actors[1]),
                state,
                obs,  # type: ignore[arg-type]
                0,
                request,
            )
            for p, grad in zip(params, grads[0], strict=True):
                p.grad = grad.contiguous()
            optim.step()

        return update

    # Interleaved rounds, best of each: a shared machine's noise hits all alike.
    rounds = 20
    fns = {"plain": plain, "cg": leader_update("cg"), args.solver: leader_update(args.solver)}
    if args.critic_head == "bounded":
        fns["linear head"] = leader_update(args.solver, linear.critic)
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            times[name].append(timed(fn, args.repeats // rounds, device))
    best = {name: min(t) / k for name, t in times.items()}
    print(f"plain actor update:   {best['plain'] * 1e3:8.3f} ms")
    for name in dict.fromkeys(["cg", args.solver]):
        print(
            f"ST-MADDPG leader update ({name}, {args.products} products): "
            f"{best[name] * 1e3:8.3f} ms"
        )
    macs = {name: multiply_adds(fns[name]) for name in dict.fromkeys(["plain", "cg", args.solver])}
    shown = ", ".join(f"{n} {macs[n] / macs['plain']:.2f}x" for n in macs if n != "plain")
    print(f"multiply-adds in matrix products, over the plain update's: {shown}")
    if "linear head" in best:
        print(f"critic head bounded: {best[args.solver] / best['linear head']:.2f}x linear")
    print(
        f"solver {args.solver}: {best[args.solver] / best['plain']:.2f}x plain, "
        f"{best[args.solver] / best['cg']:.2f}x cg"
    )


if __name__ == "__main__":
    main()
