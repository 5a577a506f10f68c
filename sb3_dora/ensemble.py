"""Ensembles of small networks run as one batched matmul per layer: the layer of DORA's fused critics
(:class:`~sb3_dora.dora.policies.EnsembleCritic`) and of COMBO's dynamics ensemble
(:class:`~sb3_dora.learners.dynamics.GaussianEnsemble`).

It lives on its own, importing nothing of the package, so that the learners (:mod:`sb3_dora.learners`) build
their networks without importing the algorithm that hosts them (:mod:`sb3_dora.dora`).
"""

from __future__ import annotations

import math

import torch as th
from torch import nn


class EnsembleLinear(nn.Module):
    """``n`` independent linear layers applied as one batched matmul: input ``(n, B, in)``, output ``(n, B, out)``.

    :param n: number of members
    :param in_features: input size
    :param out_features: output size
    """

    def __init__(self, n: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(th.empty(n, in_features, out_features))
        self.bias = nn.Parameter(th.empty(n, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default initialisation, per member
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return th.baddbmm(self.bias, x, self.weight)
