"""Encoder diagnostics on hand-built traces and points, and the debias study's rollouts."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from sb3_dora.diagnostics import (
    adaptation_latency,
    behaviour_latents,
    linear_probe_r2,
    policy_bias_ratio,
    steps_in_task,
    task_mean_latents,
)


def _trace(tasks: list[int], z: list[float]) -> pd.DataFrame:
    """One non-stationary episode: the task of each step and a 1-D z."""
    tasks_arr = np.asarray(tasks)
    changed = np.concatenate([[False], tasks_arr[1:] != tasks_arr[:-1]])
    return pd.DataFrame(
        {
            "protocol": "ns",
            "task": 0,
            "episode": 0,
            "step": np.arange(len(tasks)),
            "task_index": tasks_arr,
            "log_scale": tasks_arr * 0.5,
            "task_changed": changed,
            "z_0": z,
        }
    )


def test_steps_in_task_counts_the_new_dynamics_transitions() -> None:
    trace = _trace([0, 0, 0, 1, 1, 1, 1, 2, 2], [0.0] * 9)
    np.testing.assert_array_equal(steps_in_task(trace), [0, 1, 2, 1, 2, 3, 4, 1, 2])


def test_adaptation_latency() -> None:
    # Task 0 sits at z=0 and task 1 at z=1 once settled (H = 4). After the change z needs 3 steps to cross 0.5.
    tasks = [0] * 6 + [1] * 8
    z = [0.0] * 6 + [0.1, 0.3, 0.6, 1.0, 1.0, 1.0, 1.0, 1.0]
    trace = _trace(tasks, z)
    means = task_mean_latents(trace, history_len=4)
    assert means.loc[0, "z_0"] == pytest.approx(0.0) and means.loc[1, "z_0"] == pytest.approx(1.0)
    latency = adaptation_latency(trace, history_len=4)
    assert latency[["step", "old_task", "new_task", "latency"]].values.tolist() == [[6, 0, 1, 3.0]]
    stuck = _trace(tasks + [0] * 6, z + [1.0] * 6)  # back to task 0, z never moves
    assert np.isnan(adaptation_latency(stuck, history_len=4)["latency"].iloc[-1])


def _points(z_of: dict[tuple[int, str], float]) -> pd.DataFrame:
    rows = [{"task": k, "policy": p, "z_0": z, "z_1": 0.0} for (k, p), z in z_of.items() for _ in range(3)]
    return pd.DataFrame(rows)


def test_policy_bias_ratio() -> None:
    unbiased = _points({(k, p): float(k) for k in range(5) for p in ("a", "b")})
    assert policy_bias_ratio(unbiased) == pytest.approx(0.0)
    biased = _points({(k, p): float(k) + (3.0 if p == "b" else 0.0) for k in range(5) for p in ("a", "b")})
    # Within: 3 everywhere; across: the mean pairwise distance of 0..4 is 2.
    assert policy_bias_ratio(biased) == pytest.approx(1.5)
    with pytest.raises(ValueError, match="two policies"):
        policy_bias_ratio(_points({(k, "a"): float(k) for k in range(5)}))


def test_behaviour_latents_are_seeded_windows_of_each_policy(trained_dora) -> None:
    encoder = trained_dora.policy.context_encoder
    policies = {"zero": lambda obs: np.zeros(1), "push": lambda obs: np.ones(1)}
    points = behaviour_latents(encoder, "DoraPendulumGravity-v0", policies, tasks=(0, 1), n_rollouts=3, seed=1)
    assert len(points) == 2 * 2 * 3
    assert points.groupby(["task", "policy"]).size().tolist() == [3, 3, 3, 3]
    pd.testing.assert_frame_equal(
        points, behaviour_latents(encoder, "DoraPendulumGravity-v0", policies, tasks=(0, 1), n_rollouts=3, seed=1)
    )
    # Different actions, different windows: the encoder sees the policy unless it is fully debiased.
    assert not np.allclose(points[points.policy == "zero"].z_0, points[points.policy == "push"].z_0)


def test_linear_probe_needs_matching_samples() -> None:
    with pytest.raises(ValueError, match="as many z as targets"):
        linear_probe_r2(np.zeros((5, 2)), np.zeros(4))
