"""CORRO's context encoder: a unit-norm transition encoder trained by InfoNCE with generated negatives.

Reference: PKU-AI-Edge/CORRO ``train_contrastive.py`` (``create_negatives``, ``contrastive_loss``,
``sample_positive_pairs``), ``models/encoder.py`` (``MLPEncoder``), ``models/generative.py`` and
``train_generative_model.py`` (the CVAE), ``offline_rl_config/args_{hopper,walker}_param.py`` (sizes).

- Transition encoder: an MLP of two 128-unit ReLU layers on ``(s_{j-1}, a_{j-1}, s_j)`` and a linear output of
  ``latent_dim``, L2-normalised (``normalize_z``). ``z`` of a window is the mean of its real transitions'
  embeddings (CORRO's ``mean`` aggregator; zero for a window that holds no transition).
- Negatives by generative modelling (the paper's choice when "the reward function remains the same across
  tasks"): one CVAE over all tasks' transitions, encoder ``(s, a, s') -> (mu, log var)`` of a latent ``c``, decoder
  ``(s, a, c) -> s'``, one hidden layer of 128 each, loss ``MSE(s') + 0.2 KL``, Adam 3e-4, batch 128, 100 epochs,
  fitted by :meth:`CorroEncoder.setup_data` before the encoder's first step, then frozen. A negative of a query
  ``(s, a, s')`` is ``(s, a, s'_k)`` with ``s'_k`` decoded from ``c ~ N(0, I)`` at the query's ``(s, a)``: a
  sample from the mixture over tasks (it may fall in the query's own task: CORRO accepts those false negatives).
- InfoNCE at temperature 0.1: each query is the last transition of a window, its positive the last transition
  of another window of the same task in the batch, and 16 negatives; ``L = CE([e.e+, e.e-_1, ..., e.e-_16] / T, 0)``.

Deviations: CORRO's transitions and CVAE include the reward; our windows carry ``(s_j, a_{j-1})`` only, so the
reward is left out everywhere (the reward function is the same in every task of a family, the paper's own
argument for generative negatives). The CVAE works on states and actions standardised by the dataset's means and
standard deviations (the pitfall of raw MSE dominated by velocities). The CVAE is needed for training only: prediction
uses the transition encoder alone, so the CVAE is not part of the saved model. CORRO's attention aggregator,
trained by the SAC critic, does not fit the frozen-encoder pipeline that all methods share here: the mean
aggregator (CORRO's own option) is used.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from sb3_dora.encoders.base import ContextEncoder, masked_mean, window_transitions
from sb3_dora.encoders.focal import transition_mlp
from sb3_dora.kernels.optim import fused_adam

if TYPE_CHECKING:
    from sb3_dora.data.dataset import MultiTaskDataset


class TransitionCVAE(nn.Module):
    """A conditional VAE of the next state given ``(s, a)``, on standardised states and actions.

    :param obs_dim: size of a state
    :param act_dim: size of an action
    :param latent_dim: size of ``c`` (CORRO: 64)
    :param hidden: units of the single hidden layer of the encoder and of the decoder (CORRO: 128)
    :param kl_weight: weight of the KL term (CORRO: 0.2)
    """

    def __init__(self, obs_dim: int, act_dim: int, latent_dim: int = 64, hidden: int = 128, kl_weight: float = 0.2):
        super().__init__()
        self.latent_dim = latent_dim
        self.kl_weight = kl_weight
        self.encoder = transition_mlp(2 * obs_dim + act_dim, [hidden], 2 * latent_dim)
        self.decoder = transition_mlp(obs_dim + act_dim + latent_dim, [hidden], obs_dim)

    def decode(self, obs: th.Tensor, actions: th.Tensor, c: th.Tensor) -> th.Tensor:
        """:return: the (standardised) next state decoded from ``c`` at ``(s, a)``."""
        return self.decoder(th.cat([obs, actions, c], dim=-1))

    def loss(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """``MSE(s') + kl_weight * KL(q(c | s, a, s') || N(0, I))`` on one batch (standardised states)."""
        mu, log_var = self.encoder(th.cat([obs, actions, next_obs], dim=-1)).chunk(2, dim=-1)
        c = mu + (0.5 * log_var).exp() * th.randn_like(mu)
        reconstruction = F.mse_loss(self.decode(obs, actions, c), next_obs)
        kl = (-0.5 * (1 + log_var - mu.square() - log_var.exp()).sum(-1)).mean()
        return reconstruction + self.kl_weight * kl

    @th.no_grad()
    def sample(self, obs: th.Tensor, actions: th.Tensor, n: int) -> th.Tensor:
        """:return: ``n`` next states per ``(s, a)`` from the prior, shape ``(n, batch, obs_dim)``."""
        c = th.randn(n, len(obs), self.latent_dim, device=obs.device, dtype=obs.dtype)
        return self.decode(obs.expand(n, -1, -1), actions.expand(n, -1, -1), c)


def infonce_loss(query: th.Tensor, positive: th.Tensor, negatives: th.Tensor, temperature: float) -> th.Tensor:
    """CORRO's ``contrastive_loss``: cross-entropy of the positive's score among ``[positive, negatives]``.

    :param query: unit-norm embeddings ``(n, d)``
    :param positive: their positives ``(n, d)``
    :param negatives: their negatives ``(k, n, d)``
    :param temperature: ``T``
    :return: the mean loss
    """
    scores = th.cat([(query * positive).sum(-1, keepdim=True), (query.unsqueeze(0) * negatives).sum(-1).T], dim=1)
    return F.cross_entropy(scores / temperature, th.zeros(len(query), dtype=th.long, device=query.device))


class CorroEncoder(ContextEncoder):
    """CORRO's contrastive transition encoder with mean aggregation and CVAE negatives.

    :param observation_space: the env's observation space
    :param action_space: the env's action space
    :param history_len: ``H`` (8 for every method)
    :param latent_dim: size of ``z`` (CORRO: 40 for Hopper, 32 for Walker, 5 for Cheetah-vel)
    :param net_arch: hidden layers of the transition encoder (CORRO: two of 128)
    :param temperature: InfoNCE temperature (CORRO: 0.1)
    :param n_negatives: generated negatives per query (CORRO: 16)
    :param cvae_latent_dim: size of the CVAE's latent (CORRO: 64)
    :param cvae_hidden: units of the CVAE's hidden layers (CORRO: 128)
    :param cvae_kl_weight: weight of the CVAE's KL term (CORRO: 0.2)
    :param cvae_epochs: passes over the dataset to fit the CVAE (CORRO: 100)
    :param cvae_batch_size: CVAE batch size (CORRO: 128)
    :param cvae_lr: CVAE Adam learning rate (CORRO: 3e-4)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        history_len: int = 8,
        latent_dim: int = 32,
        net_arch: list[int] | None = None,
        temperature: float = 0.1,
        n_negatives: int = 16,
        cvae_latent_dim: int = 64,
        cvae_hidden: int = 128,
        cvae_kl_weight: float = 0.2,
        cvae_epochs: int = 100,
        cvae_batch_size: int = 128,
        cvae_lr: float = 3e-4,
    ) -> None:
        super().__init__(observation_space, action_space, history_len, latent_dim)
        if history_len < 2:
            raise ValueError(f"CORRO encodes transitions: history_len must be at least 2, got {history_len}.")
        if not temperature > 0:
            raise ValueError(f"temperature must be positive, got {temperature!r}.")
        if int(n_negatives) < 1 or int(cvae_epochs) < 1:
            raise ValueError(f"n_negatives and cvae_epochs must be at least 1, got {n_negatives}, {cvae_epochs}.")
        self.net_arch = list(net_arch if net_arch is not None else [128, 128])
        self.temperature = float(temperature)
        self.n_negatives = int(n_negatives)
        self.cvae_epochs = int(cvae_epochs)
        self.cvae_batch_size = int(cvae_batch_size)
        self.cvae_lr = float(cvae_lr)
        self.transition_encoder = transition_mlp(2 * self.obs_dim + self.act_dim, self.net_arch, latent_dim)
        # Training-only: kept out of the module's state (object.__setattr__), so the saved model holds no CVAE.
        object.__setattr__(
            self, "cvae", TransitionCVAE(self.obs_dim, self.act_dim, cvae_latent_dim, cvae_hidden, cvae_kl_weight)
        )
        self.state_mean: th.Tensor | None = None
        self.state_std: th.Tensor | None = None
        self.action_mean: th.Tensor | None = None
        self.action_std: th.Tensor | None = None
        self.cvae_loss: float | None = None  # the last epoch's mean CVAE loss
        self._progress: dict[str, Any] | None = None  # a running CVAE fit's state, for its checkpoints

    def embed(self, transitions: th.Tensor) -> th.Tensor:
        """:return: unit-norm embeddings of transitions ``(..., 2 * obs_dim + act_dim)``."""
        return F.normalize(self.transition_encoder(transitions).float(), dim=-1)

    def forward(self, windows: th.Tensor) -> th.Tensor:
        self.check_windows(windows)
        transitions, mask = window_transitions(windows, self.obs_dim)
        return masked_mean(self.embed(transitions), mask)

    def setup_data(
        self,
        dataset: MultiTaskDataset,
        *,
        after_step: Callable[[str], None] | None = None,
        resume: dict[str, Any] | None = None,
    ) -> None:
        """Fit the CVAE on every ``(s, a, s')`` of the dataset (standardised states), then freeze it.

        ``cvae_epochs`` passes of batch ``cvae_batch_size`` over the paper's two million transitions are 1.5 million
        steps, so the fit is checkpointed as the encoder stage is (``after_step``, :meth:`setup_data_progress`)
        and a resumed one goes on from its last checkpoint, to the same CVAE as a fit never interrupted.

        :param dataset: the training data
        :param after_step: called after each gradient step (DORA's checkpointer), or None
        :param resume: :meth:`setup_data_progress` of an interrupted fit, with the global random state of the
            device as it was then (DORA's checkpoints restore it), or None
        """
        device = next(self.parameters()).device
        self.cvae.to(device)
        observations = np.concatenate([dataset.observations, dataset.next_observations])
        self.state_mean = th.as_tensor(observations.mean(0), device=device)
        self.state_std = th.as_tensor(observations.std(0) + 1e-6, device=device)
        self.action_mean = th.as_tensor(dataset.actions.mean(0), device=device)
        self.action_std = th.as_tensor(dataset.actions.std(0) + 1e-6, device=device)
        obs = self._standardise(th.as_tensor(dataset.observations, device=device))
        next_obs = self._standardise(th.as_tensor(dataset.next_observations, device=device))
        actions = self._standardise_actions(th.as_tensor(dataset.actions, device=device))
        optimizer = fused_adam(self.cvae.parameters(), device, lr=self.cvae_lr)
        first_epoch, batches_done, epoch_rng_state = 0, 0, None
        total: th.Tensor | float = 0.0
        if resume is not None:
            self.cvae.load_state_dict(resume["cvae"])
            optimizer.load_state_dict(resume["optimizer"])
            first_epoch, batches_done = resume["epoch"], resume["batches_done"]
            epoch_rng_state, total = resume["epoch_rng_state"], resume["total"].to(device)
        self.cvae.train(True)
        try:
            for epoch in range(first_epoch, self.cvae_epochs):
                if batches_done == 0:
                    epoch_rng_state, total = _rng_state(device), 0.0
                    order = th.randperm(len(obs), device=device)
                else:  # resumed inside the epoch: its order drawn again, the random state left as restored
                    current = _rng_state(device)
                    _set_rng_state(device, epoch_rng_state)
                    order = th.randperm(len(obs), device=device)
                    _set_rng_state(device, current)
                batches = order.split(self.cvae_batch_size)
                for idx in batches[batches_done:]:
                    loss = self.cvae.loss(obs[idx], actions[idx], next_obs[idx])
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
                    total, batches_done = total + loss.detach(), batches_done + 1
                    if after_step is not None:
                        self._progress = {
                            "epoch": epoch,
                            "batches_done": batches_done,
                            "epoch_rng_state": epoch_rng_state,
                            "total": total,
                            "optimizer": optimizer,
                        }
                        after_step(f"CORRO's CVAE epoch {epoch + 1}, batch {batches_done}")
                self.cvae_loss = float(total) / batches_done
                batches_done = 0
        finally:
            self._progress = None
        self.cvae.train(False)
        self.cvae.requires_grad_(False)

    def setup_data_progress(self) -> dict[str, Any] | None:
        """
        :return: while :meth:`setup_data` calls its ``after_step``: the CVAE's weights and optimizer state, the epoch,
            the batches done in it, the random state that draws its order again and its loss sum so far
        """
        if self._progress is None:
            return None
        return {
            **self._progress,
            "cvae": self.cvae.state_dict(),
            "optimizer": self._progress["optimizer"].state_dict(),
        }

    def training_state(self) -> dict[str, Any]:
        """The fitted CVAE and the state statistics, besides the buffers (for a checkpoint of the encoder stage)."""
        return {
            **super().training_state(),
            "cvae": {k: v.detach().clone() for k, v in self.cvae.state_dict().items()},
            "state_mean": self.state_mean,
            "state_std": self.state_std,
            "action_mean": self.action_mean,
            "action_std": self.action_std,
        }

    def load_training_state(self, state: dict[str, Any]) -> None:
        super().load_training_state(state)
        device = next(self.parameters()).device
        self.cvae.load_state_dict(state["cvae"])
        self.cvae.to(device).train(False)
        self.cvae.requires_grad_(False)
        self.state_mean, self.state_std = state["state_mean"].to(device), state["state_std"].to(device)
        self.action_mean, self.action_std = state["action_mean"].to(device), state["action_std"].to(device)

    def _standardise(self, states: th.Tensor) -> th.Tensor:
        return (states - self.state_mean) / self.state_std

    def _standardise_actions(self, actions: th.Tensor) -> th.Tensor:
        return (actions - self.action_mean) / self.action_std

    def negatives(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Generated next states at ``(s, a)`` (in the env's units), shape ``(n_negatives, batch, obs_dim)``."""
        if self.state_mean is None:
            raise RuntimeError("CORRO's generative model is not fitted: call setup_data(dataset) before training.")
        generated = self.cvae.sample(self._standardise(obs), self._standardise_actions(actions), self.n_negatives)
        generated = generated.float()
        return generated * self.state_std + self.state_mean

    def representation_loss(self, windows: th.Tensor, task_ids: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """InfoNCE of each window's last transition against another window's of its task and CVAE negatives.

        :param windows: shape ``(batch, H, token_dim)``
        :param task_ids: shape ``(batch,)``
        :return: the loss and the detached ``{"contrastive_loss", "negative_spread", "n_queries"}``
            (``negative_spread``: the standard deviation of the generated next states over the negatives, in
            standardised units; near 0 means a collapsed CVAE whose negatives are all alike)
        """
        self.check_windows(windows)
        transitions, mask = window_transitions(windows, self.obs_dim)
        last, valid = transitions[:, -1], mask[:, -1]
        # A positive for each query: a random other valid window of the same task (queries with none drop out).
        candidates = (task_ids.unsqueeze(0) == task_ids.unsqueeze(1)) & valid.unsqueeze(0) & valid.unsqueeze(1)
        candidates.fill_diagonal_(False)
        scores = th.rand(candidates.shape, device=windows.device).masked_fill(~candidates, -1.0)
        best, partner = scores.max(dim=1)
        queries = th.nonzero(best >= 0).squeeze(-1)
        if len(queries) == 0:
            raise ValueError("No two windows of one task hold a transition: use a larger encoder batch.")
        query = last[queries]
        obs, actions = query[:, : self.obs_dim], query[:, self.obs_dim : self.obs_dim + self.act_dim]
        generated = self.negatives(obs, actions)
        negatives = th.cat([obs.expand(self.n_negatives, -1, -1), actions.expand(self.n_negatives, -1, -1)], -1)
        negatives = th.cat([negatives, generated], dim=-1)
        loss = infonce_loss(
            self.embed(query), self.embed(last[partner[queries]]), self.embed(negatives), self.temperature
        )
        spread = (self._standardise(generated).std(dim=0)).mean()
        return loss, {
            "contrastive_loss": loss.detach(),
            "negative_spread": spread.detach(),
            "n_queries": th.tensor(float(len(queries)), device=windows.device),
        }


def _rng_state(device: th.device) -> th.Tensor:
    """:return: the global random state of ``device``'s generator (the one ``th.randperm(device=...)`` draws from)."""
    return th.cuda.get_rng_state(device) if device.type == "cuda" else th.get_rng_state()


def _set_rng_state(device: th.device, state: th.Tensor) -> None:
    if device.type == "cuda":
        th.cuda.set_rng_state(state, device)
    else:
        th.set_rng_state(state)
