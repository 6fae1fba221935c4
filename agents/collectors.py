"""The collectors: how each kind of learner gets its training batches from its members'
games (MADDPG: a replay buffer filled one env step a call; PPO: rollouts with GAE), and
the episodes they count. One class per kind, named by the algorithm's registry entry."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from stackarena.agents.config import MADDPGConfig
from stackarena.agents.maddpg import MADDPG
from stackarena.agents.ppo import PPO, PPOConfig, gae
from stackarena.agents.protocols import CollectorClass, GameSpec
from stackarena.agents.replay import ReplayBuffer

MetricsCallback = Callable[[int, dict[str, float]], None]


class Episodes:
    """The running episode's return and length, and the count of finished ones."""

    def __init__(self, emit: MetricsCallback) -> None:
        self.emit = emit
        self.count, self.ret, self.length = 0, 0.0, 0
        self.last_score: float | None = None

    def step(self, reward: float) -> None:
        self.ret += float(reward)  # (a Python float: states load with weights_only)
        self.length += 1

    def end(self, step: int) -> None:
        self.count += 1
        self.emit(step, {"episode/score": self.ret, "episode/length": self.length})
        self.last_score = self.ret
        self.ret, self.length = 0.0, 0

    def state(self) -> dict[str, Any]:
        return {"episodes": self.count, "episode_return": self.ret, "episode_length": self.length}

    def load(self, saved: dict[str, Any]) -> None:
        self.count = int(saved["episodes"])
        self.ret, self.length = float(saved["episode_return"]), int(saved["episode_length"])


def start_game(env: Any, saved: dict[str, Any] | None, env_seed: int) -> tuple[Any, int]:
    """A fresh game from the run's seed, or the saved one mid-episode (with torch's
    generator): the observations and the env step to go on from."""
    if saved is None:
        obs, _ = env.reset(seed=env_seed)
        return obs, 0
    torch.set_rng_state(saved["rng"]["torch"])
    env.restore(saved["env"])
    return env.observe(), int(saved["step"])


