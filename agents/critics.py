"""A run's final critic (`critic-<step>.pt`, `run_files`), checked against the returns
the final actors actually earn, and the batches a probe draws by playing them.

The check (`q_over_return`) holds for any game, with or without a reward bound: the
final actors play a few deterministic episodes; at every visited state the critic's
Q(s, μ0(o0), μ1(o1)) is set against the Monte-Carlo discounted return of player 0 from
that state on (Q is player 0's return). A state too near a truncated episode's end has
an unknown tail and is left out (the tail γ^h of the states kept is at most `TAIL`).
`ratio` = mean Q / mean return: above `FLAG_ABOVE` (1.5) the critic over-estimates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stackarena.agents.checkpoint import load_checkpoint
from stackarena.agents.config import MADDPGConfig
from stackarena.agents.critic_metrics import METRICS
from stackarena.agents.maddpg import MADDPG
from stackarena.agents.protocols import GameSpec

TAIL = 0.05  # the largest discount weight of an unobserved tail a kept state may have


def load_learner(config: MADDPGConfig, env: Any, actors: Path, critic: Path | None) -> MADDPG:
    """A one-member learner holding a run's actors (and critic, where given) from their
    files."""
    learner = MADDPG([config.replace(device="cpu")], GameSpec.from_env(env))
    saved = load_checkpoint(actors)["learner"]["actors"]
    for i in range(2):
        learner.actors[i].net.load_member(0, saved[i])
    if critic is not None:
        learner.critic.net.load_member(0, load_checkpoint(critic)["critic"])
    return learner


@dataclass(frozen=True)
class Episode:
    """One played episode: the critic's inputs at each step, player 0's rewards, and
    whether it ended by termination (its tail known) or truncation."""

    state: np.ndarray
    obs: tuple[np.ndarray, np.ndarray]
    act: tuple[np.ndarray, np.ndarray]
    reward: np.ndarray
    next_state: np.ndarray
    next_obs: tuple[np.ndarray, np.ndarray]
    terminated: bool


FIELDS = ("s", "o0", "o1", "a0", "a1", "r", "s1", "n0", "n1")  # an `Episode`'s columns


def play(learner: MADDPG, env: Any, episodes: int, seed: int, noise: float = 0.0) -> list[Episode]:
    """`episodes` games of the learner's actors (member 0), Gaussian noise of `noise` ×
    the action limit on each action (0: deterministic)."""
    agents = env.possible_agents
    spaces = [env.action_space(a) for a in agents]
    rng = np.random.default_rng(seed)
    out = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        rows: dict[str, list[Any]] = {k: [] for k in FIELDS}
        while True:
            state, acts = env.state(), []
            for i, agent in enumerate(agents):
                a = learner.act(i, obs[agent][None])[0]
                if noise > 0:
                    a = a + noise * spaces[i].high * rng.standard_normal(a.shape)
                acts.append(np.clip(a, spaces[i].low, spaces[i].high).astype(np.float32))
            nxt, rewards, terms, truncs, _ = env.step(dict(zip(agents, acts, strict=True)))
            values = (state, obs[agents[0]], obs[agents[1]], *acts, rewards[agents[0]],
                      env.state(), nxt[agents[0]], nxt[agents[1]])  # fmt: skip
            for key, value in zip(FIELDS, values, strict=True):
                rows[key].append(value)
            obs = nxt
            if terms[agents[0]] or truncs[agents[0]]:
                break
        c = {k: np.asarray(v, dtype=np.float32) for k, v in rows.items()}
        out.append(Episode(c["s"], (c["o0"], c["o1"]), (c["a0"], c["a1"]), c["r"], c["s1"],
                           (c["n0"], c["n1"]), bool(terms[agents[0]])))  # fmt: skip
    return out


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = Σ_k γ^k r_{t+k} to the episode's end, for every t."""
    out = np.empty(len(rewards), dtype=np.float64)
    total = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        total = float(rewards[t]) + gamma * total
        out[t] = total
    return out


@dataclass(frozen=True)
class QOverReturn:
    q_mean: float  # mean Q over the kept states
    mc_return: float  # mean discounted return from them
    ratio: float  # q_mean / mc_return (nan where the mean return is ≤ 0)
    states: int  # states kept

    def metrics(self) -> dict[str, float]:
        """As stored (`eval/*`): the finite ones (no ratio where the mean return is ≤ 0,
        whose sign would turn its meaning)."""
        values = (self.ratio, self.q_mean, self.mc_return, float(self.states))
        return {n: v for n, v in zip(METRICS, values, strict=True) if math.isfinite(v)}


def q_over_return(learner: MADDPG, env: Any, episodes: int = 5, seed: int = 0) -> QOverReturn:
    """The critic's Q against the Monte-Carlo returns of the actors' own play (module
    doc)."""
    gamma = learner.config.gamma
    keep_tail = math.inf if gamma >= 1 else math.ceil(math.log(TAIL) / math.log(gamma))
    qs, returns = [], []
    for ep in play(learner, env, episodes, seed):
        g = discounted_returns(ep.reward, gamma)
        n = len(g) if ep.terminated else max(0, len(g) - int(min(keep_tail, len(g))))
        if n == 0:
            continue
        with torch.no_grad():
            q = learner.critic(
                torch.as_tensor(ep.state[:n])[None],
                torch.as_tensor(ep.act[0][:n])[None],
                torch.as_tensor(ep.act[1][:n])[None],
            )
        qs.append(q.reshape(-1).double().numpy())
        returns.append(g[:n])
    if not qs:
        return QOverReturn(math.nan, math.nan, math.nan, 0)
    q_all, g_all = np.concatenate(qs), np.concatenate(returns)
    q_mean, g_mean = float(q_all.mean()), float(g_all.mean())
    ratio = q_mean / g_mean if g_mean > 0 else math.nan
    return QOverReturn(q_mean, g_mean, ratio, len(q_all))


def played_batches(
    learner: MADDPG, env: Any, batch_size: int, count: int, seed: int = 0
) -> list[dict[str, torch.Tensor]]:
    """`count` batches ((1, B, ·) tensors, as `probe.sample_batches` gives) of
    transitions drawn from games of the learner's actors with its exploration noise:
    what a probe reads where a run's replay is not kept."""
    episodes: list[Episode] = []  # a pool of at least 4 batches' worth of transitions
    while sum(len(e.reward) for e in episodes) < 4 * batch_size:
        episodes += play(learner, env, 1, seed + len(episodes), noise=learner.config.noise)
    pool = {
        "state": np.concatenate([e.state for e in episodes]),
        "obs0": np.concatenate([e.obs[0] for e in episodes]),
        "obs1": np.concatenate([e.obs[1] for e in episodes]),
        "act0": np.concatenate([e.act[0] for e in episodes]),
        "act1": np.concatenate([e.act[1] for e in episodes]),
        "reward": np.concatenate([e.reward for e in episodes]),
        "next_state": np.concatenate([e.next_state for e in episodes]),
        "next_obs0": np.concatenate([e.next_obs[0] for e in episodes]),
        "next_obs1": np.concatenate([e.next_obs[1] for e in episodes]),
        "done": np.concatenate(
            [np.eye(1, len(e.reward), len(e.reward) - 1)[0] * e.terminated for e in episodes]
        ).astype(np.float32),
    }
    rng = np.random.default_rng(seed)
    size = len(pool["reward"])
    out = []
    for _ in range(count):
        idx = rng.integers(0, size, batch_size)
        out.append({k: torch.from_numpy(a[idx]).unsqueeze(0) for k, a in pool.items()})
    return out
