"""A z-conditioned dynamics ensemble ``(s, z, a) -> (Delta s, r)`` for COMBO's model rollouts.

OfflineRL-Kit's ``EnsembleDynamics`` (``offlinerlkit/dynamics/ensemble_dynamics.py``, ``modules/
dynamics_module.py``), which COMBO uses: 7 Gaussian MLPs (4 x 200, SiLU), members fused into batched matmuls,
inputs standardised, the log-variance soft-bounded between learned limits, trained with the Gaussian negative
log-likelihood plus per-layer weight decay and a bound term, each member on its own bootstrap of the data, 20%
(at most 1000) transitions held out, stopped when no member's holdout error improved by 1% for 5 epochs, each
member restored to its best epoch, and the 5 best members kept as elites. A sample comes from one random elite.

The input has the transition's ``z`` besides ``(s, a)``: one model of ten tasks' dynamics would otherwise average
them (BASELINES.md 5); the rollouts hold the start transition's ``z`` fixed.

Two things the reference does not do, neither of which changes a value beyond rounding:

- :meth:`GaussianEnsemble.sample` runs each input through its drawn elite alone, not through every member (the
  reference computes all 7 and keeps one); the random draws are the same as for the full computation.
- Under ``torch.autocast`` (``DORA(precision="bfloat16")``: COMBO fits the model in autocast) the hidden
  layers' matmuls run in bfloat16 and the output layer in float32, so the predicted means and
  log-variances keep float32's precision (a bfloat16 output would round ``Delta s`` to 3 significant digits).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from itertools import pairwise

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_dora.amp import autocast_off
from sb3_dora.dora.policies import EnsembleLinear
from sb3_dora.optim import fused_adam


class GaussianEnsemble(nn.Module):
    """``n_members`` Gaussian MLPs from ``in_dim`` inputs to the mean and log-variance of ``out_dim`` outputs.

    :param in_dim: size of ``[s, z, a]``
    :param out_dim: size of ``[Delta s, r]``
    :param n_members: members of the ensemble (reference: 7)
    :param n_elites: members kept for sampling (reference: 5)
    :param hidden: hidden layer sizes (reference: 4 x 200)
    :param weight_decays: L2 weight of each layer, the output layer's last (reference: 2.5e-5, 5e-5, 7.5e-5,
        7.5e-5, 1e-4)
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        n_members: int = 7,
        n_elites: int = 5,
        hidden: Sequence[int] = (200, 200, 200, 200),
        weight_decays: Sequence[float] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4),
    ) -> None:
        super().__init__()
        if not 1 <= n_elites <= n_members:
            raise ValueError(f"n_elites must be between 1 and n_members ({n_members}), got {n_elites}.")
        sizes = [in_dim, *hidden, 2 * out_dim]
        if len(weight_decays) != len(sizes) - 1:
            raise ValueError(f"Give one weight decay per layer: {len(sizes) - 1} for hidden={list(hidden)}.")
        self.n_members, self.n_elites, self.out_dim = int(n_members), int(n_elites), int(out_dim)
        self.layers = nn.ModuleList(EnsembleLinear(n_members, a, b) for a, b in pairwise(sizes))
        self.weight_decays = [float(w) for w in weight_decays]
        self.max_logvar = nn.Parameter(th.full((1, 1, out_dim), 0.5))
        self.min_logvar = nn.Parameter(th.full((1, 1, out_dim), -10.0))
        self.register_buffer("input_mean", th.zeros(in_dim))
        self.register_buffer("input_std", th.ones(in_dim))
        self.register_buffer("elites", th.arange(n_elites))
        self.register_buffer("trained", th.tensor(False))

    def forward(self, inputs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:param inputs: ``(B, in_dim)`` (every member sees them) or ``(n_members, B, in_dim)``.
        :return: mean and soft-bounded log-variance, each ``(n_members, B, out_dim)``"""
        x = (inputs - self.input_mean) / self.input_std
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.n_members, -1, -1)
        return self._bounded(self._network(x))

    def _network(self, x: th.Tensor, member: int | None = None) -> th.Tensor:
        """The layers on standardised inputs: every member's (``x`` of ``(n_members, B, in_dim)``) or, for
        ``member``, that member's alone (``x`` of ``(B, in_dim)``). The output layer runs in float32 (module
        docstring). :return: the output layer's values"""

        def linear(layer: EnsembleLinear, h: th.Tensor) -> th.Tensor:
            return layer(h) if member is None else th.addmm(layer.bias[member, 0], h, layer.weight[member])

        for layer in self.layers[:-1]:
            x = F.silu(linear(layer, x))
        with autocast_off(x.device.type):
            return linear(self.layers[-1], x.float())

    def _bounded(self, out: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The output layer's values as the mean and the soft-bounded log-variance, each of ``out``'s shape but
        its last dimension halved."""
        mean, logvar = out.chunk(2, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        return mean, (self.min_logvar + F.softplus(logvar - self.min_logvar)).view_as(mean)  # the bounds' (1, 1, .)

    def _members_forward(self, inputs: th.Tensor, members: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:meth:`forward`'s mean and log-variance of member ``members[i]`` for each input ``i``, ``(B, out_dim)``
        each, computed for that member alone (the inputs grouped by member)."""
        order = th.argsort(members, stable=True)
        counts = th.bincount(members, minlength=self.n_members).tolist()  # one read-back per call
        x = ((inputs - self.input_mean) / self.input_std)[order]
        parts = [self._network(rows, member) for member, rows in enumerate(x.split(counts)) if len(rows)]
        back = th.argsort(order)  # the inputs' order from the grouped one
        # The bounds on all rows in one pass, as forward's: per-group passes round differently in the vectorised
        # kernels' remainders (softplus, exp), and the samples would no longer equal the full ensemble's.
        return self._bounded(th.cat(parts)[back])

    def loss(self, inputs: th.Tensor, targets: th.Tensor) -> th.Tensor:
        """The training loss: Gaussian NLL summed over members, weight decay, and the log-variance bounds' term.

        :param inputs: ``(n_members, B, in_dim)``
        :param targets: ``(n_members, B, out_dim)``
        """
        mean, logvar = self(inputs)
        nll = ((mean - targets).square() * th.exp(-logvar)).mean(dim=(1, 2)) + logvar.mean(dim=(1, 2))
        decay = sum(
            w * 0.5 * layer.weight.square().sum() for w, layer in zip(self.weight_decays, self.layers, strict=True)
        )
        return nll.sum() + decay + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())

    @th.no_grad()
    def holdout_errors(self, inputs: th.Tensor, targets: th.Tensor) -> th.Tensor:
        """:return: each member's mean squared error of its mean prediction ``(n_members,)``."""
        return (self(inputs)[0] - targets).square().mean(dim=(1, 2))

    def fit(
        self,
        inputs: th.Tensor,
        targets: th.Tensor,
        rng: np.random.Generator,
        batch_size: int = 256,
        lr: float = 1e-3,
        holdout_ratio: float = 0.2,
        max_holdout: int = 1000,
        patience: int = 5,
        max_epochs: int | None = None,
        autocast: Callable[[], AbstractContextManager] = nullcontext,
    ) -> dict[str, float]:
        """Train the ensemble with holdout early stopping, then keep each member's best epoch and the elites.

        :param inputs: ``(N, in_dim)`` ``[s, z, a]``
        :param targets: ``(N, out_dim)`` ``[Delta s, r]``
        :param rng: draws the holdout split, the bootstraps and the batches
        :param max_epochs: an upper bound of the epochs (None: until early stopping, as the reference)
        :param autocast: the mixed-precision context of the training loss's forward pass (``DORA._autocast``);
            the holdout errors, which decide the stopping, the best epochs and the elites, stay float32
        :return: ``epochs`` and the elites' mean ``holdout_mse``
        """
        n = len(inputs)
        n_holdout = min(int(n * holdout_ratio), max_holdout)
        order = rng.permutation(n)
        holdout, train = order[:n_holdout], order[n_holdout:]
        self.input_mean.copy_(inputs[train].mean(dim=0))
        std = inputs[train].std(dim=0)
        self.input_std.copy_(th.where(std < 1e-12, th.ones_like(std), std))  # a constant input is left unscaled
        hold_in, hold_target = inputs[holdout], targets[holdout]
        optimizer = fused_adam(self.parameters(), inputs.device, lr=lr)
        bootstraps = rng.integers(len(train), size=(self.n_members, len(train)))  # one resample per member
        best = self.holdout_errors(hold_in, hold_target)
        # Each member's layers at its best epoch (the log-variance bounds, shared, keep their last values).
        snapshot = {k: v.clone() for k, v in self.state_dict().items() if k.startswith("layers.")}
        epoch = stale = 0
        while stale < patience and (max_epochs is None or epoch < max_epochs):
            shuffled = train[bootstraps[:, rng.permutation(len(train))]]  # (n_members, len(train))
            for start in range(0, len(train), batch_size):
                idx = th.as_tensor(shuffled[:, start : start + batch_size], device=inputs.device)
                with autocast():
                    loss = self.loss(inputs[idx], targets[idx])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
            epoch += 1
            errors = self.holdout_errors(hold_in, hold_target)
            improved = (best - errors) / best.clamp(min=1e-12) > 0.01
            if bool(improved.any()):
                best = th.where(improved, errors, best)
                state = self.state_dict()
                for key in snapshot:  # the improved members' (index 0 of each weight is the member)
                    snapshot[key][improved] = state[key][improved]
                stale = 0
            else:
                stale += 1
        self.load_state_dict({**self.state_dict(), **snapshot})
        errors = self.holdout_errors(hold_in, hold_target)
        self.elites.copy_(th.argsort(errors)[: self.n_elites])
        self.trained.fill_(True)
        return {"epochs": float(epoch), "holdout_mse": float(errors[self.elites].mean())}

    @th.no_grad()
    def sample(self, inputs: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        """One sample of ``[Delta s, r]`` per input, each from a random elite.

        :param inputs: ``(B, in_dim)``
        :return: ``(B, out_dim)``
        """
        # The draws of the computation over every member (noise for each, then each input's elite), so that the
        # samples are the same; only the drawn member's network runs.
        shape, device = (self.n_members, inputs.shape[0], self.out_dim), inputs.device
        noise = th.randn(shape, generator=generator, device=device)
        members = self.elites[th.randint(self.n_elites, (inputs.shape[0],), generator=generator, device=device)]
        mean, logvar = self._members_forward(inputs, members)
        return mean + noise[members, th.arange(inputs.shape[0], device=device)] * th.exp(0.5 * logvar)
