"""FOCAL's context encoder: an MLP on each transition of the window, averaged, trained by distance metric learning.

Reference: LanqingLi1993/FOCAL-ICLR ``rlkit/torch/sac/sac.py`` (``z_loss``), ``rlkit/torch/sac/agent.py``
(``infer_posterior``: the mean over the context's transitions) and ``launch_experiment.py`` / ``configs/default.py``
(sizes). The encoder maps each transition ``e_j = f(s_{j-1}, a_{j-1}, s_j)`` of the window (the ``H - 1``
transitions of consecutive real tokens, :func:`~sb3_dora.encoders.base.window_transitions`) through an MLP of
three 200-unit ReLU layers and a tanh output of ``latent_dim`` (FOCAL's ``latent_size`` default 20), and
``z`` is the mean over the window's real transitions (zero for a window at an episode's first state, which holds
none).

The loss, as the reference code computes it: over all unordered pairs ``(i, j)`` of the batch's window-level
``z``, with ``D^2 = mean over dims of (z_i - z_j)^2``: same task, ``sqrt(D^2 + 1e-3)``; different tasks,
``1 / (D^2 + 0.1)``; ``L = w * (sum_pos / (n_pos + 1e-3) + sum_neg / (n_neg + 1e-3))`` with FOCAL's
``z_loss_weight`` ``w = 10``. The FOCAL paper writes the loss over transition embeddings ``q = E(x)``:
``pairs="transition"`` applies the same formula to the pairs of the batch's real transition embeddings instead.

Deviations: FOCAL encodes ``(s, a, r, s')``; our windows carry ``(s_j, a_{j-1})`` only, so the reward is left out
(the reward function is the same in every task of a family: only the dynamics change). FOCAL pairs the context
embeddings of a meta-batch of 16 tasks drawn with replacement; here the pairs are those of the batch of windows
(a task drawn uniformly, then a window), about 25 windows per task at batch 256. FOCAL combines the encoder with
BRAC; here, as for every method, with contextual CQL (DORA paper, Sec. 5.2). The encoder gets no Bellman gradient,
as in FOCAL (``allow_backward_z`` False).
"""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from torch import nn

from sb3_dora.encoders.base import ContextEncoder, masked_mean, window_transitions

#: What the distance metric loss pairs: window-level z (the reference code) or transition embeddings (the paper).
PAIRS = ("window", "transition")


def transition_mlp(in_dim: int, hidden: list[int], out_dim: int) -> nn.Sequential:
    """The transition encoder of FOCAL and CORRO: ReLU hidden layers and a linear output.

    :param in_dim: size of a transition
    :param hidden: hidden layer sizes
    :param out_dim: size of the embedding
    :return: the network
    """
    layers: list[nn.Module] = []
    for size in hidden:
        layers += [nn.Linear(in_dim, size), nn.ReLU()]
        in_dim = size
    return nn.Sequential(*layers, nn.Linear(in_dim, out_dim))


