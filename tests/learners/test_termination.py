"""Termination functions from observations agree with the envs' own ``terminated``."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

import nonstationary_envs  # noqa: F401  (registers the families)
from sb3_dora.learners.termination import termination_fn


@pytest.mark.parametrize(
    "env_id", ["DoraCheetahGravity-v0", "DoraHopperGravity-v0", "DoraWalkerGravity-v0", "DoraPendulumGravity-v0"]
)
def test_termination_matches_the_env(env_id: str) -> None:
    env = gym.make(env_id, split="train", task=0)
    env.action_space.seed(0)
    fn = termination_fn(env_id)
    observations, flags = [], []
    obs, _ = env.reset(seed=0)
    for _ in range(400):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        observations.append(obs)
        flags.append(terminated)
        if terminated or truncated:
            obs, _ = env.reset()
    predicted = fn(th.as_tensor(np.array(observations), dtype=th.float32)).numpy()
    assert predicted.tolist() == flags
    if env_id != "DoraCheetahGravity-v0":
        assert sum(flags) >= 3  # random actions fall: the test sees terminations, not only their absence


def test_an_env_without_termination_function_is_named() -> None:
    with pytest.raises(ValueError, match=r"No termination function for 'Ant-v5'.*HalfCheetah-v5, Hopper-v5"):
        termination_fn("Ant-v5")


def test_a_half_cheetah_model_rollout_ends_where_its_state_leaves_the_box() -> None:
    # OfflineRL-Kit's guard: done where any |entry| >= 100 (the env itself never terminates).
    obs = th.zeros(4, 17)
    obs[1, 3], obs[2, 16], obs[3, 0] = 99.9, -100.0, 100.0
    assert termination_fn("DoraCheetahGravity-v0")(obs).tolist() == [False, False, True, True]
