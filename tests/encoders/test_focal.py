"""FOCAL's encoder: the window's transitions, the mean aggregation, the distance metric loss by hand."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_dora.encoders import FocalEncoder
from sb3_dora.encoders.base import window_transitions
from sb3_dora.encoders.focal import distance_metric_loss

OBS = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
ACT = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


def test_window_transitions_pair_consecutive_tokens() -> None:
    # Tokens (s_j, a_{j-1}): a padding token, then s = (1, 2) after a = 0, s = (3, 4) after a = 5, s = (6, 7) after 8.
    window = th.tensor([[[0.0, 0.0, 0.0], [1.0, 2.0, 0.0], [3.0, 4.0, 5.0], [6.0, 7.0, 8.0]]])
    transitions, mask = window_transitions(window, obs_dim=2)
    assert mask.tolist() == [[False, True, True]]
    assert transitions[0, 1].tolist() == [1.0, 2.0, 5.0, 3.0, 4.0]  # (s_1, a_1, s_2)
    assert transitions[0, 2].tolist() == [3.0, 4.0, 8.0, 6.0, 7.0]


def test_z_is_the_mean_over_real_transitions() -> None:
    th.manual_seed(0)
    encoder = FocalEncoder(OBS, ACT, history_len=4, latent_dim=3, net_arch=[8])
    window = th.tensor([[[0.0, 0.0, 0.0], [1.0, 2.0, 0.0], [3.0, 4.0, 5.0], [6.0, 7.0, 8.0]]])
    e = th.tanh(encoder.transition_encoder(th.tensor([[1.0, 2.0, 5.0, 3.0, 4.0], [3.0, 4.0, 8.0, 6.0, 7.0]])))
    th.testing.assert_close(encoder(window), e.mean(0, keepdim=True))
    first_state = th.zeros(1, 4, 3)
    first_state[0, -1] = th.tensor([1.0, 2.0, 0.0])  # an episode's first window: no transition, z = 0
    assert encoder(first_state).abs().max() == 0


def test_distance_metric_loss_by_hand() -> None:
    e = th.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    loss, pos, neg = distance_metric_loss(e, th.tensor([0, 0, 1]))
    # Same task (0, 1): D^2 = (1 + 0) / 2. Different tasks (0, 2): D^2 = 4 / 2; (1, 2): (1 + 4) / 2.
    expected_pos = math.sqrt(0.5 + 1e-3) / (1 + 1e-3)
    expected_neg = (1 / (2.0 + 0.1) + 1 / (2.5 + 0.1)) / (2 + 1e-3)
    th.testing.assert_close(pos, th.tensor(expected_pos))
    th.testing.assert_close(neg, th.tensor(expected_neg))
    th.testing.assert_close(loss, th.tensor(expected_pos + expected_neg))


def test_a_tight_cluster_far_from_zero_keeps_its_distances_in_bfloat16() -> None:
    # Four tasks of eight embeddings each, 0.01 apart around centres of norm ~10: |a|^2 + |b|^2 - 2 a.b cancels
    # in bfloat16 (its 8 bits of mantissa hold |a|^2 ~ 100 to within 0.4). The loss under bfloat16 autocast, on
    # the same bfloat16 embeddings, must equal the float32 loss of those embeddings.
    generator = th.Generator().manual_seed(0)
    centres = 10.0 * th.randn(4, 1, 6, generator=generator)
    e = (centres + 0.01 * th.randn(4, 8, 6, generator=generator)).reshape(32, 6).to(th.bfloat16)
    tasks = th.arange(4).repeat_interleave(8)
    reference = distance_metric_loss(e.float(), tasks)
    with th.autocast("cpu", dtype=th.bfloat16):
        mixed = distance_metric_loss(e, tasks)
    for got, want in zip(mixed, reference, strict=True):
        assert got.dtype == th.float32
        th.testing.assert_close(got, want, rtol=1e-6, atol=0.0)


def test_invalid_embeddings_take_no_part_in_any_pair() -> None:
    # The hand-worked batch above with two invalid rows inserted (windows without a transition): the same loss.
    e = th.tensor([[0.0, 0.0], [5.0, 5.0], [1.0, 0.0], [0.0, 2.0], [-3.0, 1.0]])
    valid = th.tensor([True, False, True, True, False])
    loss, pos, neg = distance_metric_loss(e, th.tensor([0, 0, 0, 1, 1]), valid=valid)
    expected_pos = math.sqrt(0.5 + 1e-3) / (1 + 1e-3)
    expected_neg = (1 / (2.0 + 0.1) + 1 / (2.5 + 0.1)) / (2 + 1e-3)
    th.testing.assert_close(pos, th.tensor(expected_pos))
    th.testing.assert_close(neg, th.tensor(expected_neg))
    th.testing.assert_close(loss, th.tensor(expected_pos + expected_neg))


def test_same_task_pairs_pull_and_different_task_pairs_push() -> None:
    start = th.tensor([[0.0, 0.0], [0.4, 0.0], [0.5, 0.5]])
    distances = {}
    for part in (1, 2):  # the positive term alone, then the negative term alone
        z = th.nn.Parameter(start.clone())
        distance_metric_loss(z, th.tensor([0, 0, 1]))[part].backward()
        with th.no_grad():
            distances[part] = th.cdist(z - 0.05 * z.grad, z - 0.05 * z.grad)
    before = th.cdist(start, start)
    assert distances[1][0, 1] < before[0, 1]  # the same-task pair pulls together
    assert (distances[2][[0, 1], 2] > before[[0, 1], 2]).all()  # different-task pairs push apart


@pytest.mark.parametrize("pairs", ["window", "transition"])
def test_focal_loss_trains_the_encoder(pairs: str) -> None:
    th.manual_seed(0)
    encoder = FocalEncoder(OBS, ACT, history_len=4, latent_dim=4, net_arch=[16], pairs=pairs)
    windows, task_ids = th.randn(16, 4, 3), th.arange(16) % 2
    loss, logs = encoder.representation_loss(windows, task_ids)
    th.testing.assert_close(loss, 10.0 * logs["metric_loss"])
    loss.backward()
    assert all(p.grad is not None for p in encoder.parameters())


def test_bad_focal_arguments() -> None:
    with pytest.raises(ValueError, match="Unknown pairs 'task'"):
        FocalEncoder(OBS, ACT, pairs="task")
    with pytest.raises(ValueError, match="history_len must be at least 2"):
        FocalEncoder(OBS, ACT, history_len=1)
