"""rliable's method comparisons on hand-made score matrices whose values are worked out by hand."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from sb3_dora.comparison import optimality_gap, performance_profiles, probability_of_improvement, score_matrices


def _results(scores: dict[str, list[list[float]]]) -> pd.DataFrame:
    """Rows of an evaluation: ``scores[method][seed][task]``, one protocol."""
    rows = []
    for method, per_seed in scores.items():
        for seed, per_task in enumerate(per_seed):
            for task, score in enumerate(per_task):
                rows.append(
                    {
                        "env_id": "E",
                        "method": method,
                        "protocol": "iid",
                        "seed": seed,
                        "task": task,
                        "normalized_return": float(score),
                    }
                )
    return pd.DataFrame(rows)


SCORES = {
    # oracle beats cql on every run of every task; dora ties cql on task 0 and loses on task 1.
    "cql": [[50, 50], [50, 50]],
    "oracle": [[80, 90], [70, 120]],
    "dora": [[50, 10], [50, 20]],
}


def test_score_matrices_are_seeds_by_tasks() -> None:
    matrices = score_matrices(_results(SCORES))[("E", "iid")]
    np.testing.assert_array_equal(matrices["oracle"], [[80, 90], [70, 120]])


def test_probability_of_improvement_by_hand() -> None:
    table = probability_of_improvement(_results(SCORES), references=("cql", "dora"), reps=200)
    table = table.set_index(["method", "reference"])
    # Every oracle run beats every cql run on both tasks: P = 1.
    assert table.loc[("oracle", "cql"), "probability"] == pytest.approx(1.0)
    # dora vs cql: task 0 all ties (1/2 each pair), task 1 all losses (0): P = (0.5 + 0) / 2.
    assert table.loc[("dora", "cql"), "probability"] == pytest.approx(0.25)
    assert table.loc[("cql", "dora"), "probability"] == pytest.approx(0.75)
    assert table.loc[("oracle", "dora"), "probability"] == pytest.approx(1.0)
    assert set(table.index) == {("oracle", "cql"), ("dora", "cql"), ("cql", "dora"), ("oracle", "dora")}
    assert (table["low"] <= table["probability"] + 1e-12).all() and (
        table["probability"] <= table["high"] + 1e-12
    ).all()


def test_optimality_gap_by_hand() -> None:
    gaps = optimality_gap(_results(SCORES), reps=200).set_index("method")["gap"]
    assert gaps["cql"] == pytest.approx(50.0)  # every score 50 short of 100
    # oracle: shortfalls 20, 10, 30 and 0 (120 is above 100: no shortfall, not a negative one): 60 / 4.
    assert gaps["oracle"] == pytest.approx(15.0)
    assert gaps["dora"] == pytest.approx((50 + 90 + 50 + 80) / 4)


def test_performance_profile_by_hand_and_the_callers_generator_is_left_alone() -> None:
    np.random.seed(11)
    expected = np.random.random_sample(2)
    np.random.seed(11)
    profiles = performance_profiles(_results(SCORES), taus=[0, 60, 100], reps=200)
    np.testing.assert_array_equal(np.random.random_sample(2), expected)
    oracle = profiles[profiles.method == "oracle"].set_index("tau")["fraction"]
    assert oracle.tolist() == pytest.approx([1.0, 1.0, 0.25])  # all 4 scores > 0 and > 60; one (120) > 100
    cql = profiles[profiles.method == "cql"].set_index("tau")["fraction"]
    assert cql.tolist() == pytest.approx([1.0, 0.0, 0.0])
