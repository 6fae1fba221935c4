"""A trained actor as a `Policy` (`policies.Policy`): what tournaments and the Python
API play."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from stackarena.agents.checkpoint import load_checkpoint
from stackarena.agents.networks import Actor


class ActorPolicy:
    """A trained deterministic actor (no exploration noise): its observation and action
    widths, and, where the store said (`stackarena.load_policy`), the game and game
    options it was trained on and the player it was."""

    def __init__(self, actor: Actor, name: str, device: str = "cpu") -> None:
        self.actor = actor.to(device).eval().requires_grad_(False)
        self.name = name
        self.device = torch.device(device)
        self.obs_dim = int(getattr(actor.net[0], "in_features"))  # noqa: B009 (a Linear)
        self.act_dim = int(getattr(actor.net[-1], "out_features"))  # noqa: B009
        self.env_id: str | None = None
        self.env_options: dict[str, object] = {}
        self.player: int | None = None

    @torch.inference_mode()
    def act(self, obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        return self.actor(x).cpu().numpy()

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        player: int,
        sha256: str | None = None,
        device: str = "cpu",
        data: bytes | None = None,
    ) -> ActorPolicy:
        payload = load_checkpoint(path, sha256, data)
        players = len(payload["actor_arch"])
        if player not in range(players):
            raise ValueError(
                f"player must be 0 … {players - 1} in {Path(path).name}, got {player!r}"
            )
        arch = payload["actor_arch"][player]
        actor = Actor(
            arch["obs_dim"],
            arch["act_dim"],
            tuple(arch["hidden"]),
            arch["act_limit"],
            arch["activation"],
        )
        actor.load_state_dict(payload["learner"]["actors"][player])
        return cls(actor, name=f"{Path(path).name}:player_{player}", device=device)
