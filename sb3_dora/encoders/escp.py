"""Offline ESCP's context encoder: DORA's GRU trained with ESCP's RMDM loss (consistency + determinant diversity).

Reference: FanmingL/ESCP ``algorithms/RMDM.py`` (``RMDMLoss.rmdm_loss_timing``, the fixed-length path) and
``parameter/Parameter.py``. Offline ESCP (DORA paper, Sec. 5.1) trains the same encoder on windows sampled from
the offline data instead of online rollouts. With tasks ``i`` present in a batch ``B`` of windows:

- batch task means ``m_i`` (with gradient); moving averages ``zbar_i <- tau zbar_i + (1 - tau) m_i`` (detached;
  a task seen for the first time takes ``m_i``; absent tasks keep theirs);
- consistency ``L_con = sqrt((1 / (|B| d)) sum_i sum_{w in B_i} ||z_w - zbar_i||^2)``, a standard deviation
  around the moving averages after this step's update, detached when below ``1e-3``;
- diversity ``L_div = -log det(K + jitter I)`` over the rows ``m_i`` of the present tasks and ``zbar_k`` of the
  seen absent ones (no gradient), with ``K_ij = exp(-r ||y_i - y_j||^2)`` (``kernel="rbf"``) or
  ``(1/d) sum_k exp(-r (y_ik - y_jk)^2)`` (``"rbf_element_wise"``), computed in float64;
- ``L = w_con L_con + w_div L_div``, or ``w_con L_con`` alone while ``L_con >= consistency_threshold`` (the
  diversity term stays off until the clusters are tight).

Choices: the reference's weights are exponentials of log-weights whose optimizer is never stepped, so they are
constants here (``Parameter.py``'s 50 and 0.025). The kernel and radius default to the DORA authors' config for
ESCP (``rbf_element_wise``, 80); the ESCP repository's runs also use ``rbf`` with 80, or ``rbf_element_wise``
with 3000. ESCP uses ``H = 16`` windows; the DORA paper gives every method ``H = 8``. On the policy side ESCP's
policy sees ``z`` detached with N(0, 0.01^2) noise; here the encoder is frozen before the contextual CQL that all
methods share (DORA paper, Sec. 5.2: "all baselines share the same contextual policies"), so that noise is not
applied. ESCP's windows carry no reward, like ours.
"""

from __future__ import annotations

import torch as th
from gymnasium import spaces

from sb3_dora.encoders.gru import GruWindowEncoder

#: Kernels of the diversity term.
KERNELS = ("rbf", "rbf_element_wise")


