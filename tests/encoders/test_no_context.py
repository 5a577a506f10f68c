"""The reference rows: CQL without context (z empty) and the oracle (the true u in the observation)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY_DORA, synthetic_task

import nonstationary_envs
from sb3_dora import DORA
from sb3_dora.data import MultiTaskDataset
from sb3_dora.encoders import NoContextEncoder
from sb3_dora.evaluation import evaluate

ENV_ID = "DoraPendulumGravity-v0"
NO_CONTEXT = dict(latent_dim=0, policy_kwargs=dict(net_arch=[16], context_encoder_class="NoContextEncoder"))


def test_no_context_encoder_gives_an_empty_z() -> None:
    encoder = NoContextEncoder(gym.spaces.Box(-1, 1, (2,)), gym.spaces.Box(-1, 1, (1,)), history_len=4)
    assert encoder(th.zeros(5, 4, 3)).shape == (5, 0) and not encoder.trainable
    with pytest.raises(ValueError, match="latent_dim=0"):
        NoContextEncoder(gym.spaces.Box(-1, 1, (2,)), gym.spaces.Box(-1, 1, (1,)), latent_dim=2)


def test_cql_row_trains_without_an_encoder_stage(random_collected: Path, tmp_path: Path) -> None:
    model = DORA(dataset=random_collected, **{**TINY_DORA, **NO_CONTEXT}).learn(20)
    assert model.encoder_optimizer is None and model.encoder_trained
    assert model.policy.actor.latent[0].in_features == 9  # the observation alone
    model.save(tmp_path / "cql.zip")
    loaded = DORA.load(tmp_path / "cql.zip", device="cpu")
    obs = np.random.default_rng(0).normal(size=(4, 9))
    np.testing.assert_allclose(loaded.predict(obs)[0], model.predict(obs)[0])


def test_observe_task_appends_u_to_the_data_and_the_env() -> None:
    data = MultiTaskDataset([synthetic_task(0, [3], [True]), synthetic_task(2, [2], [True])], observe_task=True)
    assert data.observations[:, -1].tolist() == pytest.approx([0.0, 0.0, 0.0, 0.2, 0.2])
    assert data.next_observations[:, -1].tolist() == pytest.approx([0.0, 0.0, 0.0, 0.2, 0.2])
    assert data.observation_space.shape == (3,) and data.windows(np.arange(5)).shape == (5, 8, 4)
    env = gym.make(ENV_ID, split="nonstationary", change_every=3, observe_task=True)
    obs, info = env.reset(seed=0)
    assert env.observation_space.shape == (10,) and obs[-1] == info["task"]["log_scale"]
    for _ in range(4):
        obs, _, _, _, info = env.step(env.action_space.sample())
        assert obs[-1] == info["task"]["log_scale"] and env.observation_space.contains(obs)
    assert info["task_changed"]  # the 4th step is the first of the second task: its u is in the observation
    assert gym.make(ENV_ID).observation_space.shape == (9,)  # off by default


def test_oracle_row_trains_and_evaluates_on_observed_tasks(random_collected: Path, tmp_path: Path) -> None:
    model = DORA(dataset=random_collected, observe_task=True, **{**TINY_DORA, **NO_CONTEXT}).learn(20)
    assert model.observation_space.shape == (10,)
    u = model.dataset.log_scales[model.dataset.task_ids]
    np.testing.assert_allclose(model.dataset.observations[:, -1], u.astype(np.float32))
    model.save(tmp_path / "oracle.zip")
    loaded = DORA.load(tmp_path / "oracle.zip", device="cpu")
    assert loaded.observe_task
    results, trace = evaluate(
        loaded, ENV_ID, protocols=("ns10",), return_range=(0.0, 100.0), max_episode_steps=12, record_latents=True
    )
    assert len(results) == 10 and not [c for c in trace.columns if c.startswith("z_")]
    with pytest.raises(ValueError, match="observation_space"):
        DORA(env=gym.make(ENV_ID), dataset=random_collected, observe_task=True, **{**TINY_DORA, **NO_CONTEXT})
    assert nonstationary_envs.task_observation_space(gym.make(ENV_ID).observation_space) == model.observation_space
