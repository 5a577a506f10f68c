"""DORA's context encoder: a GRU over the window, trained with the distortion loss (Eq. 4) and the debias loss (Eq. 5).

The network is :class:`~sb3_dora.encoders.gru.GruWindowEncoder` (paper appendix "Configurations": a linear layer
of 128 units, ReLU by default as the paper names no activation, a GRU of 64 units, a linear output and a tanh).

The distribution ``p_phi(z | tau)`` is a Gaussian ``N(mu_phi(tau), latent_std^2 I)`` with a fixed standard
deviation: ``forward`` returns its mean, the policy sees the mean, and the KL of the debias loss is the exact KL
between two such Gaussians, ``||mu_1 - mu_2||^2 / (2 latent_std^2)`` (the deterministic encoder as a
Gaussian of fixed width).

Where this implementation chooses what the paper leaves open (each value recorded in ``zoo_configs/dora.yml``):

- Distortion loss: ``alpha`` (kernel width) and ``ema_lambda`` (moving-average rate of the task means) are not
  given by the paper. The loss is averaged over the batch (the paper writes a sum, which only rescales the
  learning rate). The task means are updated from the batch (detached) before the loss, as Algorithm 1 orders it.
- Debias loss: summed over the prefix pairs ``t = 2..H`` as in Eq. 5 and averaged over the batch; a pair whose
  shorter prefix holds only zero padding (a window starting at an episode's first state) is left out, since an
  all-padding prefix carries no behaviour-policy information to remove. By default both sides of the KL receive
  gradients (``detach_prefix=False``), as Eq. 5 is written.

The authors' code (``loss/encoder_loss.py``, ``trainer/encoder_trainer.py``) departs from the paper;
each departure is an option, off by default:

- ``authors_distortion=True``: their "gauss InfoNCE" over task means. The moving average uses their rate
  (``tau = 0.995``, i.e. ``ema_lambda = 0.005``, whatever ``ema_lambda`` says) and is updated first. The queries
  are the batch's per-task means (with gradient) followed by the stored means of seen tasks absent from the
  batch; the keys are the stored means of the same tasks (detached). Each key ``i`` is scored against every
  query ``j`` by ``-d_ij / authors_radius`` with ``d_ij = sqrt(||q_j - k_i||^2 + 1e-6)``, and the logits of row
  ``i`` are ``[d_ii, d_i1, ..., d_in]``: the positive appears twice (first and at its own column). The loss is
  the cross-entropy with target 0, averaged over the rows (absent tasks' rows included).
- ``authors_debias=True``: their debias term, a KL to a fixed zero-mean prior: the mean over the batch, the
  window positions ``2..H-1`` (0-based: from the third prefix to the last, the ``z`` the policy sees) and the
  latent dimensions of ``z^2``, ignored (no gradient) when below ``0.004``.
- ``token_activation="leaky_relu"``: their LeakyReLU after the token layer. Their encoder gradient-norm clipping
  at 1.0 is ``DORA(encoder_max_grad_norm=1.0)``, their growing buffer ``DORA(authors_growing_buffer=True)``.
"""

from __future__ import annotations

import torch as th
import torch.nn.functional as F
from gymnasium import spaces

from sb3_dora.encoders.gru import GruWindowEncoder

#: The authors' code ignores its debias term below this value.
AUTHORS_DEBIAS_FLOOR = 0.004
#: The authors' moving-average rate of the task means (their ``tau = 0.995``).
AUTHORS_EMA_LAMBDA = 0.005


