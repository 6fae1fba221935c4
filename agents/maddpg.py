"""MADDPG and ST-MADDPG on a two-player zero-sum game with a centralized critic, for a
population of K independent members (the seeds of one setting) trained together.

One update, top to bottom: sample a batch per member → critic loss (TD target from the
target networks) → actors (both actions recomputed from the current actors; the
leader's gradient is the regularized total derivative under ST-MADDPG) → Polyak
averaging. Every network is stacked (`StackedMLP`: a leading member axis, one batched
product per layer for all members), and so is Adam's state; the members share no
parameter, so each member's numbers are those it would have alone. K = 1 is a single
run, by the same code.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from stackarena.agents.config import MADDPGConfig, population_key, return_bound
from stackarena.agents.networks import Actor, Critic, StackedActor, StackedCritic, per_member
from stackarena.agents.protocols import GameSpec, Learner, StartsFromPair
from stackarena.agents.solvers import solver
from stackarena.agents.stackelberg import (
    LeaderSolve,
    Workspace,
    check_fast_path,
    critic_game_gradients,
    plain_game_gradients,
    reference_game_gradients,
)

# Every this many updates, the actors' objective J = E[Q(s, μ0(o0), μ1(o1))] on the batch
# is logged (`update/actor_objective`: player 0's actor maximizes it, player 1's minimizes
# it; their losses are −J and J); one critic pass, a tenth of the updates
OBJECTIVE_EVERY = 10


class MADDPG:
    """Two deterministic actors and one centralized critic of player 0's return, for each
    of K members (`configs`, equal but for `MEMBER_FIELDS`)."""

    def __init__(self, configs: Sequence[MADDPGConfig], spec: GameSpec) -> None:
        configs = list(configs)
        c = configs[0]
        for other in configs[1:]:
            if population_key(other.to_dict()) != population_key(c.to_dict()):
                raise ValueError("the members of a population differ only in seed and init")
        self.config, self.configs, self.spec = c, configs, spec
        self.members = len(configs)
        self.device = torch.device(c.device)
        c.check_for_game(spec.reward_bound)
        self.return_bound = return_bound(spec.reward_bound, c.gamma)  # inf: none
        head_bound = self.return_bound if c.critic_head == "bounded" else None
        actors: list[list[Actor]] = [[], []]
        critics: list[Critic] = []
        for member in configs:  # each member initialized from its own seed, as alone
            torch.manual_seed(member.seed)
            for i in range(2):
                actors[i].append(
                    Actor(
                        spec.obs_dims[i],
                        spec.act_dims[i],
                        c.hidden,
                        spec.act_limits[i],
                        c.activation,
                    )
                )
            critics.append(
                Critic(
                    spec.state_dim,
                    spec.act_dims,
                    c.hidden,
                    c.critic_activation,
                    warn_piecewise_linear=c.stackelberg and not critics,
                    bound=head_bound,
                )
            )
        if c.stackelberg and c.stackelberg_backend == "fast":
            for net in [actors[0][0], actors[1][0], critics[0]]:
                check_fast_path(net)  # refuse, never compute something else
        self.actors = [StackedActor(actors[i]).to(self.device) for i in range(2)]
        self.critic = StackedCritic(critics).to(self.device)
        self.target_actors = [copy.deepcopy(a).requires_grad_(False) for a in self.actors]
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optims = [
            torch.optim.Adam(a.parameters(), lr=c.lr, fused=True) for a in self.actors
        ]
        critic_lr = c.lr if c.critic_lr is None else c.critic_lr
        self.critic_optim = torch.optim.Adam(self.critic.parameters(), lr=critic_lr, fused=True)
        self._actor_params = [list(a.parameters()) for a in self.actors]
        self._critic_params = list(self.critic.parameters())
        self._online: list[torch.Tensor] = [
            p for net in [*self.actors, self.critic] for p in net.parameters()
        ]
        self._targets: list[torch.Tensor] = [
            p for net in [*self.target_actors, self.target_critic] for p in net.parameters()
        ]
        self.updates = 0
        self.solver_state = solver(c.solver).initial_state(self.members, c.lam_mean)
        self._workspace = Workspace()  # the leader update's blocks, kept between updates

    @classmethod
    def for_game(cls, configs: Sequence[MADDPGConfig], spec: GameSpec) -> MADDPG:
        """The population learner for a game's `GameSpec` (how the training loop builds
        every one)."""
        return cls(configs, spec)

    # Acting ---------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, player: int, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions of `player`, one per member: (K, obs_dim) → (K, act_dim)."""
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        return self.actors[player](x.unsqueeze(1))[:, 0].cpu().numpy()

    # Learning -------------------------------------------------------------------------
    def update(self, batch: dict[str, torch.Tensor]) -> list[dict[str, float]]:
        """One update of every member on its batch ((K, B, ·) tensors); each member's
        metrics."""
        c = self.config
        metrics = self._update_critic(batch)
        state, obs = batch["state"], (batch["obs0"], batch["obs1"])
        actors = (self.actors[0], self.actors[1])
        if self.updates % OBJECTIVE_EVERY == 0:  # the actors' objective, before their step
            with torch.no_grad():
                played = self.critic(state, actors[0](obs[0]), actors[1](obs[1]))
            metrics["actor_objective"] = played.mean(-1)
        if c.stackelberg:
            assert c.leader is not None
            # the hand-written passes, or autograd's double backward (the reference)
            total = (
                reference_game_gradients
                if c.stackelberg_backend == "reference"
                else critic_game_gradients
            )
            check = c.residual_every > 0 and self.updates % c.residual_every == 0
            request = LeaderSolve(
                c.lam_mean,
                c.cg_iters,
                c.cg_tol,
                c.solver,
                self.solver_state,
                check,
                self._workspace,
            )
            (g0, g1), diag = total(self.critic, actors, state, obs, c.leader, request)
            self.solver_state = request.state
            metrics.update(diag)
        else:
            g0, g1 = plain_game_gradients(self.critic, actors, state, obs)
        for player, (params, grads, optim) in enumerate(
            zip(self._actor_params, (g0, g1), self.actor_optims, strict=True)
        ):
            if c.train_only is not None and player != c.train_only:
                continue  # frozen: the other player best-responds to it
            for p, g in zip(params, grads, strict=True):
                p.grad = g.contiguous()  # (fused Adam reads the gradient as laid out as p)
            optim.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._targets, self._online, c.tau)
        self.updates += 1
        return per_member(metrics, self.members)

    @torch.no_grad()
    def td_target(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Each sample's TD target from the target networks ((K, B)), clipped to the
        return bound under `target_clip`, and each member's share of targets that were
        outside the bound before the clip ((K,))."""
        c = self.config
        next_a0 = self.target_actors[0](batch["next_obs0"])
        next_a1 = self.target_actors[1](batch["next_obs1"])
        q_next = self.target_critic(batch["next_state"], next_a0, next_a1)
        target = batch["reward"] + c.gamma * (1.0 - batch["done"]) * q_next
        bound = self.return_bound
        outside = (target.abs() > bound).to(target.dtype).mean(-1)
        if c.target_clip and math.isfinite(bound):
            target = target.clamp(-bound, bound)
        return target, outside

    def _update_critic(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        c = self.config
        target, target_out = self.td_target(batch)
        q = self.critic(batch["state"], batch["act0"], batch["act1"])
        if c.critic_loss == "huber":  # each member's own mean loss
            losses = F.huber_loss(q, target, reduction="none", delta=1.0).mean(-1)
        else:
            losses = (q - target).square().mean(-1)
        self.critic_optim.zero_grad(set_to_none=True)
        losses.sum().backward()  # the members share no parameter: each gets its own
        if c.critic_grad_clip > 0:
            clip_member_grads(self._critic_params, c.critic_grad_clip)
        self.critic_optim.step()
        q = q.detach()
        return {
            "critic_loss": losses.detach(),
            "q_mean": q.mean(-1),
            # per sample, not a mean (MetricLog keeps the interval's extremes of these)
            "q_min": q.amin(-1),
            "q_max": q.amax(-1),
            "q_out_of_bound": (q.abs() > self.return_bound).to(q.dtype).mean(-1),
            "target_out_of_bound": target_out,
        }

    @torch.no_grad()
    def corrupt_member(self, k: int) -> None:
        """Fault injection (`failpoints.fires("train:nan")`): member k's critic becomes NaN."""
        for p in self.critic.parameters():
            p[k].fill_(float("nan"))

    # Checkpointing: each member's state as a single run's -------------------------------
    def member_actors(self, k: int) -> list[dict[str, torch.Tensor]]:
        """Member k's actors, as `Actor` state dicts (what its actors file holds)."""
        return [a.net.member_state(k) for a in self.actors]

    def member_state(self, k: int) -> dict:
        """Member k's networks and optimizer states, as a single learner's."""
        return {
            "actors": self.member_actors(k),
            "critic": self.critic.net.member_state(k),
            "target_actors": [a.net.member_state(k) for a in self.target_actors],
            "target_critic": self.target_critic.net.member_state(k),
            "actor_optims": [member_optim(o, k) for o in self.actor_optims],
            "critic_optim": member_optim(self.critic_optim, k),
            "updates": self.updates,
            "solver": {name: value[k].clone() for name, value in self.solver_state.items()},
        }

    def load_actors(self, k: int, actors: list[dict]) -> None:
        """Start member k's actors (and their targets) from stored parameters."""
        for i in range(2):
            self.actors[i].net.load_member(k, actors[i])
            self.target_actors[i].net.load_member(k, actors[i])

    def load_member_states(self, states: Sequence[dict]) -> None:
        """Every member's `member_state`, saved at the same update."""
        updates = {int(s["updates"]) for s in states}
        if len(updates) != 1:
            raise ValueError(f"a population resumes from one update, got {sorted(updates)}")
        for k, s in enumerate(states):
            for i in range(2):
                self.actors[i].net.load_member(k, s["actors"][i])
                self.target_actors[i].net.load_member(k, s["target_actors"][i])
            self.critic.net.load_member(k, s["critic"])
            self.target_critic.net.load_member(k, s["target_critic"])
        for i in range(2):
            load_optim(self.actor_optims[i], [s["actor_optims"][i] for s in states])
        load_optim(self.critic_optim, [s["critic_optim"] for s in states])
        self.updates = updates.pop()
        for name in self.solver_state:  # (a state saved before the solver kept one: as new)
            if all(name in s.get("solver", {}) for s in states):
                self.solver_state[name] = torch.stack([s["solver"][name] for s in states])


def clip_member_grads(params: Sequence[torch.Tensor], max_norm: float) -> None:
    """Scale each member's gradient (the leading axis of every parameter) to norm ≤
    `max_norm`, as `clip_grad_norm_` would for that member alone."""
    members = params[0].shape[0]
    squares = torch.stack(
        [p.grad.reshape(members, -1).square().sum(1) for p in params if p.grad is not None]
    )
    norms = squares.sum(0).sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for p in params:
        if p.grad is not None:
            p.grad.mul_(scale.view(-1, *([1] * (p.grad.dim() - 1))))


def member_optim(optim: torch.optim.Optimizer, k: int) -> dict:
    """Member k's slice of a stacked Adam, as a single network's Adam state dict."""
    saved = optim.state_dict()
    state = {
        index: {
            name: value if name == "step" else value[k].clone() for name, value in entry.items()
        }
        for index, entry in saved["state"].items()
    }
    return {"state": state, "param_groups": saved["param_groups"]}


def load_optim(optim: torch.optim.Optimizer, members: Sequence[dict]) -> None:
    """Stack the members' Adam state dicts (one step count: they update together)."""
    first = members[0]
    state = {
        index: {
            name: value
            if name == "step"
            else torch.stack([m["state"][index][name] for m in members])
            for name, value in entry.items()
        }
        for index, entry in first["state"].items()
    }
    optim.load_state_dict({"state": state, "param_groups": first["param_groups"]})


if TYPE_CHECKING:  # mypy: MADDPG keeps the protocols the training loop relies on
    _LEARNER: type[Learner] = MADDPG
    _PAIR: type[StartsFromPair] = MADDPG
