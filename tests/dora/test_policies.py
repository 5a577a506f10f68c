"""The policy's networks: the squashed Gaussian's log-probabilities and the fused twin critics (and their fused
ReLU passes)."""

from __future__ import annotations

import pytest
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


def _critic_pass(critic: EnsembleCritic, x: th.Tensor, bfloat16: bool) -> list[th.Tensor]:
    """Q-values and every gradient of a weighted sum of them."""
    for p in [*critic.parameters(), x]:
        p.grad = None
    with th.autocast("cpu", dtype=th.bfloat16, enabled=bfloat16):
        q = critic(x)
    (q * th.arange(q.shape[-1], dtype=th.float32)).sum().backward()
    return [q.detach()] + [t.grad for t in [*critic.parameters(), x] if t.grad is not None]


@pytest.mark.parametrize("bfloat16", [False, True])
@pytest.mark.parametrize("grads", ["weights", "input", "both"])
def test_the_fused_relu_network_gives_the_layers_values_bit_for_bit(bfloat16: bool, grads: str) -> None:
    # The critic step (weights), the actor step (input, critics frozen), and both at once.
    th.manual_seed(0)
    critic = EnsembleCritic(7, [32, 32, 32], n_critics=3)
    x = th.randn(50, 7, requires_grad=grads != "weights")
    critic.requires_grad_(grads != "input")
    fused = _critic_pass(critic, x, bfloat16)
    critic.fused_relu = False  # the plain nn.Sequential of EnsembleLinear and nn.ReLU, through autograd
    plain = _critic_pass(critic, x, bfloat16)
    assert len(fused) == len(plain) == 1 + {"weights": 8, "input": 1, "both": 9}[grads]
    for ours, reference in zip(fused, plain, strict=True):
        assert ours.dtype == th.float32 and th.equal(ours, reference)


def test_the_fused_network_refuses_a_second_order_gradient() -> None:
    # EDAC's penalty needs one; it goes through the plain layers (critic.net), which give it.
    critic = EnsembleCritic(4, [8], n_critics=2)
    x = th.randn(5, 4, requires_grad=True)
    with pytest.raises(RuntimeError, match=r"first-order gradients only.*critic\.net"):
        th.autograd.grad(critic(x).sum(), x, create_graph=True)
    (grad,) = th.autograd.grad(critic.net(x.expand(2, -1, -1)).sum(), x, create_graph=True)
    grad.square().sum().backward()
    assert critic.net[0].weight.grad is not None
