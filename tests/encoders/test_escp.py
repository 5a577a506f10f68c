"""Offline ESCP's RMDM loss: values worked out by hand on tiny batches, and what its gradients do."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_dora.encoders import EscpEncoder

OBS = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
ACT = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def _encoder(**kwargs) -> EscpEncoder:
    th.manual_seed(0)
    encoder = EscpEncoder(OBS, ACT, history_len=4, latent_dim=2, **kwargs)
    encoder.setup_tasks(3)
    return encoder


def test_consistency_is_the_std_around_the_moving_task_means() -> None:
    encoder = _encoder(tau=0.5)
    z = th.tensor([[0.1, 0.0], [0.3, 0.0], [-0.5, 0.2]])
    # First sight: the means are the batch means (0.2, 0) and (-0.5, 0.2); deviations -0.1, 0.1, 0 in one dim.
    th.testing.assert_close(encoder.consistency_loss(z, th.tensor([0, 0, 1])), th.tensor(math.sqrt(0.02 / 6)))
    # Then tau = 0.5: task 0's mean becomes 0.5 * 0.2 + 0.5 * 0.6 = 0.4, the deviation of 0.6 is 0.2.
    loss = encoder.consistency_loss(th.tensor([[0.6, 0.0]]), th.tensor([0]))
    th.testing.assert_close(encoder.task_means[0], th.tensor([0.4, 0.0]))
    th.testing.assert_close(loss, th.tensor(math.sqrt(0.04 / 2)))


@pytest.mark.parametrize("kernel", ["rbf", "rbf_element_wise"])
def test_diversity_is_minus_log_det_of_the_kernel(kernel: str) -> None:
    encoder = _encoder(kernel=kernel, rbf_radius=2.0, jitter=1e-3)
    z = th.tensor([[0.1, 0.0], [0.3, 0.0], [-0.5, 0.2]])
    task_ids = th.tensor([0, 0, 1])
    encoder.consistency_loss(z, task_ids)  # sees tasks 0 and 1
    # Means (0.2, 0) and (-0.5, 0.2): squared differences 0.49 and 0.04 per dimension.
    k01 = math.exp(-2.0 * 0.53) if kernel == "rbf" else 0.5 * (math.exp(-2.0 * 0.49) + math.exp(-2.0 * 0.04))
    expected = -math.log(1.001**2 - k01**2)
    th.testing.assert_close(encoder.diversity_loss(z, task_ids), th.tensor(expected, dtype=th.float32))
    # A batch of task 0 alone: task 1's stored mean joins the kernel as a row (the same matrix here).
    z0 = th.tensor([[0.1, 0.0], [0.3, 0.0]])
    th.testing.assert_close(encoder.diversity_loss(z0, th.tensor([0, 0])), th.tensor(expected, dtype=th.float32))


def test_diversity_masks_the_unseen_tasks_out_of_the_kernel() -> None:
    # 6 tasks, of which the batches show some: the loss over all tasks (unseen ones as identity rows) against
    # -log det of the kernel over the seen tasks alone, listed here one by one.
    th.manual_seed(1)
    encoder = EscpEncoder(OBS, ACT, history_len=4, latent_dim=2, rbf_radius=2.0)
    encoder.setup_tasks(6)
    for batch_tasks in ([1, 4, 4], [4, 2], [2]):
        task_ids = th.tensor(batch_tasks)
        z = th.randn(len(task_ids), 2)
        encoder.consistency_loss(z, task_ids)
        rows = []
        for task in range(6):
            if task in batch_tasks:
                rows.append(z[task_ids == task].mean(0))
            elif encoder.task_seen[task]:
                rows.append(encoder.task_means[task])
        y = th.stack(rows).double()
        expected = -th.logdet(encoder.kernel_matrix(y)).float()
        th.testing.assert_close(encoder.diversity_loss(z, task_ids), expected)


def test_diversity_is_off_while_the_clusters_are_loose() -> None:
    windows, task_ids = th.randn(12, 4, 5), th.arange(12) % 3
    loose = _encoder(consistency_threshold=0.0)  # L_con >= 0 always: diversity off
    loss, logs = loose.representation_loss(windows, task_ids)
    assert float(logs["diversity_on"]) == 0.0
    th.testing.assert_close(loss, 50.0 * logs["consistency_loss"])
    tight = _encoder(consistency_threshold=math.inf)
    loss, logs = tight.representation_loss(windows, task_ids)
    th.testing.assert_close(loss, 50.0 * logs["consistency_loss"] + 0.025 * logs["diversity_loss"])


def test_gradients_contract_tasks_and_spread_their_means() -> None:
    encoder = _encoder(kernel="rbf", rbf_radius=1.0, tau=0.0)
    task_ids = th.tensor([0, 0, 1, 1])
    z = th.nn.Parameter(th.tensor([[0.0, 0.0], [0.2, 0.0], [0.3, 0.1], [0.5, 0.1]]))
    optimizer = th.optim.SGD([z], lr=0.01)

    def spread_and_gap() -> tuple[float, float]:
        y = z.detach()
        return float((y[0] - y[1]).norm() + (y[2] - y[3]).norm()), float((y[:2].mean(0) - y[2:].mean(0)).norm())

    within, gap = spread_and_gap()
    encoder.consistency_loss(z, task_ids).backward()
    optimizer.step()
    assert spread_and_gap()[0] < within  # same-task z contract
    optimizer.zero_grad()
    within, gap = spread_and_gap()
    encoder.diversity_loss(z, task_ids).backward()
    optimizer.step()
    assert spread_and_gap()[1] > gap  # task means spread


def test_bad_escp_arguments() -> None:
    with pytest.raises(ValueError, match="Unknown kernel 'cosine'"):
        EscpEncoder(OBS, ACT, kernel="cosine")
    with pytest.raises(ValueError, match=r"tau must lie in \[0, 1\)"):
        EscpEncoder(OBS, ACT, tau=1.0)
    with pytest.raises(ValueError, match="Unknown token_activation 'tanh'"):
        EscpEncoder(OBS, ACT, token_activation="tanh")
    with pytest.raises(RuntimeError, match="setup_tasks"):
        EscpEncoder(OBS, ACT, history_len=4).representation_loss(th.zeros(2, 4, 5), th.zeros(2, dtype=th.long))
