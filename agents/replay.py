"""Preallocated replay buffers of joint transitions, one per member (numpy on the host)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


class ReplayBuffer:
    """K ring buffers of (s, o1, o2, a1, a2, r, s', o1', o2', d) as one array per field,
    (K, capacity, ·); r is player 1's reward. The members add one transition each per
    step, so they fill alike; each samples with its own generator.

    `done` is 1 only for a terminal transition: a time-limit truncation bootstraps.
    """

    def __init__(
        self,
        capacity: int,
        state_dim: int,
        obs_dims: tuple[int, int],
        act_dims: tuple[int, int],
        members: int = 1,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"buffer_size must be ≥ 1, got {capacity}")
        self.capacity, self.members = capacity, members
        shapes = {
            "state": state_dim,
            "obs0": obs_dims[0],
            "obs1": obs_dims[1],
            "act0": act_dims[0],
            "act1": act_dims[1],
            "reward": 0,
            "next_state": state_dim,
            "next_obs0": obs_dims[0],
            "next_obs1": obs_dims[1],
            "done": 0,
        }
        self.arrays = {
            k: np.zeros((members, capacity, n) if n else (members, capacity), np.float32)
            for k, n in shapes.items()
        }
        self.size = 0
        self.pos = 0
        self._rows = np.arange(members)[:, None]

    def add(self, **transition: np.ndarray) -> None:
        """One transition per member: each field (K, ·)."""
        i = self.pos
        for key, array in self.arrays.items():
            array[:, i] = transition[key]
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(
        self, batch_size: int, rngs: Sequence[np.random.Generator], device: torch.device
    ) -> dict[str, torch.Tensor]:
        """A batch per member, drawn with that member's generator: (K, B, ·) tensors."""
        idx = np.stack([rng.integers(0, self.size, batch_size) for rng in rngs])
        return {k: torch.from_numpy(a[self._rows, idx]).to(device) for k, a in self.arrays.items()}

    # Checkpointing: a member's filled part, as a single buffer's tensors (loadable with
    # weights_only=True).
    def member_state(self, k: int) -> dict:
        return {
            "size": self.size,
            "pos": self.pos,
            "arrays": {
                key: torch.from_numpy(a[k, : self.size].copy()) for key, a in self.arrays.items()
            },
        }

    def load_member_states(self, states: Sequence[dict]) -> None:
        sizes = {(int(s["size"]), int(s["pos"])) for s in states}
        if len(sizes) != 1:
            raise ValueError("the members of a population resume with equally filled buffers")
        self.size, self.pos = sizes.pop()
        for k, state in enumerate(states):
            for key, tensor in state["arrays"].items():
                self.arrays[key][k, : self.size] = tensor.numpy()