class EscpEncoder(GruWindowEncoder):
    """Offline ESCP's encoder: RMDM loss on DORA's GRU window encoder.

    :param observation_space: the env's observation space
    :param action_space: the env's action space
    :param history_len: ``H`` (the DORA paper's 8 for every method)
    :param latent_dim: size of ``z`` (ESCP: 2)
    :param consistency_weight: ``w_con`` (ESCP: 50)
    :param diversity_weight: ``w_div`` (ESCP: 0.025)
    :param kernel: ``"rbf"`` or ``"rbf_element_wise"``
    :param rbf_radius: ``r``, which multiplies the squared distance (an inverse width)
    :param tau: rate of the moving-average task means, ``zbar <- tau zbar + (1 - tau) m`` (ESCP: 0.995)
    :param jitter: added to the kernel's diagonal (ESCP: 1e-3)
    :param consistency_threshold: the diversity term is off while ``L_con`` is at least this (ESCP: 0.1)
    :param consistency_floor: ``L_con`` is detached below this (ESCP: 1e-3)
    :param token_hidden: units of the token layer (128)
    :param gru_hidden: units of the GRU (64)
    :param token_activation: ``"leaky_relu"`` (ESCP) or ``"relu"``
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        history_len: int = 8,
        latent_dim: int = 2,
        consistency_weight: float = 50.0,
        diversity_weight: float = 0.025,
        kernel: str = "rbf_element_wise",
        rbf_radius: float = 80.0,
        tau: float = 0.995,
        jitter: float = 1e-3,
        consistency_threshold: float = 0.1,
        consistency_floor: float = 1e-3,
        token_hidden: int = 128,
        gru_hidden: int = 64,
        token_activation: str = "leaky_relu",
    ) -> None:
        super().__init__(
            observation_space, action_space, history_len, latent_dim, token_hidden, gru_hidden, token_activation
        )
        if kernel not in KERNELS:
            raise ValueError(f"Unknown kernel {kernel!r}: use one of {', '.join(KERNELS)}.")
        for name, value in (("rbf_radius", rbf_radius), ("jitter", jitter)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value!r}.")
        if not 0 <= tau < 1:
            raise ValueError(f"tau must lie in [0, 1), got {tau!r}.")
        self.consistency_weight = float(consistency_weight)
        self.diversity_weight = float(diversity_weight)
        self.kernel = kernel
        self.rbf_radius = float(rbf_radius)
        self.tau = float(tau)
        self.jitter = float(jitter)
        self.consistency_threshold = float(consistency_threshold)
        self.consistency_floor = float(consistency_floor)

    def consistency_loss(self, z: th.Tensor, task_ids: th.Tensor) -> th.Tensor:
        """``L_con``: the standard deviation of ``z`` around its task's moving average (updated first).

        :param z: ``(batch, latent_dim)``
        :param task_ids: ``(batch,)``
        :return: the scalar loss (detached below ``consistency_floor``)
        """
        self.update_task_means(z, task_ids, 1.0 - self.tau)
        std = (z - self.task_means[task_ids]).square().mean().sqrt()
        return th.where(std.detach() < self.consistency_floor, std.detach(), std)

    def kernel_matrix(self, y: th.Tensor) -> th.Tensor:
        """``K + jitter I`` over the rows of ``y``.

        :param y: ``(n, latent_dim)``
        :return: ``(n, n)``
        """
        sq = (y.unsqueeze(1) - y.unsqueeze(0)).square()  # (n, n, d)
        k = (-self.rbf_radius * sq.sum(-1)).exp() if self.kernel == "rbf" else (-self.rbf_radius * sq).exp().mean(-1)
        return k + self.jitter * th.eye(len(y), dtype=y.dtype, device=y.device)

    def diversity_loss(self, z: th.Tensor, task_ids: th.Tensor) -> th.Tensor:
        """``L_div = -log det K`` over the batch's task means and the stored means of absent seen tasks (float64).

        The kernel is built over all tasks, each unseen task's row and column replaced by the identity's: its
        determinant is the seen tasks' kernel's (the order of the tasks does not change a determinant), with no
        operation whose size depends on the data.

        :param z: ``(batch, latent_dim)``
        :param task_ids: ``(batch,)``
        :return: the scalar loss
        """
        queries, present = self.task_queries(z, task_ids)
        seen = self.task_seen | present
        both_seen = seen.unsqueeze(0) & seen.unsqueeze(1)
        eye = th.eye(self.n_tasks, dtype=th.float64, device=z.device)
        kernel = th.where(both_seen, self.kernel_matrix(queries.double()), eye)
        return -th.logdet(kernel).to(z.dtype)

    def representation_loss(self, windows: th.Tensor, task_ids: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """``L = w_con L_con + w_div L_div``, the diversity term off while ``L_con >= consistency_threshold``.

        :param windows: shape ``(batch, H, token_dim)``
        :param task_ids: shape ``(batch,)``
        :return: the loss and the detached ``{"consistency_loss", "diversity_loss", "diversity_on"}``
        """
        if self.n_tasks == 0:
            raise RuntimeError("Call setup_tasks(n_tasks) before computing the representation loss.")
        z = self(windows)
        consistency = self.consistency_loss(z, task_ids)
        diversity = self.diversity_loss(z, task_ids)
        diversity_on = (consistency.detach() < self.consistency_threshold).to(z.dtype)
        loss = self.consistency_weight * consistency + diversity_on * self.diversity_weight * diversity
        logs = {
            "consistency_loss": consistency.detach(),
            "diversity_loss": diversity.detach(),
            "diversity_on": diversity_on,
        }
        return loss, logs
