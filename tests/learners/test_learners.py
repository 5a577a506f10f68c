"""The offline learners: their losses by hand on tiny inputs, and each one training, saving and loading."""

from __future__ import annotations

import ast
import copy
import json
import math
import warnings
import zipfile
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from conftest import TINY_DORA, tiny_dora

import sb3_dora
from sb3_dora import DORA
from sb3_dora.dora.policies import EnsembleCritic
from sb3_dora.learners import (
    CQL,
    Batch,
    LearnerActor,
    LearnerHost,
    LearnerPolicy,
    inherited_learner_kwargs,
    make_learner,
    upgrade_learner_arguments,
)
from sb3_dora.learners.base import polyak_update
from sb3_dora.learners.cql import cql_penalty, sampled_actions
from sb3_dora.learners.dynamics import GaussianEnsemble
from sb3_dora.learners.edac import diversity_penalty

# ------------------------------------------------------------------------------------------------ by hand


def test_edac_diversity_penalty_of_a_linear_ensemble() -> None:
    # Q_k(s, a) = 5 s + w_k . a + b_k: the action-gradients are w_1 = (1, 0), w_2 = (0, 1), w_3 = (2, 2), whose
    # unit vectors have the cosines 0 (1, 2), 1/sqrt2 (1, 3) and 1/sqrt2 (2, 3). The sum over i != j counts each
    # pair twice: 2 * sqrt2 for every transition; over N - 1 = 2 critics: sqrt2.
    critic = EnsembleCritic(in_dim=3, net_arch=[], n_critics=3)
    layer = critic.net[-1]
    with th.no_grad():
        layer.weight.copy_(th.tensor([[[5.0], [1.0], [0.0]], [[5.0], [0.0], [1.0]], [[5.0], [2.0], [2.0]]]))
        layer.bias.copy_(th.tensor([0.0, 1.0, 2.0]).view(3, 1, 1))
    states = th.tensor([[1.0], [-2.0]])
    actions = th.tensor([[0.5, -1.0], [0.0, 0.0]])
    penalty, q = diversity_penalty(critic.net, states, actions)
    assert float(penalty.detach()) == pytest.approx(math.sqrt(2), rel=1e-6)
    # Q of the same pass: 5 + 0.5 + 0 = 5.5, 5 - 1 + 1 = 5, 5 + 1 - 2 + 2 = 6; and -10, -9, -8 for s = -2, a = 0.
    assert q.detach().tolist() == [[5.5, -10.0], [5.0, -9.0], [6.0, -8.0]]
    # Differentiable: the penalty's gradient moves the critics' action weights, not their state weight.
    penalty.backward()
    assert layer.weight.grad[:, 1:].abs().sum() > 0 and float(layer.weight.grad[:, 0].abs().sum()) == 0.0


def test_edac_identical_critics_have_the_largest_penalty() -> None:
    # N identical gradients: every cosine is 1, N (N - 1) pairs over N - 1 = N.
    critic = EnsembleCritic(in_dim=3, net_arch=[], n_critics=4)
    with th.no_grad():
        critic.net[-1].weight.copy_(th.tensor([[0.3], [1.0], [-2.0]]).expand(4, 3, 1))
    penalty, _ = diversity_penalty(critic.net, th.zeros(5, 1), th.rand(5, 2))
    assert float(penalty.detach()) == pytest.approx(4.0, rel=1e-6)


def test_cql_penalty_by_hand() -> None:
    # One critic, one state, one action per kind (random, pi(s), pi(s')), Q(s, a_data) = 1.
    # (Q - log density): 2 - log 0.5, 0 + 1, 1 - 0, so logsumexp = log(2 e^2 + e + e) and the penalty is that - 1.
    q_all = th.tensor([[[1.0], [2.0], [0.0], [1.0]]])  # (critics, 1 + 3n, B)
    log_density = th.tensor([[math.log(0.5)], [-1.0], [0.0]])
    penalty, q_data = cql_penalty(q_all, log_density, n_act=1)
    assert float(penalty[0]) == pytest.approx(math.log(2 * math.e**2 + 2 * math.e) - 1, rel=1e-6)
    assert q_data.tolist() == [[1.0]]
    # Temperature T: T * logsumexp(x / T) - Q_data, x as above.
    penalty, _ = cql_penalty(q_all, log_density, n_act=1, temperature=2.0)
    expected = 2 * math.log(math.exp((2 - math.log(0.5)) / 2) + 2 * math.exp(0.5)) - 1
    assert float(penalty[0]) == pytest.approx(expected, rel=1e-6)


def test_cql_penalty_over_all_actions_and_the_authors_variant() -> None:
    # n = 2 per kind, log densities 0: random (0, 1), pi(s) (1, 0), pi(s') (0, 0), Q(s, a_data) = 0.
    q_all = th.tensor([[0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]]).unsqueeze(-1)
    zeros = th.zeros(6, 1)
    ours, _ = cql_penalty(q_all, zeros, n_act=2)
    assert float(ours[0]) == pytest.approx(math.log(4 + 2 * math.e), rel=1e-6)  # over all 6 actions
    # The authors': over the 3 kinds for each sample index (log(1 + e + 1) for both), then the mean.
    authors, _ = cql_penalty(q_all, zeros, n_act=2, authors_logsumexp=True)
    assert float(authors[0]) == pytest.approx(math.log(2 + math.e), rel=1e-6)


