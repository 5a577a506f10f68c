"""CORRO's encoder: InfoNCE by hand, what its gradient does, CVAE negatives, and no CVAE in the saved model."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import synthetic_task

from sb3_dora.data import MultiTaskDataset
from sb3_dora.encoders import CorroEncoder
from sb3_dora.encoders.corro import infonce_loss

OBS = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
ACT = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


def test_infonce_by_hand() -> None:
    query, positive = th.tensor([[1.0, 0.0]]), th.tensor([[1.0, 0.0]])
    negatives = th.tensor([[[0.0, 1.0]], [[-1.0, 0.0]]])  # (k=2, n=1, d=2)
    # Scores 1, 0, -1 over T = 0.1: -log(e^10 / (e^10 + e^0 + e^-10)).
    expected = math.log(1 + math.exp(-10) + math.exp(-20))
    th.testing.assert_close(infonce_loss(query, positive, negatives, 0.1), th.tensor(expected))


def test_infonce_gradient_raises_the_positive_over_the_negatives() -> None:
    raw = th.nn.Parameter(th.tensor([[0.6, 0.8]]))
    positive, negatives = th.tensor([[1.0, 0.0]]), th.tensor([[[0.0, 1.0]], [[-0.6, 0.8]]])

    def margin(q: th.Tensor) -> float:
        q = th.nn.functional.normalize(q, dim=-1)
        return float((q * positive).sum() - (q * negatives).sum(-1).max())

    before = margin(raw.detach())
    infonce_loss(th.nn.functional.normalize(raw, dim=-1), positive, negatives, 0.1).backward()
    assert margin(raw.detach() - 0.01 * raw.grad) > before


def _tiny_dataset() -> MultiTaskDataset:
    return MultiTaskDataset([synthetic_task(k, [20, 20], [True, True], base=50.0 * k) for k in range(3)], history_len=4)


def test_cvae_is_fitted_first_and_gives_the_negatives() -> None:
    th.manual_seed(0)
    encoder = CorroEncoder(OBS, ACT, history_len=4, latent_dim=4, net_arch=[8], n_negatives=5, cvae_epochs=2)
    data = _tiny_dataset()
    with pytest.raises(RuntimeError, match="setup_data"):
        encoder.representation_loss(th.as_tensor(data.windows(np.arange(30))), th.as_tensor(data.task_ids[:30]))
    encoder.setup_data(data)
    assert encoder.cvae_loss is not None and math.isfinite(encoder.cvae_loss)
    obs, actions = th.as_tensor(data.observations[:3]), th.as_tensor(data.actions[:3])
    generated = encoder.negatives(obs, actions)
    assert generated.shape == (5, 3, 2)
    rng = np.random.default_rng(0)
    windows, task_ids = data.sample_windows(32, rng)
    loss, logs = encoder.representation_loss(th.as_tensor(windows), th.as_tensor(task_ids))
    assert math.isfinite(float(loss.detach())) and float(logs["negative_spread"]) > 0
    loss.backward()
    assert all(p.grad is not None for p in encoder.transition_encoder.parameters())
    # z is the mean of unit-norm transition embeddings: at most 1 in norm.
    with th.no_grad():
        assert float(encoder(th.as_tensor(windows)).norm(dim=-1).max()) <= 1 + 1e-6


def test_the_cvae_is_not_part_of_the_model() -> None:
    encoder = CorroEncoder(OBS, ACT, history_len=4, latent_dim=4)
    assert not any(key.startswith("cvae") for key in encoder.state_dict())
    assert all(not name.startswith("cvae") for name, _ in encoder.named_parameters())
