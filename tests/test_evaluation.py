"""The paper's protocols on a tiny trained model: per-episode rows, traces, normalised scores and tables."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from sb3_dora.evaluation import (
    PROTOCOLS,
    evaluate,
    interquartile_means,
    normalized_return,
    results_table,
    run_protocol,
)


@pytest.mark.parametrize("name", list(PROTOCOLS))
def test_each_protocol_runs_the_ten_test_tasks(trained_dora, name: str) -> None:
    episodes, trace = run_protocol(
        trained_dora, "DoraPendulumGravity-v0", name, max_episode_steps=25, record_latents=True
    )
    protocol = PROTOCOLS[name]
    assert list(episodes["task"]) == list(range(10))
    assert (episodes["split"] == protocol.split).all()
    assert ((episodes["length"] >= 1) & (episodes["length"] <= 25)).all()
    # One trace row per step, z of the window ending at each observation.
    assert len(trace) == episodes["length"].sum()
    assert {"z_0", "z_1", "task_index", "log_scale", "task_changed"} <= set(trace.columns)
    assert np.isfinite(trace[["z_0", "z_1"]].to_numpy()).all()
    expected_changes = 0 if protocol.change_every is None else (episodes["length"] - 1) // protocol.change_every
    np.testing.assert_array_equal(episodes["task_changes"], expected_changes)
    assert trace["task_changed"].sum() == episodes["task_changes"].sum()
    if protocol.change_every is None:  # stationary: the trace's task is the episode's all along
        assert (trace["task_index"] == trace["task"]).all()


def test_trace_follows_the_task_changes(trained_dora) -> None:
    _, trace = run_protocol(trained_dora, "DoraPendulumGravity-v0", "ns10", max_episode_steps=40, record_latents=True)
    for _, episode in trace.groupby("task"):
        episode = episode.sort_values("step")
        changed = episode["task_changed"].to_numpy()
        # The row after the 10th step is the first observation of the new dynamics.
        assert list(np.flatnonzero(changed)) == [s for s in (11, 21, 31) if s < len(episode)]
        tasks = episode["task_index"].to_numpy()
        assert (tasks[1:][changed[1:]] != tasks[:-1][changed[1:]]).all()
        assert (tasks[1:][~changed[1:]] == tasks[:-1][~changed[1:]]).all()


def test_evaluate_is_seeded_and_normalised(trained_dora) -> None:
    kwargs = dict(protocols=("iid", "ns10"), max_episode_steps=20, seed=3)
    first, _ = evaluate(trained_dora, "DoraPendulumGravity-v0", **kwargs)
    again, _ = evaluate(trained_dora, "DoraPendulumGravity-v0", **kwargs)
    pd.testing.assert_frame_equal(first, again)
    r_min, r_max = trained_dora.dataset.return_range()
    np.testing.assert_allclose(first["normalized_return"], 100 * (first["return"] - r_min) / (r_max - r_min))
    assert set(first["seed"]) == {3} and set(first["method"]) == {"DORA"}
    other, _ = evaluate(trained_dora, "DoraPendulumGravity-v0", **{**kwargs, "seed": 4})
    assert not np.array_equal(first["return"], other["return"])


def test_bad_inputs_raise(trained_dora) -> None:
    with pytest.raises(ValueError, match=r"Unknown protocol 'ns20'.*iid, ood, ns50"):
        run_protocol(trained_dora, "DoraPendulumGravity-v0", "ns20")
    with pytest.raises(ValueError, match="R_max > R_min"):
        normalized_return(np.ones(3), 5.0, 5.0)

    class NoDataset:
        dataset = None

    with pytest.raises(ValueError, match="return_range"):
        evaluate(NoDataset(), "DoraPendulumGravity-v0")


def _results(scores: dict[int, list[float]], protocol: str = "iid") -> pd.DataFrame:
    rows = [
        {"env_id": "E", "method": "M", "protocol": protocol, "seed": s, "task": k, "normalized_return": v}
        for s, values in scores.items()
        for k, v in enumerate(values)
    ]
    return pd.DataFrame(rows)


def test_results_table_is_mean_and_std_over_seeds() -> None:
    results = pd.concat([_results({0: [10, 30], 1: [50, 70]}), _results({0: [0, 0]}, protocol="ns50")])
    table = results_table(results)
    header, rule, row = table.splitlines()
    assert header == "| env | method | iid | ns50 |" and rule == "|---|---|---|---|"
    # Seed means 20 and 60: mean 40, sample std 28.3; one seed: std 0.
    assert row == "| E | M | 40.0 +- 28.3 | 0.0 +- 0.0 |"


def test_interquartile_mean_and_its_interval() -> None:
    constant = interquartile_means(_results({0: [50.0] * 10, 1: [50.0] * 10}), reps=50)
    assert constant.loc[0, ["iqm", "iqm_low", "iqm_high"]].tolist() == pytest.approx([50, 50, 50])
    # The IQM ignores the lowest and highest quarter of the scores.
    spread = interquartile_means(_results({0: [0, 10, 10, 10, 10, 10, 10, 100]}), reps=200).iloc[0]
    assert spread["iqm"] == pytest.approx(10.0)
    assert spread["iqm_low"] <= spread["iqm"] <= spread["iqm_high"]
    table = results_table(_results({0: [50.0] * 10}), constant)
    assert "(IQM 50.0 [50.0, 50.0])" in table


def test_the_bootstrap_leaves_the_callers_generator_alone() -> None:
    results = _results({0: [0, 10, 20, 30], 1: [5, 15, 25, 35]})
    np.random.seed(7)
    expected = np.random.random_sample(3)
    np.random.seed(7)
    first = interquartile_means(results, reps=100, seed=3)
    np.testing.assert_array_equal(np.random.random_sample(3), expected)  # as if it had not been called
    again = interquartile_means(results, reps=100, seed=3)  # and the same seed gives the same interval
    pd.testing.assert_frame_equal(first, again)


def test_the_context_protocols_hold_the_context_episodes_z(trained_dora, random_collected) -> None:
    from sb3_dora import DORA
    from sb3_dora.evaluation import CONTEXT_SEED_OFFSET, Protocol

    env_id = "DoraPendulumGravity-v0"
    episodes, trace = run_protocol(
        trained_dora, env_id, "ood-context", seed=3, max_episode_steps=25, record_latents=True
    )
    assert (episodes["split"] == "ood").all() and len(trace) == episodes["length"].sum()
    per_episode = trace.groupby(["task", "episode"])[["z_0", "z_1"]].nunique()
    assert (per_episode == 1).all().all()  # one z per episode
    # That z is the mean of z over the context episode: the model acting as in `ood`, from other initial states.
    _, context = run_protocol(
        trained_dora,
        env_id,
        Protocol("c", "ood"),
        seed=3 + CONTEXT_SEED_OFFSET,
        max_episode_steps=25,
        record_latents=True,
    )
    expected = context.groupby(["task", "episode"])[["z_0", "z_1"]].mean().to_numpy()
    held = trace.groupby(["task", "episode"])[["z_0", "z_1"]].first().to_numpy()
    np.testing.assert_allclose(held, expected, rtol=1e-6)
    # A model without a context encoder plays the test episodes as in `ood`.
    kwargs = dict(
        latent_dim=0, encoder_steps=0, policy_kwargs=dict(net_arch=[8], context_encoder_class="NoContextEncoder")
    )
    cql = DORA(dataset=random_collected, device="cpu", seed=0, **kwargs)
    with_context, _ = run_protocol(cql, env_id, "ood-context", seed=3, max_episode_steps=25)
    plain, _ = run_protocol(cql, env_id, "ood", seed=3, max_episode_steps=25)
    np.testing.assert_array_equal(with_context["return"], plain["return"])