def test_polyak_update_by_hand() -> None:
    # target <- (1 - tau) target + tau param, tau = 0.25: (0, 4) -> 0.75 * (0, 4) + 0.25 * (2, -4) = (0.5, 2).
    params = [th.tensor([2.0, -4.0]), th.tensor([[1.0]])]
    targets = [th.tensor([0.0, 4.0]), th.tensor([[3.0]])]
    polyak_update(params, targets, 0.25)
    assert targets[0].tolist() == [0.5, 2.0] and targets[1].tolist() == [[2.5]]
    assert params[0].tolist() == [2.0, -4.0]  # the source is left alone
    with pytest.raises(ValueError, match="2 parameters against 1 target"):
        polyak_update(params, targets[:1], 0.25)


def softplus(x: float) -> float:
    return math.log1p(math.exp(x))


def test_the_dynamics_loss_by_hand() -> None:
    # One linear layer per member (no hidden layer), one input, one output: mean and raw log-variance per member.
    ensemble = GaussianEnsemble(1, 1, n_members=2, n_elites=1, hidden=(), weight_decays=(0.5,))
    with th.no_grad():
        ensemble.layers[0].weight.copy_(th.tensor([[[0.5, 0.0]], [[0.0, 0.0]]]))
        ensemble.layers[0].bias.copy_(th.tensor([[[0.0, 0.0]], [[1.0, -1.0]]]))
    inputs = th.tensor([[1.0], [2.0]]).expand(2, -1, -1)
    targets = th.tensor([[1.0], [0.0]]).expand(2, -1, -1)

    def bounded(raw: float) -> float:  # max 0.5, min -10 (the initial bounds)
        upper = 0.5 - softplus(0.5 - raw)
        return -10.0 + softplus(upper + 10.0)

    # Member 0: means 0.5 and 1.0 against targets 1 and 0 (squared errors 0.25, 1), raw log-variance 0.
    # Member 1: means 1 and 1 (squared errors 0, 1), raw log-variance -1.
    l0, l1 = bounded(0.0), bounded(-1.0)
    nll = (0.25 + 1.0) / 2 * math.exp(-l0) + l0 + (0.0 + 1.0) / 2 * math.exp(-l1) + l1
    bounds = 0.01 * (0.5 - (-10.0))
    # The weight decay (0.5 here) is not in the loss: the optimizer applies it (next test).
    assert float(ensemble.loss(inputs, targets).detach()) == pytest.approx(nll + bounds, rel=1e-6)


def test_the_dynamics_weight_decay_is_adams_on_each_layers_weight() -> None:
    # Adam's first step moves each parameter by lr against the sign of its gradient plus decay * parameter. All
    # weights are 1 and their gradients -decay/2 or -3 decay/2, so a weight moves by -lr or +lr exactly when
    # its own layer's decay is applied; the biases and log-variance bounds (gradient 0, no decay) stay.
    ensemble = GaussianEnsemble(2, 1, n_members=2, n_elites=1, hidden=(3,), weight_decays=(0.1, 0.3))
    optimizer = ensemble.optimizer(lr=0.01)
    before = {name: p.detach().clone() for name, p in ensemble.named_parameters()}
    expected = {}
    for layer, decay in zip(ensemble.layers, (0.1, 0.3), strict=True):
        with th.no_grad():
            layer.weight.fill_(1.0)
        halves = th.arange(layer.weight.numel()).view_as(layer.weight) % 2 == 0
        layer.weight.grad = th.where(halves, -0.5 * decay, -1.5 * decay)
        expected[layer.weight] = th.where(halves, 1.0 - 0.01, 1.0 + 0.01)
    for p in ensemble.parameters():
        if p.grad is None:
            p.grad = th.zeros_like(p)
    optimizer.step()
    for name, p in ensemble.named_parameters():
        want = expected.get(p, before[name])
        th.testing.assert_close(p.detach(), want, rtol=0, atol=1e-6, msg=name)


def test_the_penalty_samples_share_one_actor_pass_and_draw_independently(random_collected: Path) -> None:
    # s and s' the same state: one pass gives both their Gaussians, and the 2n + 1 draws at it still differ.
    model = DORA(dataset=random_collected, **{**TINY_DORA, "encoder_steps": 0})
    features, act_dim, n = th.randn(4, model.policy.obs_dim + model.latent_dim), model.policy.act_dim, 3
    batch = Batch(features, features, features, features, th.zeros(4, act_dim), th.zeros(4), th.ones(4))
    actions, log_density, next_actions = sampled_actions(model, batch, n)
    assert actions.shape == (3 * n, 4, act_dim) and log_density.shape == (3 * n, 4)
    assert next_actions.shape == (4, act_dim)
    assert th.equal(log_density[:n], th.full((n, 4), act_dim * math.log(0.5)))  # uniform on [-1, 1]^|A|
    policy_draws = th.cat([actions[n:], next_actions.unsqueeze(0)])  # 2n + 1 draws of pi at the same state
    assert len({tuple(draw.flatten().tolist()) for draw in policy_draws}) == 2 * n + 1
    # Each draw's log-density is the actor's own log-probability of it.
    mean, std = model.policy.actor.distribution(features)
    pre_tanh = th.atanh(actions[n:].clamp(-1 + 1e-6, 1 - 1e-6))
    gaussian = th.distributions.Normal(mean, std).log_prob(pre_tanh).sum(-1)
    log_det = th.log(1 - actions[n:].square() + 1e-6).sum(-1)
    th.testing.assert_close(log_density[n:], gaussian - log_det, atol=5e-3, rtol=1e-3)


