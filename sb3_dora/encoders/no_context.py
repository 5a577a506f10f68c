"""The reference rows' encoder: no context at all, ``z`` is empty (``latent_dim = 0``).

With it, DORA's second stage is plain CQL on ``s``: the ``cql`` row of the method registry, the lower bound a
context must beat. The ``oracle`` row uses it too, on observations that carry the true task parameter ``u``
(``DORA(observe_task=True)``, ``gymnasium.make(..., observe_task=True)``): CQL on ``[s, u]``, the upper bound a
perfect encoder would reach.
"""

from __future__ import annotations

import torch as th
from gymnasium import spaces

from sb3_dora.encoders.base import ContextEncoder


class NoContextEncoder(ContextEncoder):
    """An encoder that returns an empty ``z`` and is never trained.

    :param observation_space: the env's observation space
    :param action_space: the env's action space
    :param history_len: ``H`` (the policy still keeps the window; nothing reads it)
    :param latent_dim: must be 0
    """

    trainable = False

    def __init__(
        self, observation_space: spaces.Box, action_space: spaces.Box, history_len: int = 8, latent_dim: int = 0
    ) -> None:
        if latent_dim != 0:
            raise ValueError(f"NoContextEncoder gives an empty z: set latent_dim=0 (got {latent_dim}).")
        super().__init__(observation_space, action_space, history_len, latent_dim)

    def forward(self, windows: th.Tensor) -> th.Tensor:
        self.check_windows(windows)
        return windows.new_zeros(len(windows), 0)

    def representation_loss(self, windows: th.Tensor, task_ids: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        raise RuntimeError("NoContextEncoder has nothing to train: its encoder stage runs no step.")
