"""Comparing methods as rliable does: probability of improvement, optimality gap and performance profiles.

The interquartile mean (:func:`sb3_dora.evaluation.interquartile_means`) says how well each method does; these say
how the methods compare, each with a 95% stratified-bootstrap interval over seeds (rliable's
``get_interval_estimates``), on the score matrix ``(seeds, tasks)`` of each env, method and protocol (a task's
episodes averaged):

- probability of improvement ``P(X > Y)``: the chance that a run of method X beats a run of method Y on a task
  drawn at random (the Mann-Whitney statistic averaged over tasks; 0.5 is a tie);
- optimality gap: the mean shortfall of the scores below 100, the best dataset episode (lower is better);
- performance profile: the fraction of (seed, task) scores above each threshold tau.

rliable draws its bootstrap from numpy's global generator: it is seeded for each estimate and given back to the
caller as it was.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pandas as pd

from sb3_dora.evaluation import seeded_global_numpy

#: The normalised score at which the optimality gap is zero: the best episode of the offline datasets.
OPTIMAL_SCORE = 100.0


def _rliable() -> tuple[Any, Any]:
    try:
        from rliable import library, metrics
    except ImportError as error:
        raise ImportError('The method comparison needs rliable: pip install "sb3-dora[eval]"') from error
    return library, metrics


def score_matrices(results: pd.DataFrame) -> dict[tuple[str, str], dict[str, np.ndarray]]:
    """The score matrices of every env and protocol.

    :param results: evaluation rows (``env_id``, ``method``, ``protocol``, ``seed``, ``task``,
        ``normalized_return``)
    :return: ``(env_id, protocol)`` -> method -> its ``(seeds, tasks)`` matrix (tasks in index order)
    """
    matrices: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    for (env_id, protocol, method), group in results.groupby(["env_id", "protocol", "method"], sort=False):
        matrix = group.pivot_table(index="seed", columns="task", values="normalized_return", aggfunc="mean")
        matrices.setdefault((env_id, protocol), {})[method] = matrix.sort_index(axis=1).to_numpy(np.float64)
    return matrices


def _interval(scores: dict[str, Any], func: Callable[..., np.ndarray], reps: int, seed: int) -> tuple[dict, dict]:
    library, _ = _rliable()
    with seeded_global_numpy(seed):
        return library.get_interval_estimates(scores, func, reps=reps)


#: Bootstrap replications of the probability of improvement's interval: rliable computes a Mann-Whitney U per task
#: in each replication, 15-30 ms a replication on a 2-core CPU, so its 2,000 would take about a minute per pair.
IMPROVEMENT_REPS = 200


def probability_of_improvement(
    results: pd.DataFrame, references: Sequence[str] = ("cql", "dora"), reps: int = IMPROVEMENT_REPS, seed: int = 0
) -> pd.DataFrame:
    """``P(method > reference)`` with its 95% interval, for every method against each reference in the results.

    :param results: evaluation rows
    :param references: the methods the others are compared with (those not in the results are skipped)
    :param reps: bootstrap replications (default :data:`IMPROVEMENT_REPS`)
    :param seed: seed of the bootstrap
    :return: one row per env, protocol, method and reference: ``probability``, ``low``, ``high``
    """
    _, metrics = _rliable()
    rows = []
    for (env_id, protocol), by_method in score_matrices(results).items():
        for reference in (r for r in references if r in by_method):
            for method, scores in by_method.items():
                if method == reference:
                    continue
                key = f"{method},{reference}"
                point, interval = _interval(
                    {key: [scores, by_method[reference]]}, metrics.probability_of_improvement, reps, seed
                )
                rows.append(
                    {
                        "env_id": env_id,
                        "protocol": protocol,
                        "method": method,
                        "reference": reference,
                        "probability": float(np.squeeze(point[key])),
                        "low": float(np.squeeze(interval[key][0])),
                        "high": float(np.squeeze(interval[key][1])),
                    }
                )
    return pd.DataFrame(rows, columns=["env_id", "protocol", "method", "reference", "probability", "low", "high"])


def optimality_gap(results: pd.DataFrame, reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """The optimality gap (mean shortfall below :data:`OPTIMAL_SCORE`) of every method, with its 95% interval.

    :return: one row per env, protocol and method: ``gap``, ``low``, ``high``
    """
    _, metrics = _rliable()

    def gap(scores: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_optimality_gap(scores, gamma=OPTIMAL_SCORE)])

    rows = []
    for (env_id, protocol), by_method in score_matrices(results).items():
        point, interval = _interval(by_method, gap, reps, seed)
        for method in by_method:
            rows.append(
                {
                    "env_id": env_id,
                    "protocol": protocol,
                    "method": method,
                    "gap": float(point[method][0]),
                    "low": float(interval[method][0, 0]),
                    "high": float(interval[method][1, 0]),
                }
            )
    return pd.DataFrame(rows, columns=["env_id", "protocol", "method", "gap", "low", "high"])


def performance_profiles(
    results: pd.DataFrame, taus: Sequence[float] | None = None, reps: int = 2000, seed: int = 0
) -> pd.DataFrame:
    """Performance profiles: the fraction of (seed, task) scores above each threshold, with 95% intervals.

    :param taus: the thresholds, default 0 to the largest score in 41 steps
    :return: one row per env, protocol, method and threshold: ``tau``, ``fraction``, ``low``, ``high``
    """
    library, _ = _rliable()
    rows = []
    for (env_id, protocol), by_method in score_matrices(results).items():
        grid = (
            np.linspace(0.0, max(float(np.max([m.max() for m in by_method.values()])), 1.0), 41)
            if taus is None
            else np.asarray(taus, dtype=np.float64)
        )
        with seeded_global_numpy(seed):
            profiles, intervals = library.create_performance_profile(by_method, grid, reps=reps)
        for method in by_method:
            for i, tau in enumerate(grid):
                rows.append(
                    {
                        "env_id": env_id,
                        "protocol": protocol,
                        "method": method,
                        "tau": float(tau),
                        "fraction": float(profiles[method][i]),
                        "low": float(intervals[method][0, i]),
                        "high": float(intervals[method][1, i]),
                    }
                )
    return pd.DataFrame(rows, columns=["env_id", "protocol", "method", "tau", "fraction", "low", "high"])