# ---------------------------------------------------------------------------------------- training, errors


def test_edac_trains_saves_and_loads(random_collected: Path, tmp_path: Path) -> None:
    model = DORA(dataset=random_collected, **tiny_dora("edac", dict(n_critics=5, eta=1.0), encoder_steps=20))
    critic_layers = [m for m in model.policy.critic.net if hasattr(m, "weight")]
    assert model.policy.n_critics == 5 and critic_layers[0].weight.shape[0] == 5
    assert bool((critic_layers[0].bias == 0.1).all()) and float(critic_layers[-1].weight.detach().abs().max()) <= 3e-3
    logs = []
    model._accumulate = lambda step_logs: logs.append(step_logs)  # the steps' own logs, before any sum
    model.learn(10)
    logs = logs[20:]  # after the encoder's 20 steps
    assert len(logs) == 10 and all(math.isfinite(float(v)) for step in logs for v in step.values())
    assert {"diversity_penalty", "td_loss", "critic_loss", "actor_loss"} <= set(logs[0])
    assert all(float(step["ent_coef"]) <= 1.0 for step in logs)
    del model._accumulate  # the test's own function: a saved lambda would be refused by the loader
    model.save(tmp_path / "edac.zip")
    loaded = DORA.load(tmp_path / "edac.zip")
    assert loaded.learner == "edac" and loaded.learner_kwargs == {"n_critics": 5, "eta": 1.0}
    assert loaded.policy.n_critics == 5
    obs = np.zeros((1, *model.observation_space.shape), dtype=np.float32)
    assert np.array_equal(model.predict(obs)[0], loaded.predict(obs)[0])
    state, loaded_state = model.policy.state_dict(), loaded.policy.state_dict()
    assert all(th.equal(state[k], loaded_state[k]) for k in state)


def test_bad_learners_and_their_kwargs_are_named(random_collected: Path) -> None:
    with pytest.raises(ValueError, match=r"Unknown learner 'iql': use one of cql, edac"):
        DORA(dataset=random_collected, learner="iql")
    with pytest.raises(ValueError, match=r"unknown learner_kwargs \['etta'\]: it takes n_critics, eta"):
        DORA(dataset=random_collected, learner="edac", learner_kwargs={"etta": 1})
    with pytest.raises(ValueError, match=r"'cql' got unknown learner_kwargs \['eta'\]: it takes cql_weight, cql_tem"):
        make_learner("cql", {"eta": 1.0})
    with pytest.raises(ValueError, match=r"learner_kwargs cql_n_actions=0: cql_n_actions must be an integer >= 1"):
        make_learner("combo", {"cql_n_actions": 0})
    with pytest.raises(ValueError, match=r"learner_kwargs cql_temperature=0.0: cql_temperature must be a number > 0"):
        make_learner("cql", {"cql_temperature": 0.0})
    with pytest.raises(ValueError, match="at least 2 critics"):
        make_learner("edac", {"n_critics": 1})
    with pytest.raises(ValueError, match=r"policy_kwargs n_critics=2 contradicts learner 'edac'"):
        DORA(dataset=random_collected, learner="edac", policy_kwargs=dict(n_critics=2))


# -------------------------------------------------------------------------------------------------- COMBO


@pytest.mark.parametrize("bfloat16", [False, True])
def test_the_dynamics_ensemble_fits_a_linear_system(bfloat16: bool) -> None:
    # Delta s = A s + B a, r = c . s, no noise: the elites' mean prediction must be close to the truth, also with
    # the training loss's forward pass in bfloat16 (COMBO with precision="bfloat16").
    gen = np.random.default_rng(0)
    s, a = gen.normal(size=(3000, 3)), gen.uniform(-1, 1, size=(3000, 2))
    A, B, c = gen.normal(size=(3, 3)) * 0.3, gen.normal(size=(2, 3)) * 0.3, gen.normal(size=3)
    delta, r = s @ A + a @ B, s @ c
    inputs = th.as_tensor(np.concatenate([s, a], axis=1), dtype=th.float32)
    targets = th.as_tensor(np.concatenate([delta, r[:, None]], axis=1), dtype=th.float32)
    th.manual_seed(0)
    ensemble = GaussianEnsemble(5, 4, n_members=3, n_elites=2, hidden=(64, 64), weight_decays=(0.0, 0.0, 0.0))
    autocast = partial(th.autocast, "cpu", dtype=th.bfloat16, enabled=bfloat16)
    result = ensemble.fit(inputs, targets, np.random.default_rng(1), batch_size=128, max_epochs=60, autocast=autocast)
    assert bool(ensemble.trained) and len(set(ensemble.elites.tolist())) == 2
    assert result["holdout_mse"] < 0.02 * float(targets.var(dim=0).mean())  # the targets' variance is about 1
    test = th.as_tensor(np.concatenate([gen.normal(size=(200, 3)), gen.uniform(-1, 1, (200, 2))], 1), dtype=th.float32)
    truth = th.cat(
        [
            test[:, :3] @ th.as_tensor(A, dtype=th.float32) + test[:, 3:] @ th.as_tensor(B, dtype=th.float32),
            (test[:, :3] @ th.as_tensor(c, dtype=th.float32))[:, None],
        ],
        dim=1,
    )
    mean = ensemble(test)[0][ensemble.elites].mean(dim=0)
    assert float((mean - truth).square().mean().detach()) < 0.05