class DoraEncoder(GruWindowEncoder):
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
    :param token_activation: ``"relu"`` (default) or ``"leaky_relu"`` (the authors' code)
    :param detach_prefix: stop the debias gradient through the shorter prefix ``p_phi(. | tau_{1:t-1})``
    :param authors_distortion: use the authors' code's distortion loss (see the module docstring)
    :param authors_debias: use the authors' code's debias term (see the module docstring)
    :param authors_radius: kernel radius of the authors' distortion loss
    :param distortion_weight: weight of the distortion loss, 1 in DORA; 0 is the paper's "without distortion loss"
        ablation (appendix "Ablation Studies on the Losses"), where the loss is still computed and logged and the
        task means still follow the batches, but no gradient comes from it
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
        token_activation: str = "relu",
        detach_prefix: bool = False,
        authors_distortion: bool = False,
        authors_debias: bool = False,
        authors_radius: float = 200.0,
        distortion_weight: float = 1.0,
    ) -> None:
        super().__init__(
            observation_space, action_space, history_len, latent_dim, token_hidden, gru_hidden, token_activation
        )
        for name, value in (("alpha", alpha), ("latent_std", latent_std), ("authors_radius", authors_radius)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value!r}.")
        if not 0 < ema_lambda <= 1:
            raise ValueError(f"ema_lambda must lie in (0, 1], got {ema_lambda!r}.")
        for name, value in (("beta", beta), ("distortion_weight", distortion_weight)):
            if not value >= 0:
                raise ValueError(f"{name} must be non-negative, got {value!r}.")
        self.beta = float(beta)
        self.distortion_weight = float(distortion_weight)
        self.alpha = float(alpha)
        self.ema_lambda = float(ema_lambda)
        self.latent_std = float(latent_std)
        self.detach_prefix = bool(detach_prefix)
        self.authors_distortion = bool(authors_distortion)
        self.authors_debias = bool(authors_debias)
        self.authors_radius = float(authors_radius)

    def distortion_loss(self, z: th.Tensor, task_ids: th.Tensor) -> th.Tensor:
        """Eq. 4: ``-log S(z_i, zbar_i) / sum_j S(z_i, zbar_j)``, averaged over the windows.

        :param z: representations of the windows, ``(batch, latent_dim)``
        :param task_ids: their tasks, ``(batch,)``
        :return: the scalar loss (the task means are updated first, from this batch)
        """
        if self.authors_distortion:
            return self._authors_distortion_loss(z, task_ids)
        self.update_task_means(z, task_ids, self.ema_lambda)
        logits = -th.cdist(z, self.task_means).square() / self.alpha
        return F.cross_entropy(logits.masked_fill(~self.task_seen, -th.inf), task_ids)

    def _authors_distortion_loss(self, z: th.Tensor, task_ids: th.Tensor) -> th.Tensor:
        """The authors' InfoNCE over task means (module docstring)."""
        self.update_task_means(z, task_ids, AUTHORS_EMA_LAMBDA)
        # All tasks in their order, the unseen ones masked out (no data-dependent sizes): the order of the rows and
        # of the columns after the first changes no row's cross-entropy and not their mean.
        queries, present = self.task_queries(z, task_ids)
        keys, seen = self.task_means, self.task_seen | present
        distance = ((queries.unsqueeze(0) - keys.unsqueeze(1)).square().sum(-1) + 1e-6).sqrt()  # [key i, query j]
        scores = -th.cat([distance.diagonal().unsqueeze(1), distance], dim=1) / self.authors_radius
        unseen_query = th.cat([seen.new_zeros(1), ~seen])  # column 0 is each row's positive
        scores = scores.masked_fill(unseen_query.unsqueeze(0), -th.inf)  # unseen queries: no column
        target = th.zeros(self.n_tasks, dtype=th.long, device=z.device)
        rows = F.cross_entropy(scores, target, reduction="none")
        return th.where(seen, rows, 0.0).sum() / seen.sum()  # unseen keys: no row

    def debias_loss(self, windows: th.Tensor, prefixes: th.Tensor) -> th.Tensor:
        """Eq. 5: ``sum_{t=2..H} KL[p(. | tau_{1:t}) || p(. | tau_{1:t-1})]``, averaged over the windows.

        :param windows: the windows, ``(batch, H, token_dim)``, to find the zero padding
        :param prefixes: :meth:`prefix_means` of the windows
        :return: the scalar loss
        """
        if self.authors_debias:
            loss = prefixes[:, 2:].square().mean()
            return th.where(loss.detach() >= AUTHORS_DEBIAS_FLOOR, loss, loss.detach())
        longer, shorter = prefixes[:, 1:], prefixes[:, :-1]
        if self.detach_prefix:
            shorter = shorter.detach()
        kl = (longer - shorter).square().sum(-1) / (2 * self.latent_std**2)
        shorter_is_real = windows[:, :-1].abs().amax(-1) > 0  # left padding: once real, the rest is real
        return (kl * shorter_is_real).sum(-1).mean()

    def representation_loss(self, windows: th.Tensor, task_ids: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """``L = L_dist + beta * L_debias`` on one batch (``L_dist`` times ``distortion_weight``).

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
        loss = self.distortion_weight * distortion + self.beta * debias
        return loss, {"distortion_loss": distortion.detach(), "debias_loss": debias.detach()}
