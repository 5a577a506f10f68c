"""A z-conditioned dynamics ensemble ``(s, z, a) -> (Delta s, r)`` for COMBO's model rollouts.

OfflineRL-Kit's ``EnsembleDynamics`` (``offlinerlkit/dynamics/ensemble_dynamics.py``, ``modules/
dynamics_module.py``), which COMBO uses: 7 Gaussian MLPs (4 x 200, SiLU), members fused into batched matmuls,
inputs standardised, the log-variance soft-bounded between learned limits, trained with the Gaussian negative
log-likelihood plus per-layer weight decay and a bound term, each member on its own bootstrap of the data, 20%
(at most 1000) transitions held out, stopped when no member's holdout error improved by 1% for 5 epochs, each
member restored to its best epoch, and the 5 best members kept as elites. A sample comes from one random elite.

The input has the transition's ``z`` besides ``(s, a)``: one model of ten tasks' dynamics would otherwise average
them; the rollouts hold the start transition's ``z`` fixed.

Three things the reference does not do, none of which changes a value beyond rounding:

- :meth:`GaussianEnsemble.sample` runs each input through its drawn elite alone, not through every member (the
  reference computes all 7 and keeps one); the random draws are the same as for the full computation.
- Under ``torch.autocast`` (``DORA(precision="bfloat16")``: COMBO fits the model in autocast) the hidden
  layers' matmuls run in bfloat16 and the output layer in float32, so the predicted means and
  log-variances keep float32's precision (a bfloat16 output would round ``Delta s`` to 3 significant digits).
- The per-layer L2 term is Adam's ``weight_decay`` (:meth:`GaussianEnsemble.optimizer`), not a term of the
  loss: the reference's ``w / 2 * ||W||^2`` has the gradient ``w * W``, which is what Adam's (not AdamW's) weight
  decay adds to the gradient, here inside the fused kernel. The term's twenty autograd operations a step (and
  their backward) were about a tenth of a training step (``benchmarks/dynamics_fit.py``; ``docs/performance.md``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from itertools import pairwise
from typing import Any

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_dora.ensemble import EnsembleLinear
from sb3_dora.kernels.amp import autocast_off
from sb3_dora.kernels.optim import fused_adam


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
        self._progress: dict[str, Any] | None = None  # a running fit's state, for its checkpoints (fit_progress)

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
        """The training loss without its weight decay (:meth:`optimizer` applies it): the Gaussian NLL (without
        its constant) summed over members, and the log-variance bounds' term
        ``0.01 * (sum max_logvar - sum min_logvar)``.

        :param inputs: ``(n_members, B, in_dim)``
        :param targets: ``(n_members, B, out_dim)``
        """
        mean, logvar = self(inputs)
        nll = ((mean - targets).square() * th.exp(-logvar)).mean(dim=(1, 2)) + logvar.mean(dim=(1, 2))
        return nll.sum() + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())

    def optimizer(self, lr: float) -> th.optim.Optimizer:
        """Adam on every parameter, with each layer's weight decay on its weight (the reference's L2 term
        ``w / 2 * ||W||^2`` of the loss: its gradient ``w * W`` is what Adam's ``weight_decay`` adds), none on the
        biases and the log-variance bounds (as the reference's term).

        :param lr: the learning rate
        """
        weights = [layer.weight for layer in self.layers]
        others = [p for p in self.parameters() if all(p is not w for w in weights)]
        groups = [{"params": [w], "weight_decay": decay} for w, decay in zip(weights, self.weight_decays, strict=True)]
        return fused_adam([*groups, {"params": others, "weight_decay": 0.0}], self.max_logvar.device, lr=lr)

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
        resume: dict[str, Any] | None = None,
        after_step: Callable[[str], None] | None = None,
    ) -> dict[str, float]:
        """Train the ensemble with holdout early stopping, then keep each member's best epoch and the elites.

        A fit can be checkpointed after any of its gradient steps and go on exactly from there: ``after_step`` is
        called after each step, and while it runs :meth:`fit_progress` gives what a checkpoint must carry; a fit
        given that as ``resume`` (with the ensemble's weights and ``rng`` as they were then) continues it, to the
        same weights as a fit never interrupted. At the paper's data sizes a fit runs for hours on a CPU
        (``benchmarks/dynamics_fit.py``), which is why it has its own checkpoints.

        :param inputs: ``(N, in_dim)`` ``[s, z, a]``
        :param targets: ``(N, out_dim)`` ``[Delta s, r]``
        :param rng: draws the holdout split, the bootstraps and the batches
        :param max_epochs: an upper bound of the epochs (None: until early stopping, as the reference)
        :param autocast: the mixed-precision context of the training loss's forward pass (``DORA._autocast``);
            the holdout errors, which decide the stopping, the best epochs and the elites, stay float32
        :param resume: :meth:`fit_progress` of an interrupted fit on the same data, or None to start one
        :param after_step: called after each gradient step with where the fit stands (``"dynamics epoch 3,
            batch 120"``): DORA's checkpointer
        :return: ``epochs`` and the elites' mean ``holdout_mse``
        """
        # The split and the bootstraps come from rng's state at the start of the fit; a resumed fit draws them
        # again from that state (saving them would take N x n_members indices).
        start_rng_state = rng.bit_generator.state if resume is None else resume["start_rng_state"]
        split_rng = rng if resume is None else _generator_at(rng, start_rng_state)
        n = len(inputs)
        n_holdout = min(int(n * holdout_ratio), max_holdout)
        order = split_rng.permutation(n)
        holdout, train = order[:n_holdout], order[n_holdout:]
        self.input_mean.copy_(inputs[train].mean(dim=0))
        std = inputs[train].std(dim=0)
        self.input_std.copy_(th.where(std < 1e-12, th.ones_like(std), std))  # a constant input is left unscaled
        hold_in, hold_target = inputs[holdout], targets[holdout]
        optimizer = self.optimizer(lr)
        bootstraps = split_rng.integers(len(train), size=(self.n_members, len(train)))  # one resample per member
        if resume is None:
            best = self.holdout_errors(hold_in, hold_target)
            # Each member's layers at its best epoch (the log-variance bounds, shared, keep their last values).
            snapshot = {k: v.clone() for k, v in self.state_dict().items() if k.startswith("layers.")}
            epoch = stale = batches_done = 0
            epoch_rng_state = None
        else:
            optimizer.load_state_dict(resume["optimizer"])
            device = self.elites.device
            best = resume["best"].to(device)
            snapshot = {k: v.to(device) for k, v in resume["snapshot"].items()}
            epoch, stale, batches_done = resume["epoch"], resume["stale"], resume["batches_done"]
            epoch_rng_state = resume["epoch_rng_state"]
        try:
            while stale < patience and (max_epochs is None or epoch < max_epochs):
                if batches_done == 0:
                    epoch_rng_state = rng.bit_generator.state
                    epoch_order = rng.permutation(len(train))
                else:  # resumed inside the epoch: its order drawn again, rng left as the checkpoint restored it
                    epoch_order = _generator_at(rng, epoch_rng_state).permutation(len(train))
                shuffled = train[bootstraps[:, epoch_order]]  # (n_members, len(train))
                for begin in range(batches_done * batch_size, len(train), batch_size):
                    idx = th.as_tensor(shuffled[:, begin : begin + batch_size], device=inputs.device)
                    with autocast():
                        loss = self.loss(inputs[idx], targets[idx])
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
                    batches_done += 1
                    if after_step is not None:
                        self._progress = {
                            "start_rng_state": start_rng_state,
                            "epoch_rng_state": epoch_rng_state,
                            "epoch": epoch,
                            "batches_done": batches_done,
                            "stale": stale,
                            "best": best,
                            "snapshot": snapshot,
                            "optimizer": optimizer,
                        }
                        after_step(f"dynamics epoch {epoch + 1}, batch {batches_done}")
                batches_done = 0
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
        finally:
            self._progress = None
        self.load_state_dict({**self.state_dict(), **snapshot})
        errors = self.holdout_errors(hold_in, hold_target)
        self.elites.copy_(th.argsort(errors)[: self.n_elites])
        self.trained.fill_(True)
        return {"epochs": float(epoch), "holdout_mse": float(errors[self.elites].mean())}

    def fit_progress(self) -> dict[str, Any] | None:
        """
        :return: while :meth:`fit` calls its ``after_step``, where the fit stands (its ``resume``: the random states
            that draw its split, bootstraps and the current epoch's order again, the epoch, the batches done in it, the
            early stopping's counters, each member's best weights and the optimizer's state); otherwise None
        """
        if self._progress is None:
            return None
        return {**self._progress, "optimizer": self._progress["optimizer"].state_dict()}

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


def _generator_at(rng: np.random.Generator, state: dict[str, Any]) -> np.random.Generator:
    """:return: a new generator of ``rng``'s kind, at ``state`` (``rng`` is left as it is)."""
    generator = np.random.Generator(type(rng.bit_generator)())
    generator.bit_generator.state = state
    return generator
