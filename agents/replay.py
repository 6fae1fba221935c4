"""A preallocated replay buffer of joint transitions (numpy on the host)."""

from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    """Ring buffer of (s, o1, o2, a1, a2, r, s', o1', o2', d); r is player 1's reward.

    `done` is 1 only for a terminal transition: a time-limit truncation bootstraps.
    """

    def __init__(
        self, capacity: int, state_dim: int, obs_dims: tuple[int, int], act_dims: tuple[int, int]
    ) -> None:
        if capacity < 1:
            raise ValueError(f"buffer_size must be ≥ 1, got {capacity}")
        self.capacity = capacity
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
            k: np.zeros((capacity, n) if n else (capacity,), np.float32) for k, n in shapes.items()
        }
        self.size = 0
        self.pos = 0

    def add(self, **transition: np.ndarray | float) -> None:
        i = self.pos
        for key, array in self.arrays.items():
            array[i] = transition[key]
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(
        self, batch_size: int, rng: np.random.Generator, device: torch.device
    ) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self.size, batch_size)
        return {k: torch.from_numpy(a[idx]).to(device) for k, a in self.arrays.items()}

    # Checkpointing: the filled part, as tensors (loadable with weights_only=True).
    def state_dict(self) -> dict:
        return {
            "size": self.size,
            "pos": self.pos,
            "arrays": {k: torch.from_numpy(a[: self.size].copy()) for k, a in self.arrays.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        self.size, self.pos = int(state["size"]), int(state["pos"])
        for key, tensor in state["arrays"].items():
            self.arrays[key][: self.size] = tensor.numpy()
