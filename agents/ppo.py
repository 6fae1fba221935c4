"""PPO for two players (decentralized), and ST-PPO, the approximated Stackelberg update,
for a population of K independent members trained together (K = 1: a single run).

Each player has its own Gaussian policy, whose mean is an `Actor` (act_limit·tanh), with
a learned state-independent log-std, and its own value network on its observation.
One epoch: roll out `rollout_steps` env steps with both stochastic policies → GAE(λ)
advantages and returns per player (player 1's reward is −r) → `pi_iters` clipped
policy steps and `v_iters` value steps per player. ST-PPO: the follower takes `k`
times as many policy steps as the leader on the same batch.

Every network is stacked (`StackedMLP`, a leading member axis) and so is Adam's state;
each member's loss is its own mean, and the members' losses are summed, so that each
member's gradients and steps are those it would take alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from stackarena.agents.config import PPOConfig
from stackarena.agents.maddpg import load_optim, member_optim
from stackarena.agents.networks import Actor, StackedActor, StackedMLP, mlp, per_member
from stackarena.agents.protocols import Learner


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    last_value: float,
    dones: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE(λ) advantages and discounted returns of one trajectory segment.

    `values[t]` is V(o_t); `dones[t]` is 1 when step t ended the game by termination
    (no bootstrap); `last_value` is V of the observation after the segment (0 if it
    ended in a termination, V(o) if it was cut by the segment's end or a time limit).
    """
    n = len(rewards)
    advantages = np.zeros(n)
    next_value, running = last_value, 0.0
    for t in reversed(range(n)):
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * nonterminal - values[t]
        running = delta + gamma * lam * nonterminal * running
        advantages[t] = running
        next_value = values[t]
    return advantages, advantages + values


def clipped_objective(
    logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, clip: float
) -> torch.Tensor:
    """PPO's clipped surrogate (to maximize): mean min(ρ A, clip(ρ, 1±ε) A) over the
    samples (the last axis; one per member where a member axis leads)."""
    ratio = torch.exp(logp - logp_old)
    return torch.min(ratio * adv, torch.clamp(ratio, 1 - clip, 1 + clip) * adv).mean(-1)


class GaussianPlayer(torch.nn.Module):
    """A player's Gaussian policy (mean: an Actor) and value network (one member's: what
    a member's state holds, and how each member is initialized)."""

    def __init__(self, obs_dim: int, act_dim: int, act_limit: float, c: PPOConfig) -> None:
        super().__init__()
        self.actor = Actor(obs_dim, act_dim, c.hidden, act_limit, c.activation)
        self.log_std = torch.nn.Parameter(torch.full((act_dim,), c.init_log_std))
        self.value = mlp([obs_dim, *c.hidden, 1], c.activation)