def distance_metric_loss(
    embeddings: th.Tensor,
    task_ids: th.Tensor,
    epsilon: float = 1e-3,
    neg_offset: float = 0.1,
    valid: th.Tensor | None = None,
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """FOCAL's ``z_loss`` over all unordered pairs of embeddings.

    :param embeddings: ``(n, d)``
    :param task_ids: ``(n,)``
    :param epsilon: added inside the positive square root and to the pair counts (FOCAL: 1e-3)
    :param neg_offset: added to ``D^2`` in the negative term (FOCAL: ``100 * epsilon`` = 0.1)
    :param valid: ``(n,)``: only the pairs of two valid embeddings count (default: all); the same loss as on
        the valid embeddings alone, without selecting them (an operation whose size depends on the data)
    :return: the loss, and its positive and negative parts
    """
    # ||e_i - e_j||^2 from the differences, in float32: the expansion |e_i|^2 + |e_j|^2 - 2 e_i.e_j cancels for a
    # tight cluster far from 0 under bfloat16. No square root here: its gradient is undefined at the diagonal's 0.
    e = embeddings.float()
    d2 = (e.unsqueeze(0) - e.unsqueeze(1)).square().sum(-1) / e.shape[-1]
    upper = th.ones_like(d2, dtype=th.bool).triu(diagonal=1)
    if valid is not None:
        upper = upper & valid.unsqueeze(0) & valid.unsqueeze(1)
    same = task_ids.unsqueeze(0) == task_ids.unsqueeze(1)
    positive, negative = upper & same, upper & ~same
    pos = th.where(positive, (d2 + epsilon).sqrt(), 0.0).sum() / (positive.sum() + epsilon)
    neg = th.where(negative, 1.0 / (d2 + neg_offset), 0.0).sum() / (negative.sum() + epsilon)
    return pos + neg, pos, neg


class FocalEncoder(ContextEncoder):
    """FOCAL's deterministic transition encoder with mean aggregation over the window.

    :param observation_space: the env's observation space
    :param action_space: the env's action space
    :param history_len: ``H`` (8 for every method)
    :param latent_dim: size of ``z`` (FOCAL: 20)
    :param net_arch: hidden layers of the transition MLP (FOCAL: three of 200)
    :param loss_weight: FOCAL's ``z_loss_weight`` (10)
    :param pairs: ``"window"`` (the reference code) or ``"transition"`` (the paper's wording)
    :param max_transition_pairs: with ``pairs="transition"``, at most this many transitions enter the pairs (a
        random subset: the pair count grows with its square)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        history_len: int = 8,
        latent_dim: int = 20,
        net_arch: list[int] | None = None,
        loss_weight: float = 10.0,
        pairs: str = "window",
        max_transition_pairs: int = 1024,
    ) -> None:
        super().__init__(observation_space, action_space, history_len, latent_dim)
        if history_len < 2:
            raise ValueError(f"FOCAL encodes transitions: history_len must be at least 2, got {history_len}.")
        if pairs not in PAIRS:
            raise ValueError(f"Unknown pairs {pairs!r}: use one of {', '.join(PAIRS)}.")
        self.net_arch = list(net_arch if net_arch is not None else [200, 200, 200])
        self.loss_weight = float(loss_weight)
        self.pairs = pairs
        self.max_transition_pairs = int(max_transition_pairs)
        self.transition_encoder = transition_mlp(2 * self.obs_dim + self.act_dim, self.net_arch, latent_dim)

    def embed_transitions(self, windows: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:return: the embeddings ``(batch, H - 1, latent_dim)`` of the window's transitions and their mask."""
        transitions, mask = window_transitions(windows, self.obs_dim)
        return th.tanh(self.transition_encoder(transitions).float()), mask

    def forward(self, windows: th.Tensor) -> th.Tensor:
        self.check_windows(windows)
        return masked_mean(*self.embed_transitions(windows))

    def representation_loss(self, windows: th.Tensor, task_ids: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """FOCAL's distance metric loss on window-level ``z`` (or on transition embeddings).

        :param windows: shape ``(batch, H, token_dim)``
        :param task_ids: shape ``(batch,)``
        :return: the loss and the detached ``{"metric_loss", "positive_loss", "negative_loss"}``
        """
        self.check_windows(windows)
        embeddings, mask = self.embed_transitions(windows)
        if self.pairs == "window":  # a window without a transition has no z to place: its pairs do not count
            metric, pos, neg = distance_metric_loss(masked_mean(embeddings, mask), task_ids, valid=mask.any(1))
        else:
            items, ids = embeddings[mask], task_ids.unsqueeze(1).expand_as(mask)[mask]
            if len(items) > self.max_transition_pairs:
                keep = th.randperm(len(items), device=items.device)[: self.max_transition_pairs]
                items, ids = items[keep], ids[keep]
            metric, pos, neg = distance_metric_loss(items, ids)
        loss = self.loss_weight * metric
        return loss, {"metric_loss": metric.detach(), "positive_loss": pos.detach(), "negative_loss": neg.detach()}
