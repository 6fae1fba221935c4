"""MADDPG and ST-MADDPG on a two-player zero-sum game with a centralized critic.

One update, top to bottom: sample a batch → critic loss (TD target from the target
networks) → actors (both actions recomputed from the current actors; the leader's
gradient is the regularized total derivative under ST-MADDPG) → Polyak averaging.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from stackarena.agents.config import MADDPGConfig
from stackarena.agents.networks import Actor, Critic
from stackarena.agents.stackelberg import (
    Workspace,
    check_fast_path,
    critic_game_gradients,
    plain_game_gradients,
    reference_game_gradients,
)


@dataclass(frozen=True)
class GameSpec:
    """The dimensions a learner needs from a two-player game."""

    agents: tuple[str, str]
    obs_dims: tuple[int, int]
    act_dims: tuple[int, int]
    act_limits: tuple[float, float]
    state_dim: int

    @classmethod
    def from_env(cls, env) -> GameSpec:
        agents = tuple(env.possible_agents)
        if len(agents) != 2:
            raise ValueError(f"a two-player game is needed, got agents {agents}")
        obs = [env.observation_space(a) for a in agents]
        act = [env.action_space(a) for a in agents]
        for a, space in zip(agents, act, strict=True):
            if not np.allclose(space.low, -space.high):
                raise ValueError(f"{a}'s action space must be symmetric about 0")
        return cls(
            agents=(agents[0], agents[1]),
            obs_dims=(obs[0].shape[0], obs[1].shape[0]),
            act_dims=(act[0].shape[0], act[1].shape[0]),
            act_limits=(float(act[0].high.max()), float(act[1].high.max())),
            state_dim=env.state_space.shape[0],
        )


class MADDPG:
    """Two deterministic actors and one centralized critic of player 0's return."""

    def __init__(self, config: MADDPGConfig, spec: GameSpec) -> None:
        self.config = config
        self.spec = spec
        self.device = torch.device(config.device)
        c = config
        self.actors = [
            Actor(spec.obs_dims[i], spec.act_dims[i], c.hidden, spec.act_limits[i], c.activation)
            for i in range(2)
        ]
        self.critic = Critic(
            spec.state_dim,
            spec.act_dims,
            c.hidden,
            c.critic_activation,
            warn_piecewise_linear=c.stackelberg,
        )
        if c.stackelberg and c.stackelberg_backend == "fast":
            for net in [*self.actors, self.critic]:
                check_fast_path(net)  # refuse, never compute something else
        for net in [*self.actors, self.critic]:
            net.to(self.device)
        self.target_actors = [copy.deepcopy(a).requires_grad_(False) for a in self.actors]
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optims = [
            torch.optim.Adam(a.parameters(), lr=c.lr, fused=True) for a in self.actors
        ]
        critic_lr = c.lr if c.critic_lr is None else c.critic_lr
        self.critic_optim = torch.optim.Adam(self.critic.parameters(), lr=critic_lr, fused=True)
        self._actor_params = [list(a.parameters()) for a in self.actors]
        self._online: list[torch.Tensor] = [
            p for net in [*self.actors, self.critic] for p in net.parameters()
        ]
        self._targets: list[torch.Tensor] = [
            p for net in [*self.target_actors, self.target_critic] for p in net.parameters()
        ]
        self._workspace = Workspace()  # the actor updates' buffers, kept between updates
        self.updates = 0

    @classmethod
    def for_game(cls, config: MADDPGConfig, spec: GameSpec) -> MADDPG:
        """The learner for a game's `GameSpec` (how the training loop builds every one)."""
        return cls(config, spec)

    # Acting ---------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, player: int, obs: np.ndarray) -> np.ndarray:
        """Deterministic action(s) of `player` for an observation or a batch of them."""
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        return self.actors[player](x).cpu().numpy()

    # Learning -------------------------------------------------------------------------
    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        c = self.config
        metrics = self._update_critic(batch)
        state, obs = batch["state"], (batch["obs0"], batch["obs1"])
        if c.stackelberg:
            assert c.leader is not None
            extra: dict = {}
            if c.stackelberg_backend == "reference":
                total = reference_game_gradients  # autograd's double backward
            else:
                total, extra = critic_game_gradients, {"workspace": self._workspace}
            (g0, g1), diag = total(
                self.critic,
                (self.actors[0], self.actors[1]),
                state,
                obs,
                leader=c.leader,
                lam=c.lam,
                cg_iters=c.cg_iters,
                cg_tol=c.cg_tol,
                **extra,
            )
            metrics.update(diag)
        else:
            g0, g1 = plain_game_gradients(
                self.critic, (self.actors[0], self.actors[1]), state, obs, self._workspace
            )
        for player, (params, grads, optim) in enumerate(
            zip(self._actor_params, (g0, g1), self.actor_optims, strict=True)
        ):
            if c.train_only is not None and player != c.train_only:
                continue  # frozen: the other player best-responds to it
            for p, g in zip(params, grads, strict=True):
                p.grad = g
            optim.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._targets, self._online, c.tau)
        self.updates += 1
        return metrics

    def _update_critic(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        c = self.config
        with torch.no_grad():
            next_a0 = self.target_actors[0](batch["next_obs0"])
            next_a1 = self.target_actors[1](batch["next_obs1"])
            q_next = self.target_critic(batch["next_state"], next_a0, next_a1)
            target = batch["reward"] + c.gamma * (1.0 - batch["done"]) * q_next
        q = self.critic(batch["state"], batch["act0"], batch["act1"])
        loss = F.mse_loss(q, target)
        self.critic_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_optim.step()
        return {"critic_loss": float(loss.detach()), "q_mean": float(q.detach().mean())}

    # Checkpointing --------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "actors": [a.state_dict() for a in self.actors],
            "critic": self.critic.state_dict(),
            "target_actors": [a.state_dict() for a in self.target_actors],
            "target_critic": self.target_critic.state_dict(),
            "actor_optims": [o.state_dict() for o in self.actor_optims],
            "critic_optim": self.critic_optim.state_dict(),
            "updates": self.updates,
        }

    def load_actors(self, actors: list[dict]) -> None:
        """Start both actors (and their targets) from stored parameters."""
        for i in range(2):
            self.actors[i].load_state_dict(actors[i])
            self.target_actors[i].load_state_dict(actors[i])

    def load_state_dict(self, state: dict) -> None:
        for i in range(2):
            self.actors[i].load_state_dict(state["actors"][i])
            self.target_actors[i].load_state_dict(state["target_actors"][i])
            self.actor_optims[i].load_state_dict(state["actor_optims"][i])
        self.critic.load_state_dict(state["critic"])
        self.target_critic.load_state_dict(state["target_critic"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.updates = int(state["updates"])
