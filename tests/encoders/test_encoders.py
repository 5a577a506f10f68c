"""DoraEncoder's losses: the exact Gaussian KL, the padding mask, the task means, the authors' variants."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from torch.distributions import Independent, Normal, kl_divergence

from sb3_dora.encoders import ContextEncoder, DoraEncoder

OBS = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
ACT = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def _encoder(**kwargs) -> DoraEncoder:
    th.manual_seed(0)
    encoder = DoraEncoder(OBS, ACT, history_len=4, latent_dim=2, **kwargs)
    encoder.setup_tasks(3)
    return encoder


def test_forward_is_the_last_prefix_and_is_bounded() -> None:
    encoder = _encoder()
    windows = th.randn(5, 4, 5)
    z = encoder(windows)
    assert z.shape == (5, 2) and bool((z.abs() < 1).all())
    th.testing.assert_close(z, encoder.prefix_means(windows)[:, -1])
    # The GRU starts from zero for each window: a window's z does not depend on the others in the batch.
    th.testing.assert_close(encoder(windows[2:3]), z[2:3])


def test_debias_loss_is_the_exact_kl_of_the_fixed_width_gaussians() -> None:
    encoder = _encoder(latent_std=0.3)
    windows = th.randn(6, 4, 5)
    prefixes = encoder.prefix_means(windows)
    expected = 0.0
    for t in range(1, 4):
        p = Independent(Normal(prefixes[:, t], 0.3), 1)
        q = Independent(Normal(prefixes[:, t - 1], 0.3), 1)
        expected = expected + kl_divergence(p, q)
    th.testing.assert_close(encoder.debias_loss(windows, prefixes), expected.mean())


def test_debias_loss_skips_all_padding_prefixes() -> None:
    encoder = _encoder()
    windows = th.randn(2, 4, 5)
    windows[0, :3] = 0.0  # an episode's first window: three padding tokens, one real token
    windows[1, :2] = 0.0  # two real tokens: only the last pair counts
    prefixes = encoder.prefix_means(windows)
    per_window = (prefixes[:, 1:] - prefixes[:, :-1]).square().sum(-1) / (2 * 0.5**2)
    expected = (0.0 + per_window[1, 2]) / 2
    th.testing.assert_close(encoder.debias_loss(windows, prefixes), expected)


def test_distortion_loss_and_task_means() -> None:
    encoder = _encoder(alpha=0.5, ema_lambda=0.25)
    z = th.tensor([[0.1, 0.0], [0.3, 0.0], [-0.5, 0.2]])
    task_ids = th.tensor([0, 0, 1])
    loss = encoder.distortion_loss(z, task_ids)
    # First sight of a task: its mean is the batch mean; task 2 is unseen and left out of the softmax.
    th.testing.assert_close(encoder.task_means[:2], th.tensor([[0.2, 0.0], [-0.5, 0.2]]))
    assert encoder.task_seen.tolist() == [True, True, False]
    logits = -th.cdist(z, encoder.task_means[:2]).square() / 0.5
    th.testing.assert_close(loss, th.nn.functional.cross_entropy(logits, task_ids))
    encoder.distortion_loss(th.tensor([[0.6, 0.0]]), th.tensor([0]))
    th.testing.assert_close(encoder.task_means[0], th.tensor([0.25 * 0.6 + 0.75 * 0.2, 0.0]))


def test_authors_debias_is_the_mean_square_of_the_later_prefixes() -> None:
    encoder = _encoder(authors_debias=True)
    prefixes = th.randn(3, 4, 2) * 0.5
    # Positions 2 and 3 (0-based) of a 4-token window, every window and latent dimension: 3 * 2 * 2 values.
    values = [float(prefixes[b, t, d]) ** 2 for b in range(3) for t in (2, 3) for d in range(2)]
    th.testing.assert_close(encoder.debias_loss(th.ones(3, 4, 5), prefixes), th.tensor(sum(values) / 12))
    tiny = th.full((1, 4, 2), 0.01, requires_grad=True)  # below the 0.004 floor: kept as a value, no gradient
    loss = encoder.debias_loss(th.ones(1, 4, 5), tiny)
    th.testing.assert_close(loss, th.tensor(1e-4))
    loss.backward()
    assert float(tiny.grad.abs().max()) == 0.0


def test_authors_distortion_by_hand() -> None:
    encoder = _encoder(authors_distortion=True, authors_radius=2.0, ema_lambda=0.5)

    def row_loss(distances: list[float], positive: float) -> float:
        logits = [-positive / 2.0] + [-d / 2.0 for d in distances]
        return -logits[0] + math.log(sum(math.exp(x) for x in logits))

    z = th.tensor([[0.1, 0.0], [0.3, 0.0], [-0.5, 0.2]])
    loss = encoder.distortion_loss(z, th.tensor([0, 0, 1]))
    # First sight: stored means = batch means (0.2, 0) and (-0.5, 0.2); task 2 unseen takes no part.
    near, far = math.sqrt(1e-6), math.sqrt(0.7**2 + 0.2**2 + 1e-6)
    th.testing.assert_close(loss, th.tensor((row_loss([near, far], near) + row_loss([far, near], near)) / 2))
    # Task 0 alone: its mean moves at the authors' rate 0.005 (not ema_lambda); task 1's stored mean is an extra
    # query and an extra row.
    loss = encoder.distortion_loss(th.tensor([[0.6, 0.0]]), th.tensor([0]))
    m0 = 0.995 * 0.2 + 0.005 * 0.6
    th.testing.assert_close(encoder.task_means[0], th.tensor([m0, 0.0]))
    d00 = math.sqrt((0.6 - m0) ** 2 + 1e-6)
    d01 = math.sqrt((-0.5 - m0) ** 2 + 0.2**2 + 1e-6)  # key 0 (stored task 0) against query 1 (stored task 1)
    d10 = math.sqrt(1.1**2 + 0.2**2 + 1e-6)  # key 1 against query 0 (the batch mean 0.6)
    expected = (row_loss([d00, d01], d00) + row_loss([d10, near], near)) / 2
    th.testing.assert_close(loss, th.tensor(expected))


def test_authors_distortion_masks_the_unseen_tasks_out() -> None:
    # 5 tasks, two never seen: the loss over all tasks against the rows and columns of the seen tasks alone.
    encoder = DoraEncoder(OBS, ACT, history_len=4, latent_dim=2, authors_distortion=True, authors_radius=2.0)
    encoder.setup_tasks(5)
    th.manual_seed(2)
    for batch_tasks in ([3, 0, 3], [0]):
        task_ids = th.tensor(batch_tasks)
        z = th.randn(len(task_ids), 2)
        before = encoder.task_means.clone()
        loss = encoder.distortion_loss(z, task_ids)
        seen = [t for t in range(5) if encoder.task_seen[t]]
        assert seen == [0, 3]
        means = encoder.task_means
        queries = {t: z[task_ids == t].mean(0) if t in batch_tasks else means[t] for t in seen}
        rows = []
        for i in seen:
            d = {j: float(((queries[j] - means[i]).square().sum() + 1e-6).sqrt()) for j in seen}
            logits = [-d[i] / 2.0] + [-d[j] / 2.0 for j in seen]
            rows.append(-logits[0] + math.log(sum(math.exp(x) for x in logits)))
        th.testing.assert_close(loss, th.tensor(sum(rows) / len(rows)))
        assert th.equal(encoder.task_means[[1, 2, 4]], before[[1, 2, 4]])


@pytest.mark.smoke
def test_leaky_relu_token_layer() -> None:
    assert isinstance(_encoder(token_activation="leaky_relu").token_layer[1], th.nn.LeakyReLU)
    assert isinstance(_encoder().token_layer[1], th.nn.ReLU)


def test_total_loss_trains_and_authors_variants_differ() -> None:
    windows, task_ids = th.randn(16, 4, 5), th.randint(0, 3, (16,))
    paper, logs = _encoder(beta=0.5).representation_loss(windows, task_ids)
    th.testing.assert_close(paper, logs["distortion_loss"] + 0.5 * logs["debias_loss"])
    paper.backward()
    authors, _ = _encoder(beta=0.5, authors_distortion=True, authors_debias=True).representation_loss(windows, task_ids)
    assert not th.isclose(paper.detach(), authors.detach())


def test_without_the_distortion_loss_only_the_debias_loss_trains_the_encoder() -> None:
    windows, task_ids = th.randn(16, 4, 5), th.randint(0, 3, (16,))
    encoder = _encoder(beta=0.5, distortion_weight=0.0)
    loss, logs = encoder.representation_loss(windows, task_ids)
    assert logs["distortion_loss"] > 0  # still computed and logged
    th.testing.assert_close(loss, 0.5 * logs["debias_loss"])
    loss.backward()
    debias_only = _encoder(beta=0.5)
    debias_only.debias_loss(windows, debias_only.prefix_means(windows)).mul(0.5).backward()
    for ours, theirs in zip(encoder.parameters(), debias_only.parameters(), strict=True):
        th.testing.assert_close(ours.grad, theirs.grad)
    # The task means still follow the batches, as with the loss on.
    with_loss = _encoder(beta=0.5)
    with_loss.representation_loss(windows, task_ids)
    th.testing.assert_close(encoder.task_means, with_loss.task_means)
    assert bool(encoder.task_seen[task_ids].all())
    with pytest.raises(ValueError, match="distortion_weight must be non-negative"):
        DoraEncoder(OBS, ACT, distortion_weight=-1.0)


def test_bad_encoder_input() -> None:
    encoder = _encoder()
    with pytest.raises(ValueError, match=r"Windows must have shape \(batch, 4, 5\)"):
        encoder(th.zeros(2, 8, 5))
    with pytest.raises(RuntimeError, match="setup_tasks"):
        DoraEncoder(OBS, ACT).representation_loss(th.zeros(2, 8, 5), th.zeros(2, dtype=th.long))
    with pytest.raises(ValueError, match="alpha must be positive"):
        DoraEncoder(OBS, ACT, alpha=0.0)
    with pytest.raises(ValueError, match=r"ema_lambda must lie in \(0, 1\]"):
        DoraEncoder(OBS, ACT, ema_lambda=1.5)
    with pytest.raises(TypeError):
        ContextEncoder(OBS, ACT)  # abstract
