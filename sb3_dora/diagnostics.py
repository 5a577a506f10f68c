"""Numbers that describe a learned encoder: how well z predicts the true task parameter."""

from __future__ import annotations

import numpy as np


def linear_probe_r2(z: np.ndarray, target: np.ndarray, train_fraction: float = 0.5, seed: int = 0) -> float:
    """R^2 of a least-squares linear probe predicting ``target`` from ``z``, on held-out samples.

    The samples are split at random: the probe is fitted on ``train_fraction`` of them and scored on the rest,
    so a representation that merely memorises its samples gets no credit. Chance level is 0.

    :param z: representations, shape ``(n, latent_dim)``
    :param target: the true value to predict (e.g. the task's log-scale u), shape ``(n,)``
    :param train_fraction: fraction of the samples used to fit the probe
    :param seed: seed of the split
    :return: the held-out R^2 (1 is perfect; 0 is predicting the mean; it can be negative)
    """
    z = np.asarray(z, dtype=np.float64).reshape(len(z), -1)
    target = np.asarray(target, dtype=np.float64).reshape(-1)
    if len(z) != len(target) or len(z) < 4:
        raise ValueError(f"Need as many z as targets, at least 4; got {len(z)} and {len(target)}.")
    order = np.random.default_rng(seed).permutation(len(z))
    n_fit = round(train_fraction * len(z))
    fit, held_out = order[:n_fit], order[n_fit:]
    design = np.column_stack([z, np.ones(len(z))])
    coef, *_ = np.linalg.lstsq(design[fit], target[fit], rcond=None)
    residual = target[held_out] - design[held_out] @ coef
    total = target[held_out] - target[held_out].mean()
    return float(1.0 - residual @ residual / max(total @ total, 1e-12))