class ReplayCollector:
    """MADDPG's collector, for K members: one env step of each member's game a call
    (uniform random warm-up, then the actors with Gaussian noise) into the members'
    replay buffers; a sampled batch per member once updates are due. Each member draws
    from its own generators, in the order a single run would."""

    def __init__(
        self,
        configs: Sequence[MADDPGConfig],
        envs: Sequence[Any],
        learner: MADDPG,
        spec: GameSpec,
        episodes: Sequence[Episodes],
        rngs: Sequence[tuple[np.random.Generator, np.random.Generator, int]],
    ) -> None:
        c = configs[0]
        self.c, self.envs, self.learner, self.spec = c, list(envs), learner, spec
        self.log_every: int | None = c.log_every  # metrics averaged over this many steps
        self.episodes = list(episodes)
        self.explore = [r[0] for r in rngs]
        self.replay = [r[1] for r in rngs]
        self.env_seeds = [r[2] for r in rngs]
        self.buffer = ReplayBuffer(
            c.buffer_size, spec.state_dim, spec.obs_dims, spec.act_dims, len(self.envs)
        )
        self.spaces = [self.envs[0].action_space(a) for a in spec.agents]
        self.alive = [True] * len(self.envs)  # a failed member's game goes on, at rest
        self.step = 0

    def drop(self, k: int) -> None:
        """Member k failed: its players stand still from now on (the others' games and
        draws are unchanged)."""
        self.alive[k] = False

    def start(self, saved: Sequence[dict[str, Any]] | None) -> None:
        if saved is not None:
            self.buffer.load_member_states([s["buffer"] for s in saved])
            for k, s in enumerate(saved):
                self.explore[k].bit_generator.state = s["rng"]["explore"]
                self.replay[k].bit_generator.state = s["rng"]["replay"]
        games = [
            start_game(env, saved[k] if saved is not None else None, self.env_seeds[k])
            for k, env in enumerate(self.envs)
        ]
        self.obs = [obs for obs, _ in games]
        self.step = games[0][1]
        self.state_vec = [env.state() for env in self.envs]

    def _actions(self) -> list[list[np.ndarray]]:
        """Each player's actions, a list over the members."""
        c, spec = self.c, self.spec
        members = range(len(self.envs))
        if self.step < c.warmup_steps:
            per_member = [
                [self.explore[k].uniform(s.low, s.high).astype(np.float32) for s in self.spaces]
                for k in members
            ]
            return [[per_member[k][i] for k in members] for i in range(2)]
        actions = []
        for i, agent in enumerate(spec.agents):
            mean = self.learner.act(i, np.stack([obs[agent] for obs in self.obs]))
            actions.append([mean[k] for k in members])
        for k in members:  # the noise of player 0, then player 1, as a single run draws it
            for i in range(2):
                a = actions[i][k]
                a = a + c.noise * spec.act_limits[i] * self.explore[k].standard_normal(a.shape)
                a = np.clip(a, self.spaces[i].low, self.spaces[i].high).astype(np.float32)
                actions[i][k] = a if self.alive[k] else np.zeros_like(a)
        return actions

    def collect(self) -> dict[str, torch.Tensor] | None:
        c, (a0, a1) = self.c, self.spec.agents
        actions = self._actions()
        rows: dict[str, list] = {key: [] for key in self.buffer.arrays}
        for k, env in enumerate(self.envs):
            next_obs, rewards, terms, truncs, _ = env.step({a0: actions[0][k], a1: actions[1][k]})
            next_state = env.state()
            reward, terminated, truncated = rewards[a0], terms[a0], truncs[a0]
            for key, value in (
                ("state", self.state_vec[k]),
                ("obs0", self.obs[k][a0]),
                ("obs1", self.obs[k][a1]),
                ("act0", actions[0][k]),
                ("act1", actions[1][k]),
                ("reward", reward),
                ("next_state", next_state),
                ("next_obs0", next_obs[a0]),
                ("next_obs1", next_obs[a1]),
                ("done", float(terminated)),
            ):
                rows[key].append(value)
            self.episodes[k].step(reward)
            self.obs[k], self.state_vec[k] = next_obs, next_state
            if terminated or truncated:
                self.episodes[k].end(self.step + 1)
                self.obs[k], _ = env.reset()
                self.state_vec[k] = env.state()
        self.buffer.add(**{key: np.asarray(values) for key, values in rows.items()})
        self.step += 1
        if self.step >= c.update_after and self.buffer.size >= c.batch_size:
            return self.buffer.sample(c.batch_size, self.replay, self.learner.device)
        return None

    def state(self, k: int) -> dict[str, Any]:
        """Member k's part of a resumable state."""
        return {
            "buffer": self.buffer.member_state(k),
            "rng": {
                "explore": self.explore[k].bit_generator.state,
                "replay": self.replay[k].bit_generator.state,
                "torch": torch.get_rng_state(),
            },
            "env": self.envs[k].snapshot(),
        }


# An episode piece of a member's rollout: (start, end, terminated, the observations after).
Segment = tuple[int, int, bool, dict[str, np.ndarray]]


