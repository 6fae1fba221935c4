"""PPO for two players (decentralized), and ST-PPO, the approximated Stackelberg update.

Each player has its own Gaussian policy, whose mean is an `Actor` (act_limit·tanh), with
a learned state-independent log-std, and its own value network on its observation.
One epoch: roll out `rollout_steps` env steps with both stochastic policies → GAE(λ)
advantages and returns per player (player 1's reward is −r) → `pi_iters` clipped
policy steps and `v_iters` value steps per player. ST-PPO: the follower takes `k`
times as many policy steps as the leader on the same batch.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from stackarena.agents.config import PPOConfig
from stackarena.agents.networks import Actor, mlp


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
    """PPO's clipped surrogate (to maximize): mean min(ρ A, clip(ρ, 1±ε) A)."""
    ratio = torch.exp(logp - logp_old)
    return torch.min(ratio * adv, torch.clamp(ratio, 1 - clip, 1 + clip) * adv).mean()


class GaussianPlayer(torch.nn.Module):
    """A player's Gaussian policy (mean: an Actor) and value network."""

    def __init__(self, obs_dim: int, act_dim: int, act_limit: float, c: PPOConfig) -> None:
        super().__init__()
        self.actor = Actor(obs_dim, act_dim, c.hidden, act_limit, c.activation)
        self.log_std = torch.nn.Parameter(torch.full((act_dim,), c.init_log_std))
        self.value = mlp([obs_dim, *c.hidden, 1], c.activation)

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.actor(obs), torch.exp(self.log_std))

    def v(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value(obs).squeeze(-1)


class PPO:
    """Both players' PPO learners; `update` counts every policy step per player."""

    def __init__(self, config: PPOConfig, obs_dims, act_dims, act_limits) -> None:
        self.config = config
        self.device = torch.device(config.device)
        self.players = [
            GaussianPlayer(obs_dims[i], act_dims[i], act_limits[i], config).to(self.device)
            for i in range(2)
        ]
        self.pi_optims = [
            torch.optim.Adam([*p.actor.parameters(), p.log_std], lr=config.lr) for p in self.players
        ]
        self.v_optims = [
            torch.optim.Adam(p.value.parameters(), lr=config.v_lr) for p in self.players
        ]
        self.policy_steps = [0, 0]

    @classmethod
    def for_game(cls, configs: Any, spec: Any) -> PPO:
        """The learner for a game's `GameSpec` (how the training loop builds every one)."""
        if len(configs) != 1:
            raise ValueError("PPO trains one run per process (pack 1)")
        torch.manual_seed(configs[0].seed)
        return cls(configs[0], spec.obs_dims, spec.act_dims, spec.act_limits)

    @property
    def actors(self) -> list[Actor]:
        return [p.actor for p in self.players]

    @torch.no_grad()
    def sample(
        self, player: int, obs: np.ndarray, rng: torch.Generator
    ) -> tuple[np.ndarray, float, float]:
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        p = self.players[player]
        dist = p.distribution(x)
        noise = torch.randn(dist.mean.shape, generator=rng).to(self.device)
        action = dist.mean + dist.stddev * noise
        return action.cpu().numpy(), float(dist.log_prob(action).sum()), float(p.v(x))

    def update(self, batches: list[dict[str, torch.Tensor]]) -> list[dict[str, float]]:
        """One epoch's policy and value steps; the metrics of the one member."""
        return [self._update(batches)]

    def _update(self, batches: list[dict[str, torch.Tensor]]) -> dict[str, float]:
        c = self.config
        metrics: dict[str, float] = {}
        for i, (player, batch, iters) in enumerate(
            zip(self.players, batches, c.policy_iters(), strict=True)
        ):
            adv = batch["adv"]
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            for _ in range(iters):
                logp = player.distribution(batch["obs"]).log_prob(batch["act"]).sum(-1)
                loss = -clipped_objective(logp, batch["logp"], adv, c.clip)
                self.pi_optims[i].zero_grad(set_to_none=True)
                loss.backward()
                self.pi_optims[i].step()
                self.policy_steps[i] += 1
            for _ in range(c.v_iters):
                v_loss = ((player.v(batch["obs"]) - batch["ret"]) ** 2).mean()
                self.v_optims[i].zero_grad(set_to_none=True)
                v_loss.backward()
                self.v_optims[i].step()
            metrics[f"pi_loss_{i}"] = float(loss.detach())
            metrics[f"v_loss_{i}"] = float(v_loss.detach())
            metrics[f"policy_steps_{i}"] = float(iters)
        return metrics

    def state_dict(self) -> dict:
        return {
            "players": [p.state_dict() for p in self.players],
            "pi_optims": [o.state_dict() for o in self.pi_optims],
            "v_optims": [o.state_dict() for o in self.v_optims],
            "policy_steps": list(self.policy_steps),
        }

    # The training loop's interface to a population (of one, here) ---------------------
    @torch.no_grad()
    def corrupt_member(self, k: int) -> None:
        """Fault injection (`failpoints.fires("train:nan")`): the value networks become NaN."""
        for player in self.players:
            for p in player.value.parameters():
                p.fill_(float("nan"))

    def member_actors(self, k: int) -> list[dict]:
        return [a.state_dict() for a in self.actors]

    def member_state(self, k: int) -> dict:
        return self.state_dict()

    def load_member_states(self, states: list[dict]) -> None:
        self.load_state_dict(states[0])

    def load_state_dict(self, state: dict) -> None:
        for i in range(2):
            self.players[i].load_state_dict(state["players"][i])
            self.pi_optims[i].load_state_dict(state["pi_optims"][i])
            self.v_optims[i].load_state_dict(state["v_optims"][i])
        self.policy_steps = [int(x) for x in state["policy_steps"]]