class _Stop(Exception):
    pass


@pytest.mark.parametrize("steps_before", [2, 4, 6])  # inside epoch 1, its last batch, inside epoch 2
def test_a_dynamics_fit_resumed_after_any_step_ends_as_one_never_interrupted(steps_before: int) -> None:
    gen = th.Generator().manual_seed(0)
    inputs = th.randn(300, 5, generator=gen)
    targets = th.tanh(inputs @ th.randn(5, 4, generator=gen)) + 0.01 * th.randn(300, 4, generator=gen)

    def ensemble() -> GaussianEnsemble:
        th.manual_seed(0)
        return GaussianEnsemble(5, 4, n_members=3, n_elites=2, hidden=(16, 16), weight_decays=(1e-4, 1e-4, 1e-4))

    fit = partial(GaussianEnsemble.fit, batch_size=64, max_epochs=4, patience=2)  # 240 training rows: 4 batches
    reference, reference_rng = ensemble(), np.random.default_rng(1)
    reference_result = fit(reference, inputs, targets, reference_rng)

    interrupted, rng, steps, saved = ensemble(), np.random.default_rng(1), [], {}

    def after_step(where: str) -> None:  # what a checkpoint carries: weights, rng, the fit's progress
        steps.append(where)
        if len(steps) == steps_before:
            saved.update(
                copy.deepcopy(
                    {
                        "progress": interrupted.fit_progress(),
                        "weights": interrupted.state_dict(),
                        "rng": rng.bit_generator.state,
                    }
                )
            )
            raise _Stop

    with pytest.raises(_Stop):
        fit(interrupted, inputs, targets, rng, after_step=after_step)
    assert (
        steps[-1]
        == {2: "dynamics epoch 1, batch 2", 4: "dynamics epoch 1, batch 4", 6: "dynamics epoch 2, batch 2"}[
            steps_before
        ]
    )
    assert interrupted.fit_progress() is None  # only while after_step runs

    resumed, resumed_rng = ensemble(), np.random.default_rng(12345)
    resumed.load_state_dict(saved["weights"])
    resumed_rng.bit_generator.state = saved["rng"]
    assert fit(resumed, inputs, targets, resumed_rng, resume=saved["progress"]) == reference_result
    different = [k for k, v in reference.state_dict().items() if not th.equal(v, resumed.state_dict()[k])]
    assert not different
    assert resumed_rng.bit_generator.state == reference_rng.bit_generator.state  # the draws after it, too


def test_a_dynamics_sample_is_the_full_ensembles_sample_with_the_same_draws() -> None:
    th.manual_seed(0)
    ensemble = GaussianEnsemble(6, 4, n_members=5, n_elites=3, hidden=(16, 16), weight_decays=(0.0, 0.0, 0.0))
    ensemble.input_mean.normal_()
    ensemble.input_std.uniform_(0.5, 2.0)
    ensemble.elites.copy_(th.tensor([4, 0, 2]))
    inputs = th.randn(500, 6)
    sample = ensemble.sample(inputs, th.Generator().manual_seed(3))
    # By hand: every member's Gaussian, then the draws in the same order: noise for every member, then each
    # input's elite.
    generator = th.Generator().manual_seed(3)
    with th.no_grad():
        mean, logvar = ensemble(inputs)
    noise = th.randn(mean.shape, generator=generator)
    members = ensemble.elites[th.randint(3, (500,), generator=generator)]
    assert set(members.tolist()) == {0, 2, 4}
    rows = th.arange(500)
    assert th.equal(sample, mean[members, rows] + noise[members, rows] * th.exp(0.5 * logvar[members, rows]))


def test_under_autocast_the_dynamics_output_layer_stays_float32() -> None:
    ensemble = GaussianEnsemble(3, 2, n_members=2, n_elites=1, hidden=(8,), weight_decays=(0.0, 0.0))
    with th.no_grad():
        ensemble.layers[-1].weight.zero_()
        ensemble.layers[-1].bias.fill_(1 + 2**-12)  # not a bfloat16 (8 bits of mantissa): rounds to 1.0 there
    with th.autocast("cpu", dtype=th.bfloat16):
        mean, _ = ensemble(th.randn(4, 3))
        sampled_mean, _ = ensemble._members_forward(th.randn(4, 3), th.tensor([0, 1, 1, 0]))
    assert mean.dtype == sampled_mean.dtype == th.float32
    assert (mean == 1 + 2**-12).all() and (sampled_mean == 1 + 2**-12).all()


