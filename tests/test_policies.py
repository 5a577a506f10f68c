"""The policy's networks: the squashed Gaussian's log-probabilities and the fused twin critics."""

from __future__ import annotations

import torch as th
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from sb3_dora.dora.policies import EnsembleCritic, SquashedGaussianActor


def test_squashed_gaussian_log_prob_matches_torch() -> None:
    th.manual_seed(0)
    actor = SquashedGaussianActor(5, 3, [16])
    features = th.randn(7, 5)
    actions, log_prob = actor.sample(features, n=4)
    assert actions.shape == (4, 7, 3) and log_prob.shape == (4, 7)
    mean, std = actor.distribution(features)
    reference = TransformedDistribution(Normal(mean, std), [TanhTransform(cache_size=1)])
    clipped = actions.clamp(-1 + 1e-6, 1 - 1e-6)
    th.testing.assert_close(log_prob, reference.log_prob(clipped).sum(-1), atol=2e-3, rtol=1e-4)
    th.testing.assert_close(actor(features, deterministic=True), th.tanh(mean))


def test_fused_critics_are_independent_networks() -> None:
    th.manual_seed(0)
    critic = EnsembleCritic(6, [8, 8], n_critics=2)
    x = th.randn(10, 6)
    q = critic(x)
    assert q.shape == (2, 10)
    for k in range(2):  # member k alone, as a plain MLP with its own weights
        h = x
        layers = [m for m in critic.net if hasattr(m, "weight")]
        for i, layer in enumerate(layers):
            h = h @ layer.weight[k] + layer.bias[k]
            if i < len(layers) - 1:
                h = th.relu(h)
        th.testing.assert_close(q[k], h.squeeze(-1))
    assert not th.allclose(q[0], q[1])
