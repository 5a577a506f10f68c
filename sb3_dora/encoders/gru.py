"""The recurrent window encoder shared by DORA and offline ESCP, and their moving-average task representations.

Architecture (DORA paper appendix "Configurations"; ESCP ``parameter/Parameter.py``, RNN mode): a linear layer of
128 units on each token ``concat(s_j, a_{j-1})`` with an activation (ReLU by default; ESCP's and the DORA
authors' code use LeakyReLU: ``token_activation="leaky_relu"``), a GRU of 64 units started from zero for each
window, a linear output layer and a tanh. The GRU's output after token ``t`` is the representation of the
prefix ``tau_{1:t}``; the window's ``z`` is the last one.
"""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from torch import nn

from sb3_dora.encoders.base import ContextEncoder

#: Activations of the token layer, by name (the name is what configs and saved models hold).
TOKEN_ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "leaky_relu": nn.LeakyReLU}


class GruWindowEncoder(ContextEncoder):
    """A GRU over the window's tokens, with per-task moving-average representations for the losses that use them.

    Subclasses implement :meth:`representation_loss`.

    :param observation_space: the env's observation space
    :param action_space: the env's action space
    :param history_len: ``H``
    :param latent_dim: size of ``z``
    :param token_hidden: units of the token layer (paper: 128)
    :param gru_hidden: units of the GRU (paper: 64)
    :param token_activation: ``"relu"`` (default) or ``"leaky_relu"`` (ESCP's and the DORA authors' code)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        history_len: int = 8,
        latent_dim: int = 2,
        token_hidden: int = 128,
        gru_hidden: int = 64,
        token_activation: str = "relu",
    ) -> None:
        super().__init__(observation_space, action_space, history_len, latent_dim)
        if token_activation not in TOKEN_ACTIVATIONS:
            raise ValueError(
                f"Unknown token_activation {token_activation!r}: use one of {', '.join(TOKEN_ACTIVATIONS)}."
            )
        self.token_activation = token_activation
        self.token_layer = nn.Sequential(nn.Linear(self.token_dim, token_hidden), TOKEN_ACTIVATIONS[token_activation]())
        self.gru = nn.GRU(token_hidden, gru_hidden, batch_first=True)
        self.head = nn.Linear(gru_hidden, latent_dim)
        # Training-only state: not saved with the model (a loaded encoder is used frozen).
        self.register_buffer("task_means", th.zeros(0, latent_dim), persistent=False)
        self.register_buffer("task_seen", th.zeros(0, dtype=th.bool), persistent=False)

    def setup_tasks(self, n_tasks: int) -> None:
        super().setup_tasks(n_tasks)
        device = self.head.weight.device
        self.task_means = th.zeros(n_tasks, self.latent_dim, device=device)
        self.task_seen = th.zeros(n_tasks, dtype=th.bool, device=device)

    def prefix_means(self, windows: th.Tensor) -> th.Tensor:
        """Representations of every prefix of the windows.

        :param windows: shape ``(batch, H, token_dim)``
        :return: shape ``(batch, H, latent_dim)``; entry ``t`` encodes the first ``t + 1`` tokens
        """
        hidden, _ = self.gru(self.token_layer(windows))
        return th.tanh(self.head(hidden).float())  # float32 z whatever the precision of the matmuls

    def forward(self, windows: th.Tensor) -> th.Tensor:
        self.check_windows(windows)
        return self.prefix_means(windows)[:, -1]

    def batch_means(self, z: th.Tensor, task_ids: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Every task's mean ``z`` in the batch (zero where absent), with no operation whose output size depends on
        the data (``nonzero``, ``bincount``): on a GPU it never waits for the device.

        :param z: ``(batch, latent_dim)``
        :param task_ids: ``(batch,)``
        :return: the means ``(n_tasks, latent_dim)`` and whether each task is in the batch ``(n_tasks,)``
        """
        sums = th.zeros(self.n_tasks, z.shape[-1], device=z.device, dtype=z.dtype).index_add(0, task_ids, z)
        counts = th.zeros(self.n_tasks, device=z.device, dtype=z.dtype).index_add_(
            0, task_ids, th.ones_like(task_ids, dtype=z.dtype)
        )
        return sums / counts.clamp(min=1)[:, None], counts > 0

    def task_queries(self, z: th.Tensor, task_ids: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Every task's mean ``z`` in the batch (with gradient) where it is present, else its stored mean (detached).

        Computed for all ``n_tasks`` tasks in their order (:meth:`batch_means`): the losses that work on the seen
        tasks alone mask the others (``task_seen``).

        :param z: ``(batch, latent_dim)``
        :param task_ids: ``(batch,)``
        :return: the queries ``(n_tasks, latent_dim)`` and whether each task is in the batch ``(n_tasks,)``
        """
        batch_means, present = self.batch_means(z, task_ids)
        return th.where(present[:, None], batch_means, self.task_means.detach().to(z.dtype)), present

    def update_task_means(self, z: th.Tensor, task_ids: th.Tensor, rate: float) -> None:
        """``zbar_j <- rate * mean_batch(z_j) + (1 - rate) * zbar_j`` for the tasks in the batch (detached); a task
        seen for the first time takes its batch mean; absent tasks keep theirs.

        Computed for every task (:meth:`batch_means`) and kept where the task is in the batch, in place.

        :param z: ``(batch, latent_dim)``
        :param task_ids: ``(batch,)``
        :param rate: the moving average's rate (DORA's ``lambda``; ``1 - tau`` in ESCP's notation)
        """
        with th.no_grad():
            means, present = self.batch_means(z.detach().to(self.task_means.dtype), task_ids)
            rates = th.where(self.task_seen, rate, 1.0)[:, None]
            updated = rates * means + (1 - rates) * self.task_means
            self.task_means.copy_(th.where(present[:, None], updated, self.task_means))
            self.task_seen |= present
