"""DORA's context encoder: a GRU over the window, trained with the distortion loss (Eq. 4) and the debias loss (Eq. 5).

Architecture (paper appendix "Configurations"): a linear layer of 128 units (ReLU; the paper names no
activation), a GRU of 64 units started from zero for each window, a linear output layer and a tanh. The GRU's
output after token ``t`` gives the representation of the prefix ``tau_{1:t}``; the window's ``z`` is the last one.

The distribution ``p_phi(z | tau)`` is a Gaussian ``N(mu_phi(tau), latent_std^2 I)`` with a fixed standard
deviation: ``forward`` returns its mean, the policy sees the mean, and the KL of the debias loss is the exact KL
between two such Gaussians, ``||mu_1 - mu_2||^2 / (2 latent_std^2)`` (SPEC 4: the deterministic encoder as a
Gaussian of fixed width).

Where this implementation chooses what the paper leaves open (each value recorded in ``zoo_configs/dora.yml``):

- Distortion loss: ``alpha`` (kernel width) and ``ema_lambda`` (moving-average rate of the task means) are not
  given by the paper. The loss is averaged over the batch (the paper writes a sum, which only rescales the
  learning rate). The task means are updated from the batch (detached) before the loss, as Algorithm 1 orders it.
- Debias loss: summed over the prefix pairs ``t = 2..H`` as in Eq. 5 and averaged over the batch; a pair whose
  shorter prefix holds only zero padding (a window starting at an episode's first state) is left out, since an
  all-padding prefix carries no behaviour-policy information to remove. By default both sides of the KL receive
  gradients (``detach_prefix=False``), as Eq. 5 is written.

The authors' code departs from the paper (SPEC 8); each departure is an option, off by default:

- ``authors_distortion=True``: the distortion loss over per-task *batch means* instead of per window, with the
  Euclidean (not squared) distance and kernel radius ``authors_radius`` (200), the moving average with
  ``tau = 0.995`` (``ema_lambda = 0.005``).
- ``authors_debias=True``: the debias term as run by the authors: the mean squared norm of ``z`` at window
  positions ``2..H-1`` (a KL to a fixed zero-mean prior), ignored once below ``0.004``.
"""

from __future__ import annotations

import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from sb3_dora.encoders.base import ContextEncoder

#: The authors' code ignores its debias term below this value.
AUTHORS_DEBIAS_FLOOR = 0.004