@pytest.fixture(scope="module")
def combo_model(random_collected: Path) -> DORA:
    combo = dict(rollout_batch_size=64, rollout_length=3, rollout_freq=5, dynamics_hidden=[16], dynamics_max_epochs=3)
    model = DORA(dataset=random_collected, **tiny_dora("combo", combo, encoder_steps=10))
    model.learn(6)
    return model


def test_rollouts_hold_z_and_stop_at_the_termination_function(combo_model: DORA) -> None:
    learner = combo_model._learner
    labels = combo_model._labels
    # Never terminating: every start state rolls for rollout_length steps, z and the critics' z held.
    learner._termination = lambda next_obs: th.zeros(len(next_obs), dtype=th.bool)
    learner._buffer, learner._buffer_size, learner._buffer_next = None, 0, 0
    assert learner.rollout(combo_model, labels) == 64 * 3
    buffer = learner._buffer
    steps = [slice(64 * k, 64 * (k + 1)) for k in range(3)]
    assert th.equal(buffer["observations"][steps[1]], buffer["next_observations"][steps[0]])
    assert th.equal(buffer["z"][steps[2]], buffer["z"][steps[0]]) and not buffer["terminated"][: 64 * 3].any()
    # Terminating where the first coordinate of s' is positive: those rollouts stop there.
    learner._termination = lambda next_obs: next_obs[:, 0] > 0
    learner._buffer, learner._buffer_size, learner._buffer_next = None, 0, 0
    added = learner.rollout(combo_model, labels)
    buffer = learner._buffer
    first = buffer["terminated"][:64].bool()
    assert bool(th.equal(first, buffer["next_observations"][:64, 0] > 0)) and 0 < int(first.sum()) < 64
    survivors = int((~first).sum())
    assert th.equal(buffer["observations"][64 : 64 + survivors], buffer["next_observations"][:64][~first])
    assert added <= 64 + survivors * 2