class GaussianPlayers(torch.nn.Module):
    """A player's K members, stacked: means (K, B, act), log-stds (K, act), values (K, B)."""

    def __init__(self, members: Sequence[GaussianPlayer], activation: str) -> None:
        super().__init__()
        self.actor = StackedActor([m.actor for m in members])
        self.log_std = torch.nn.Parameter(torch.stack([m.log_std.detach() for m in members]))
        self.value = StackedMLP([m.value for m in members], activation)

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.actor(obs), torch.exp(self.log_std).unsqueeze(1))

    def v(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value(obs).squeeze(-1)

    def member_state(self, k: int) -> dict[str, torch.Tensor]:
        """Member k as a `GaussianPlayer` state dict."""
        return {
            **self.actor.net.member_state(k, "actor.net."),
            "log_std": self.log_std[k].detach().clone(),
            **self.value.member_state(k, "value."),
        }

    @torch.no_grad()
    def load_member(self, k: int, state: dict[str, torch.Tensor]) -> None:
        self.actor.net.load_member(k, state, "actor.net.")
        self.log_std[k].copy_(state["log_std"])
        self.value.load_member(k, state, "value.")


class PPO:
    """Both players' PPO learners for K members; `update` counts every policy step per
    player."""

    def __init__(self, configs: Sequence[PPOConfig], obs_dims, act_dims, act_limits) -> None:
        configs = list(configs)
        c = self.config = configs[0]
        self.members = len(configs)
        self.device = torch.device(c.device)
        members: list[list[GaussianPlayer]] = [[], []]
        for member in configs:  # each member initialized from its own seed, as alone
            torch.manual_seed(member.seed)
            for i in range(2):
                members[i].append(GaussianPlayer(obs_dims[i], act_dims[i], act_limits[i], c))
        self.players = [GaussianPlayers(members[i], c.activation).to(self.device) for i in range(2)]
        self.pi_optims = [
            torch.optim.Adam([*p.actor.parameters(), p.log_std], lr=c.lr) for p in self.players
        ]
        self.v_optims = [torch.optim.Adam(p.value.parameters(), lr=c.v_lr) for p in self.players]
        self.policy_steps = [0, 0]

    @classmethod
    def for_game(cls, configs: Sequence[PPOConfig], spec: Any) -> PPO:
        """The population learner for a game's `GameSpec` (how the training loop builds
        every one)."""
        return cls(configs, spec.obs_dims, spec.act_dims, spec.act_limits)

    @torch.no_grad()
    def sample(
        self, player: int, obs: np.ndarray, rngs: Sequence[torch.Generator]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each member's sampled action, its log-probability and the value of its
        observation ((K, obs_dim) → (K, act_dim), (K,), (K,)); member k's noise comes
        from `rngs[k]`."""
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(1)
        p = self.players[player]
        dist = p.distribution(x)
        shape = dist.mean.shape[2:]
        noise = torch.stack([torch.randn(shape, generator=rng) for rng in rngs]).to(self.device)
        action = dist.mean + dist.stddev * noise.unsqueeze(1)
        logp = dist.log_prob(action).sum(-1)[:, 0]
        return action[:, 0].cpu().numpy(), logp.cpu().numpy(), p.v(x)[:, 0].cpu().numpy()

    @torch.no_grad()
    def values(self, player: int, obs: np.ndarray) -> np.ndarray:
        """Each member's value of its observation, (K, obs_dim) → (K,)."""
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(1)
        return self.players[player].v(x)[:, 0].cpu().numpy()

    def update(self, batches: list[dict[str, torch.Tensor]]) -> list[dict[str, float]]:
        """One epoch's policy and value steps on each member's rollout ((K, n, ·) per
        player); each member's metrics."""
        c = self.config
        metrics: dict[str, torch.Tensor] = {}
        for i, (player, batch, iters) in enumerate(
            zip(self.players, batches, c.policy_iters(), strict=True)
        ):
            adv = batch["adv"]
            adv = (adv - adv.mean(-1, keepdim=True)) / (adv.std(-1, keepdim=True) + 1e-8)
            for _ in range(iters):
                logp = player.distribution(batch["obs"]).log_prob(batch["act"]).sum(-1)
                loss = -clipped_objective(logp, batch["logp"], adv, c.clip)
                self.pi_optims[i].zero_grad(set_to_none=True)
                loss.sum().backward()  # the members share no parameter
                self.pi_optims[i].step()
                self.policy_steps[i] += 1
            for _ in range(c.v_iters):
                v_loss = ((player.v(batch["obs"]) - batch["ret"]) ** 2).mean(-1)
                self.v_optims[i].zero_grad(set_to_none=True)
                v_loss.sum().backward()
                self.v_optims[i].step()
            metrics[f"pi_loss_{i}"] = loss.detach()
            metrics[f"v_loss_{i}"] = v_loss.detach()
            metrics[f"policy_steps_{i}"] = torch.full_like(loss.detach(), float(iters))
        return per_member(metrics, self.members)

    @torch.no_grad()
    def corrupt_member(self, k: int) -> None:
        """Fault injection (`failpoints.fires("train:nan")`): member k's values become NaN."""
        for player in self.players:
            for p in player.value.parameters():
                p[k].fill_(float("nan"))

    # Checkpointing: each member's state as a single run's -------------------------------
    def member_actors(self, k: int) -> list[dict]:
        """Member k's mean actors, as `Actor` state dicts (what its actors file holds)."""
        return [p.actor.net.member_state(k) for p in self.players]

    def member_state(self, k: int) -> dict:
        return {
            "players": [p.member_state(k) for p in self.players],
            "pi_optims": [member_optim(o, k) for o in self.pi_optims],
            "v_optims": [member_optim(o, k) for o in self.v_optims],
            "policy_steps": list(self.policy_steps),
        }

    def load_member_states(self, states: Sequence[dict]) -> None:
        steps = {tuple(int(x) for x in s["policy_steps"]) for s in states}
        if len(steps) != 1:
            raise ValueError("a population resumes from one update")
        for k, s in enumerate(states):
            for i in range(2):
                self.players[i].load_member(k, s["players"][i])
        for i in range(2):
            load_optim(self.pi_optims[i], [s["pi_optims"][i] for s in states])
            load_optim(self.v_optims[i], [s["v_optims"][i] for s in states])
        self.policy_steps = list(steps.pop())


if TYPE_CHECKING:  # mypy: PPO keeps the learner protocol the training loop relies on
    _LEARNER: type[Learner] = PPO