class DoraEncoder(ContextEncoder):
    """DORA's debiased context encoder.

    :param observation_space: the env's observation space
    :param action_space: the env's action space
    :param history_len: ``H`` (paper: 8)
    :param latent_dim: size of ``z`` (paper: 2)
    :param beta: weight of the debias loss (paper Table 4: 0.2 or 1.0 by env)
    :param alpha: width of the kernel ``S(x, y) = exp(-||x - y||^2 / alpha)`` of the distortion loss
    :param ema_lambda: rate ``lambda`` of the task means ``zbar_j <- lambda z_j + (1 - lambda) zbar_j``
    :param latent_std: the fixed standard deviation of ``p_phi(z | tau)``, which scales the KL
    :param token_hidden: units of the token layer (paper: 128)
    :param gru_hidden: units of the GRU (paper: 64)
    :param detach_prefix: stop the debias gradient through the shorter prefix ``p_phi(. | tau_{1:t-1})``
    :param authors_distortion: use the authors' code's distortion loss (see the module docstring)
    :param authors_debias: use the authors' code's debias term (see the module docstring)
    :param authors_radius: kernel radius of the authors' distortion loss
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        history_len: int = 8,
        latent_dim: int = 2,
        beta: float = 1.0,
        alpha: float = 0.1,
        ema_lambda: float = 0.1,
        latent_std: float = 0.5,
        token_hidden: int = 128,
        gru_hidden: int = 64,
        detach_prefix: bool = False,
        authors_distortion: bool = False,
        authors_debias: bool = False,
        authors_radius: float = 200.0,
    ) -> None:
        super().__init__(observation_space, action_space, history_len, latent_dim)
        for name, value in (("alpha", alpha), ("latent_std", latent_std), ("authors_radius", authors_radius)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value!r}.")
        if not 0 < ema_lambda <= 1:
            raise ValueError(f"ema_lambda must lie in (0, 1], got {ema_lambda!r}.")
        if beta < 0:
            raise ValueError(f"beta must be non-negative, got {beta!r}.")
        self.beta = float(beta)
        self.alpha = float(alpha)
        self.ema_lambda = float(ema_lambda)
        self.latent_std = float(latent_std)
        self.detach_prefix = bool(detach_prefix)
        self.authors_distortion = bool(authors_distortion)
        self.authors_debias = bool(authors_debias)
        self.authors_radius = float(authors_radius)
        self.token_layer = nn.Sequential(nn.Linear(self.token_dim, token_hidden), nn.ReLU())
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
        """Means of ``p_phi(. | tau_{1:t})`` for every prefix of the windows.

        :param windows: shape ``(batch, H, token_dim)``
        :return: shape ``(batch, H, latent_dim)``; entry ``t`` encodes the first ``t + 1`` tokens
        """
        hidden, _ = self.gru(self.token_layer(windows))
        return th.tanh(self.head(hidden))

    def forward(self, windows: th.Tensor) -> th.Tensor:
        self.check_windows(windows)
        return self.prefix_means(windows)[:, -1]

    def _update_task_means(self, z: th.Tensor, task_ids: th.Tensor) -> None:
        with th.no_grad():
            sums = th.zeros_like(self.task_means).index_add_(0, task_ids, z.detach())
            counts = th.bincount(task_ids, minlength=self.n_tasks).to(z.dtype)
            present = counts > 0
            batch_means = sums[present] / counts[present, None]
            rate = th.where(self.task_seen[present], self.ema_lambda, 1.0)[:, None]  # first sight: take the mean
            self.task_means[present] = rate * batch_means + (1 - rate) * self.task_means[present]
            self.task_seen |= present

    def distortion_loss(self, z: th.Tensor, task_ids: th.Tensor) -> th.Tensor:
        """Eq. 4: ``-log S(z_i, zbar_i) / sum_j S(z_i, zbar_j)``, averaged over the windows.

        :param z: representations of the windows, ``(batch, latent_dim)``
        :param task_ids: their tasks, ``(batch,)``
        :return: the scalar loss (the task means are updated first, from this batch)
        """
        self._update_task_means(z, task_ids)
        unseen = ~self.task_seen
        if self.authors_distortion:
            # Per-task batch means against the task means, Euclidean distance, radius authors_radius.
            present = th.unique(task_ids)
            sums = th.zeros(self.n_tasks, self.latent_dim, device=z.device, dtype=z.dtype).index_add(0, task_ids, z)
            counts = th.bincount(task_ids, minlength=self.n_tasks).to(z.dtype)
            means = sums[present] / counts[present, None]
            logits = -th.cdist(means, self.task_means) / self.authors_radius
            return F.cross_entropy(logits.masked_fill(unseen, -th.inf), present)
        logits = -th.cdist(z, self.task_means).square() / self.alpha
        return F.cross_entropy(logits.masked_fill(unseen, -th.inf), task_ids)

    def debias_loss(self, windows: th.Tensor, prefixes: th.Tensor) -> th.Tensor:
        """Eq. 5: ``sum_{t=2..H} KL[p(. | tau_{1:t}) || p(. | tau_{1:t-1})]``, averaged over the windows.

        :param windows: the windows, ``(batch, H, token_dim)``, to find the zero padding
        :param prefixes: :meth:`prefix_means` of the windows
        :return: the scalar loss
        """
        if self.authors_debias:
            loss = prefixes[:, 1:-1].square().sum(-1).mean()
            return loss * (loss.detach() >= AUTHORS_DEBIAS_FLOOR)
        longer, shorter = prefixes[:, 1:], prefixes[:, :-1]
        if self.detach_prefix:
            shorter = shorter.detach()
        kl = (longer - shorter).square().sum(-1) / (2 * self.latent_std**2)
        shorter_is_real = windows[:, :-1].abs().amax(-1) > 0  # left padding: once real, the rest is real
        return (kl * shorter_is_real).sum(-1).mean()

    def representation_loss(self, windows: th.Tensor, task_ids: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """``L = L_dist + beta * L_debias`` on one batch.

        :param windows: shape ``(batch, H, token_dim)``
        :param task_ids: shape ``(batch,)``
        :return: the loss and the detached ``{"distortion_loss", "debias_loss"}``
        """
        if self.n_tasks == 0:
            raise RuntimeError("Call setup_tasks(n_tasks) before computing the representation loss.")
        self.check_windows(windows)
        prefixes = self.prefix_means(windows)
        distortion = self.distortion_loss(prefixes[:, -1], task_ids)
        debias = self.debias_loss(windows, prefixes)
        loss = distortion + self.beta * debias
        return loss, {"distortion_loss": distortion.detach(), "debias_loss": debias.detach()}
