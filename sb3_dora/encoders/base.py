"""The pluggable context encoder ("debiased feature extractor"): windows of transitions -> task representation z."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn


class ContextEncoder(nn.Module, ABC):
    """Map a batch of H-windows to task representations ``z`` and own the loss that trains the mapping.

    A window ending at ``s_t`` is a tensor of shape ``(batch, history_len, obs_dim + act_dim)`` whose tokens are
    ``concat(s_j, a_{j-1})`` for ``j = t-H+1 .. t`` (zero tokens before an episode's start, a zero action before
    its first state): see :class:`sb3_dora.data.MultiTaskDataset`. ``z`` is what the contextual policy sees.

    A subclass implements :meth:`forward` and :meth:`representation_loss`; DORA calls :meth:`setup_tasks` once
    before training, then minimises ``representation_loss`` with Adam, then freezes the encoder.

    :param observation_space: the env's observation space (a Box)
    :param action_space: the env's action space (a Box)
    :param history_len: ``H``, tokens per window
    :param latent_dim: size of ``z``
    """

    def __init__(
        self, observation_space: spaces.Box, action_space: spaces.Box, history_len: int = 8, latent_dim: int = 2
    ) -> None:
        super().__init__()
        self.observation_space = observation_space
        self.action_space = action_space
        self.obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = int(np.prod(action_space.shape))
        self.token_dim = self.obs_dim + self.act_dim
        self.history_len = int(history_len)
        self.latent_dim = int(latent_dim)
        self.n_tasks = 0

    def setup_tasks(self, n_tasks: int) -> None:
        """Prepare per-task training state (called once before the encoder is trained).

        :param n_tasks: the number of training tasks; task ids passed to the loss lie in ``[0, n_tasks)``
        """
        self.n_tasks = int(n_tasks)

    def check_windows(self, windows: th.Tensor) -> None:
        """:raises ValueError: if ``windows`` is not of shape ``(batch, history_len, token_dim)``."""
        if windows.dim() != 3 or tuple(windows.shape[1:]) != (self.history_len, self.token_dim):
            raise ValueError(
                f"Windows must have shape (batch, {self.history_len}, {self.token_dim}) = (batch, history_len, "
                f"obs_dim + act_dim), got {tuple(windows.shape)}."
            )

    @abstractmethod
    def forward(self, windows: th.Tensor) -> th.Tensor:
        """Encode windows.

        :param windows: shape ``(batch, history_len, obs_dim + act_dim)``
        :return: ``z`` of shape ``(batch, latent_dim)``
        """

    @abstractmethod
    def representation_loss(self, windows: th.Tensor, task_ids: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """The loss that trains the encoder on one batch.

        :param windows: shape ``(batch, history_len, obs_dim + act_dim)``
        :param task_ids: the task of each window, integers in ``[0, n_tasks)``, shape ``(batch,)``
        :return: the scalar loss to minimise and named detached scalars to log (``{"distortion_loss": ...}``)
        """