class RolloutCollector:
    """PPO's collector, for K members: a rollout of `rollout_steps` env steps of each
    member's game a call (fewer at the end), with GAE advantages and returns per member
    and player. Member k samples with its own generator, as a single run would."""

    def __init__(
        self,
        configs: Sequence[PPOConfig],
        envs: Sequence[Any],
        learner: PPO,
        spec: GameSpec,
        episodes: Sequence[Episodes],
        rngs: Sequence[tuple[np.random.Generator, np.random.Generator, int]],
    ) -> None:
        c = configs[0]
        self.c, self.envs, self.learner, self.spec = c, list(envs), learner, spec
        self.log_every: int | None = None  # metrics of every update
        self.episodes, self.env_seeds = list(episodes), [r[2] for r in rngs]
        self.samplers = [torch.Generator().manual_seed(m.seed) for m in configs]
        self.spaces = [self.envs[0].action_space(a) for a in spec.agents]
        self.step = 0

    def drop(self, k: int) -> None:
        """Member k failed: nothing to stop (its rollouts no longer reach the store)."""

    def start(self, saved: Sequence[dict[str, Any]] | None) -> None:
        if saved is not None:
            for sampler, s in zip(self.samplers, saved, strict=True):
                sampler.set_state(s["rng"]["sampler"])
        games = [
            start_game(env, saved[k] if saved is not None else None, self.env_seeds[k])
            for k, env in enumerate(self.envs)
        ]
        self.obs = [obs for obs, _ in games]
        self.step = games[0][1]

    def collect(self) -> list[dict[str, torch.Tensor]]:
        """The next rollout of every member: one batch per player."""
        n = min(self.c.rollout_steps, self.c.steps - self.step)
        rows, segments = self._rollout(n)
        return [
            self._batch(i, agent, rows[i], segments, n) for i, agent in enumerate(self.spec.agents)
        ]

    def _rollout(self, n: int) -> tuple[list[dict[str, list]], list[list[Segment]]]:
        """n env steps of every member's game: per player the (obs, act, logp, value,
        reward) rows, each (n, K, ·), and each member's episode pieces."""
        spec, learner = self.spec, self.learner
        a0, a1 = spec.agents
        members = range(len(self.envs))
        rows: list[dict[str, list]] = [
            {k: [] for k in ("o", "a", "logp", "v", "r")} for _ in range(2)
        ]
        segments: list[list[Segment]] = [[] for _ in members]
        seg_start = [0 for _ in members]
        obs = self.obs
        for t in range(n):
            acts = []
            for i, agent in enumerate(spec.agents):
                o = np.stack([obs[k][agent] for k in members])
                a, logp, value = learner.sample(i, o, self.samplers)
                for key, x in (("o", o), ("a", a), ("logp", logp), ("v", value)):
                    rows[i][key].append(x)
                acts.append(np.clip(a, self.spaces[i].low, self.spaces[i].high).astype(np.float32))
            reward = np.zeros(len(self.envs))
            for k, env in enumerate(self.envs):
                obs[k], rewards, terms, truncs, _ = env.step({a0: acts[0][k], a1: acts[1][k]})
                reward[k] = rewards[a0]
                self.episodes[k].step(reward[k])
                ended = terms[a0] or truncs[a0]
                if ended or t == n - 1:
                    segments[k].append((seg_start[k], t + 1, bool(terms[a0]), obs[k]))
                    seg_start[k] = t + 1
                if ended:
                    self.episodes[k].end(self.step + 1)
                    obs[k], _ = env.reset()
            rows[0]["r"].append(reward)
            rows[1]["r"].append(-reward)
            self.step += 1
        self.obs = obs
        return rows, segments

    def _batch(
        self, i: int, agent: str, rows: dict[str, list], segments: list[list[Segment]], n: int
    ) -> dict[str, torch.Tensor]:
        """Player i's batch of a rollout, with each member's GAE advantages and returns
        (an episode piece cut by the rollout's end bootstraps from the value after it)."""
        c = self.c
        o, a, logp, v, rew = (np.array(rows[key], dtype=np.float64).swapaxes(0, 1)
                              for key in ("o", "a", "logp", "v", "r"))  # fmt: skip
        adv, ret = np.zeros((len(self.envs), n)), np.zeros((len(self.envs), n))
        for k, pieces in enumerate(segments):
            for s, e, terminated, after in pieces:
                bootstrap = 0.0 if terminated else self._value(i, k, after[agent])
                dones = np.zeros(e - s)
                dones[-1] = float(terminated)
                adv[k, s:e], ret[k, s:e] = gae(
                    rew[k, s:e], v[k, s:e], bootstrap, dones, c.gamma, c.lam_gae
                )
        values = {"obs": o, "act": a, "logp": logp, "adv": adv, "ret": ret}
        return {
            key: torch.as_tensor(val, dtype=torch.float32, device=self.learner.device)
            for key, val in values.items()
        }

    def _value(self, player: int, k: int, obs: np.ndarray) -> float:
        """Member k's value of `obs` (each member's own network, one row at a time)."""
        rows = np.repeat(obs[None], len(self.envs), axis=0)
        return float(self.learner.values(player, rows)[k])

    def state(self, k: int) -> dict[str, Any]:
        """Member k's part of a resumable state."""
        return {
            "rng": {"sampler": self.samplers[k].get_state(), "torch": torch.get_rng_state()},
            "env": self.envs[k].snapshot(),
        }


if TYPE_CHECKING:  # mypy: the shipped collectors keep the protocol the loop relies on
    _COLLECTORS: tuple[CollectorClass, ...] = (ReplayCollector, RolloutCollector)