def test_combo_trains_saves_and_resumes_without_retraining_its_dynamics(
    combo_model: DORA, random_collected: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert combo_model.num_timesteps == 6 and bool(combo_model.dynamics.trained)
    assert combo_model._learner._buffer_size > 0
    combo_model.save(tmp_path / "combo.zip")
    loaded = DORA.load(tmp_path / "combo.zip", dataset=random_collected)
    saved, restored = combo_model.dynamics.state_dict(), loaded.dynamics.state_dict()
    assert all(th.equal(saved[k], restored[k]) for k in saved)
    obs = np.zeros((1, *combo_model.observation_space.shape), dtype=np.float32)
    assert np.array_equal(combo_model.predict(obs)[0], loaded.predict(obs)[0])

    def no_refit(*args, **kwargs):
        raise AssertionError("the dynamics were trained again")

    monkeypatch.setattr(GaussianEnsemble, "fit", no_refit)
    loaded.learn(3, reset_num_timesteps=False)
    assert loaded.num_timesteps == 9 and loaded._learner._buffer_size > 0  # refilled by a rollout


def test_a_cql_update_by_hand_on_constant_critics(random_collected: Path) -> None:
    # Critics that ignore their input (weights 0): Q_1 = 1, Q_2 = 2; target critics Q'_1 = 0.5, Q'_2 = 3.
    # Two transitions, r = (1, 0), the second terminal, gamma 0.9: y = (1 + 0.9 * min(0.5, 3), 0) = (1.45, 0).
    # TD loss: mean((1 - y)^2) + mean((2 - y)^2) = (0.2025 + 1) / 2 + (0.3025 + 4) / 2 = 2.7525.
    # The CQL term T logsumexp_a (Q - log d) / T - Q(a_data) does not depend on a constant Q, so the biases'
    # gradients are the TD loss's alone: 2 mean(Q_k - y) = 0.55 and 2.55; Adam's first step moves each by -lr.
    kwargs = {**TINY_DORA, "encoder_steps": 0, "gamma": 0.9, "policy_kwargs": dict(net_arch=[])}
    model = DORA(dataset=random_collected, **kwargs)
    critic, target = model.policy.critic.net[-1], model.policy.critic_target.net[-1]
    with th.no_grad():
        for layer, biases in ((critic, (1.0, 2.0)), (target, (0.5, 3.0))):
            layer.weight.zero_()
            layer.bias.copy_(th.tensor(biases).view(2, 1, 1))
    obs_dim, latent, act_dim = model.policy.obs_dim, model.latent_dim, model.policy.act_dim
    features = th.zeros(2, obs_dim + latent)
    batch = Batch(
        actor_in=features,
        next_actor_in=features,
        critic_in=features,
        next_critic_in=features,
        actions=th.zeros(2, act_dim),
        rewards=th.tensor([1.0, 0.0]),
        not_done=th.tensor([1.0, 0.0]),
    )
    logs = CQL().update(model, batch)
    assert float(logs["td_loss"]) == pytest.approx(2.7525, rel=1e-6)
    assert float(logs["q_data"]) == pytest.approx(1.5, rel=1e-6)
    assert critic.bias.grad.flatten().tolist() == pytest.approx([0.55, 2.55], rel=1e-5)
    lr, tau = model.critic_lr, model.tau
    assert critic.bias.detach().flatten().tolist() == pytest.approx([1.0 - lr, 2.0 - lr], rel=1e-6)
    expected_target = [(1 - tau) * 0.5 + tau * (1.0 - lr), (1 - tau) * 3.0 + tau * (2.0 - lr)]
    assert target.bias.detach().flatten().tolist() == pytest.approx(expected_target, rel=1e-6)


@pytest.mark.parametrize(
    ("learner", "learner_kwargs"),
    [
        ("edac", dict(n_critics=3)),
        ("combo", dict(rollout_batch_size=32, rollout_length=2, dynamics_hidden=[16], dynamics_max_epochs=2)),
    ],
)
@pytest.mark.smoke
def test_the_learners_train_in_bfloat16_and_save_float32(
    learner: str, learner_kwargs: dict, random_collected: Path, tmp_path: Path
) -> None:
    kwargs = dict(encoder_steps=5, precision="bfloat16", policy_kwargs=dict(net_arch=[16]))
    model = DORA(dataset=random_collected, **tiny_dora(learner, learner_kwargs, **kwargs))
    logs = []
    model._accumulate = lambda step_logs: logs.append(step_logs)
    model.learn(5)
    assert all(math.isfinite(float(v)) for step in logs[5:] for v in step.values()) and len(logs) == 10
    del model._accumulate  # the test's own function: a saved lambda would be refused by the loader
    model.save(tmp_path / "m.zip")
    loaded = DORA.load(tmp_path / "m.zip")
    assert {p.dtype for p in loaded.policy.parameters()} == {th.float32}
    assert np.isfinite(loaded.predict(np.zeros(9, dtype=np.float32))[0]).all()


# ------------------------------------------------------------------------------- standing alone: LearnerHost


def _module_file(name: str) -> Path | None:
    path = Path(sb3_dora.__file__).parent.parent.joinpath(*name.split("."))
    for candidate in (path.with_suffix(".py"), path / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _package_imports(path: Path, module: str) -> set[str]:
    """The sb3_dora modules that one file imports, anywhere in it (TYPE_CHECKING blocks and functions too)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package, up level - 1
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, *([node.module] if node.module else [])])
            for alias in node.names:  # `from sb3_dora import kernels` imports the module sb3_dora.kernels
                found.add(f"{base}.{alias.name}" if _module_file(f"{base}.{alias.name}") else base)
    # Importing a.b.c runs the __init__ of a.b first (but the root's: importing any module of it runs that).
    return {
        ".".join(name.split(".")[:i])
        for name in found
        if name.split(".")[0] == "sb3_dora"
        for i in range(1 if name == "sb3_dora" else 2, name.count(".") + 2)
    }


def test_no_learner_module_imports_the_algorithm_that_hosts_it() -> None:
    # The import graph from every module of sb3_dora.learners, followed through the package's modules it reaches:
    # neither sb3_dora.dora (which imports the learners) nor the package's root (which imports DORA) is in it.
    learners = Path(sb3_dora.__file__).parent / "learners"
    todo = [f"sb3_dora.learners.{p.stem}".removesuffix(".__init__") for p in sorted(learners.glob("*.py"))]
    seen: dict[str, set[str]] = {}
    while todo:
        module = todo.pop()
        if module in seen or (path := _module_file(module)) is None:
            continue
        seen[module] = _package_imports(path, module)
        todo += sorted(seen[module] - {"sb3_dora"})
    assert "sb3_dora.learners.dynamics" in seen and "sb3_dora.offline" in seen  # the graph was followed
    bad = {
        m: sorted(i for i in imported if i == "sb3_dora" or i.startswith("sb3_dora.dora"))
        for m, imported in seen.items()
    }
    assert not {m: i for m, i in bad.items() if i}, "modules reached from the learners that import sb3_dora.dora"


def _members(protocol: type) -> list[str]:
    return [name for name in vars(protocol) if not name.startswith("_")]


class _Only:
    """``target`` seen through ``names`` only: any other attribute read, and any attribute set, fails by name."""

    def __init__(self, target: Any, names: list[str], what: str, wrap: dict[str, Any] | None = None) -> None:
        object.__setattr__(self, "_target", target)
        object.__setattr__(self, "_names", names)
        object.__setattr__(self, "_what", what)
        object.__setattr__(self, "_wrap", wrap or {})

    def __getattr__(self, name: str) -> Any:
        if name not in self._names:
            raise AttributeError(f"a learner read {self._what}.{name}, which {self._what}'s protocol does not name")
        value = getattr(self._target, name)
        return self._wrap[name](value) if name in self._wrap else value

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"a learner set {self._what}.{name}: the host's attributes are not the learner's to set")

    def __len__(self) -> int:
        return len(self._target)


def test_dora_is_a_learner_host_with_public_names_only(random_collected: Path) -> None:
    model = DORA(dataset=random_collected, **{**TINY_DORA, "encoder_steps": 0})
    assert all(not name.startswith("_") for name in _members(LearnerHost))
    for protocol, target in ((LearnerHost, model), (LearnerPolicy, model.policy), (LearnerActor, model.policy.actor)):
        # On the class (a property such as SB3's logger, which reads an attribute set at the first learn) or on the
        # object (an attribute, a torch submodule).
        missing = [name for name in _members(protocol) if not (hasattr(type(target), name) or hasattr(target, name))]
        assert not missing, f"{type(target).__name__} lacks {protocol.__name__}'s {missing}"
    # The public names give what the private attributes store (saved models keep the private ones).
    assert model.rng is model._rng and model.resolved_target_entropy == model._target_entropy == -1.0
    assert model.critics() == (model.policy.critic, model.policy.critic_target)
    model._learner_setup_state = {"epoch": 1}
    assert model.pop_learner_setup_state() == {"epoch": 1} and model.pop_learner_setup_state() is None


@pytest.mark.parametrize(
    ("learner", "learner_kwargs"),
    [
        ("cql", dict(cql_n_actions=2)),
        ("edac", dict(n_critics=3)),
        (
            "combo",
            dict(rollout_batch_size=16, rollout_length=2, rollout_freq=2, dynamics_hidden=[8], dynamics_max_epochs=1),
        ),
    ],
)
def test_the_learners_use_only_what_learner_host_names(
    learner: str, learner_kwargs: dict, random_collected: Path
) -> None:
    # Each learner's whole life (its networks' initialisation, its setup, its steps) through a host that has only
    # the protocol's names, the policy and the actor only theirs.
    model = DORA(
        dataset=random_collected,
        learner=learner,
        learner_kwargs=learner_kwargs,
        encoder_steps=0,
        batch_size=16,
        policy_kwargs=dict(net_arch=[8]),
        seed=0,
        device="cpu",
    )
    model.train_encoder(0)
    labels = model._label_transitions()
    actor = partial(_Only, names=_members(LearnerActor), what="host.policy.actor")
    policy = partial(_Only, names=_members(LearnerPolicy), what="host.policy", wrap={"actor": actor})
    dataset = partial(_Only, names=["env_id"], what="host.dataset")
    host = _Only(model, _members(LearnerHost), "host", wrap={"policy": policy, "dataset": dataset})
    learner_object = make_learner(learner, learner_kwargs)
    learner_object.init_networks(host)
    learner_object.setup(host, labels)
    for _ in range(3):
        logs = learner_object.update(host, model._sample_batch(labels))
        model.num_timesteps += 1
    assert all(math.isfinite(float(v)) for v in logs.values())


# ------------------------------------------------------------ CQL's hyperparameters: their earlier form


def test_former_cql_arguments_are_upgraded_into_learner_kwargs() -> None:
    with pytest.warns(DeprecationWarning, match=r"moved into learner_kwargs: cql_weight=3.0, cql_n_actions=4"):
        upgraded = upgrade_learner_arguments({"cql_weight": 3.0, "cql_n_actions": 4, "batch_size": 64})
    assert upgraded == {"batch_size": 64, "learner_kwargs": {"cql_weight": 3.0, "cql_n_actions": 4}}
    # COMBO takes them too, beside its own; EDAC never used them: dropped, and said so.
    combo = {"learner": "combo", "learner_kwargs": {"rollout_length": 2}, "authors_cql_logsumexp": True}
    with pytest.warns(DeprecationWarning):
        upgraded = upgrade_learner_arguments(combo)
    assert upgraded["learner_kwargs"] == {"rollout_length": 2, "authors_cql_logsumexp": True}
    with pytest.warns(DeprecationWarning, match=r"dropped, as learner 'edac' does not take \(and never used\) them"):
        upgraded = upgrade_learner_arguments({"learner": "edac", "learner_kwargs": {"eta": 1.0}, "cql_n_actions": 4})
    assert upgraded == {"learner": "edac", "learner_kwargs": {"eta": 1.0}}
    # A layer of a config that does not name its learner: the one it is for.
    with pytest.warns(DeprecationWarning):
        assert upgrade_learner_arguments({"cql_weight": 1.0}, learner="edac") == {}
    # Today's form: unchanged, no warning; the same value in both places is no clash.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        today = {"learner_kwargs": {"cql_weight": 3.0}, "gamma": 0.9}
        assert upgrade_learner_arguments(today) == today and upgrade_learner_arguments(today) is not today
        assert upgrade_learner_arguments({**today, "cql_weight": 3.0}, warn=False) == today


def test_a_cql_argument_given_in_both_forms_with_two_values_is_refused(random_collected: Path) -> None:
    with pytest.raises(
        ValueError,
        match=r"DORA got cql_weight=3.0 and learner_kwargs cql_weight=5.0: .* learner "
        r"'cql' now, set in learner_kwargs only; remove the top-level cql_weight",
    ):
        upgrade_learner_arguments({"cql_weight": 3.0, "learner_kwargs": {"cql_weight": 5.0}})
    with pytest.raises(ValueError, match=r"DORA got cql_n_actions=4 and learner_kwargs cql_n_actions=2"):
        DORA(dataset=random_collected, cql_n_actions=4, learner_kwargs=dict(cql_n_actions=2))


def test_the_former_keywords_train_the_same_model(random_collected: Path) -> None:
    base = dict(encoder_steps=5, batch_size=32, policy_kwargs=dict(net_arch=[16]), seed=0, device="cpu")
    with pytest.warns(DeprecationWarning, match=r"DORA\(cql_weight=..., cql_n_actions=...\) is deprecated"):
        former = DORA(dataset=random_collected, cql_weight=2.0, cql_n_actions=3, **base)
    assert (former._learner.cql_weight, former._learner.cql_n_actions) == (2.0, 3)
    assert not any(hasattr(former, key) for key in ("cql_weight", "cql_temperature", "cql_n_actions"))
    former.learn(4)  # before the next model is built: each build seeds torch's global generator again
    today = DORA(dataset=random_collected, learner_kwargs=dict(cql_weight=2.0, cql_n_actions=3), **base).learn(4)
    assert former.learner_kwargs == today.learner_kwargs == {"cql_weight": 2.0, "cql_n_actions": 3}
    a, b = former.policy.state_dict(), today.policy.state_dict()
    assert all(th.equal(a[k], b[k]) for k in a)


def test_inherited_learner_kwargs_keep_what_the_methods_learner_takes() -> None:
    shared = {"learner_kwargs": {"cql_n_actions": 4, "cql_weight": 2.0}}  # written for the default learner, CQL
    assert inherited_learner_kwargs(shared, "cql") == {"cql_n_actions": 4, "cql_weight": 2.0}
    assert inherited_learner_kwargs(shared, "combo") == {"cql_n_actions": 4, "cql_weight": 2.0}
    assert inherited_learner_kwargs(shared, "edac") == {}
    # A key neither learner takes (a typo) stays, for the method's learner to refuse it by name.
    assert inherited_learner_kwargs({"learner_kwargs": {"cql_wieght": 1.0}}, "edac") == {"cql_wieght": 1.0}
    assert inherited_learner_kwargs({"learner": "edac", "learner_kwargs": {"eta": 2.0}}, "cql") == {}


def _rewrite_data(source: Path, target: Path, change) -> None:
    """Copy an SB3 zip, its JSON ``data`` changed by ``change(data)``: a file of an earlier form."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for item in old.infolist():
            content = old.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                change(data)
                content = json.dumps(data).encode()
            new.writestr(item, content)


def _as_saved_before(data: dict) -> None:
    """A zip's data as the code before the move wrote it: CQL's four as DORA's attributes, never in
    learner_kwargs (that code refused them there)."""
    learner_kwargs = data["learner_kwargs"]
    for key, default in (("cql_weight", 5.0), ("cql_temperature", 1.0), ("cql_n_actions", 10)):
        data[key] = learner_kwargs.pop(key, default)
    data["authors_cql_logsumexp"] = learner_kwargs.pop("authors_cql_logsumexp", False)


@pytest.mark.parametrize(
    ("learner", "learner_kwargs"),
    [
        ("cql", dict(cql_weight=2.0, cql_n_actions=3)),
        ("edac", dict(n_critics=3)),
        (
            "combo",
            dict(rollout_batch_size=16, rollout_length=2, dynamics_hidden=[8], dynamics_max_epochs=1, cql_n_actions=2),
        ),
    ],
)
def test_a_model_saved_with_cql_arguments_as_doras_loads_and_trains_on_the_same(
    learner: str, learner_kwargs: dict, random_collected: Path, tmp_path: Path
) -> None:
    base = dict(encoder_steps=5, batch_size=32, policy_kwargs=dict(net_arch=[16]), seed=0, device="cpu")
    model = DORA(dataset=random_collected, learner=learner, learner_kwargs=learner_kwargs, **base).learn(3)
    model.save(tmp_path / "today.zip")
    _rewrite_data(tmp_path / "today.zip", tmp_path / "before.zip", _as_saved_before)
    with zipfile.ZipFile(tmp_path / "before.zip") as archive:
        assert json.loads(archive.read("data"))["cql_weight"] == learner_kwargs.get("cql_weight", 5.0)
    today, before = (DORA.load(tmp_path / f"{name}.zip", dataset=random_collected) for name in ("today", "before"))
    expected = dict(learner_kwargs)
    if learner != "edac":  # the four, as the code before gave them to CQL and COMBO (EDAC never took them)
        expected = {"cql_weight": 5.0, "cql_temperature": 1.0, "cql_n_actions": 10, "authors_cql_logsumexp": False}
        expected.update(learner_kwargs)
    assert before.learner_kwargs == expected
    assert vars(before._learner).keys() == vars(today._learner).keys()
    assert {k: v for k, v in vars(before._learner).items() if not k.startswith("_") and k != "dynamics"} == {
        k: v for k, v in vars(today._learner).items() if not k.startswith("_") and k != "dynamics"
    }
    assert not any(key in vars(before) for key in ("cql_weight", "cql_n_actions", "authors_cql_logsumexp"))
    for loaded in (today, before):
        loaded.learn(3, reset_num_timesteps=False)
    a, b = today.get_parameters(), before.get_parameters()
    assert a.keys() == b.keys()
    for name in a:
        if name == "policy" or name == "dynamics":
            assert all(th.equal(a[name][k], b[name][k]) for k in a[name]), name
