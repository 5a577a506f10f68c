"""Numbers that describe a learned encoder (paper, Section 5.3 and Fig. 3-5, as numbers beside the pictures).

- :func:`linear_probe_r2`: how well ``z`` predicts the true log-parameter ``u`` of held-out windows;
- :func:`policy_bias_ratio`: how much ``z`` moves with the behaviour policy rather than with the dynamics;
- :func:`adaptation_latency`: how many transitions of new dynamics ``z`` needs to follow a change.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th

from sb3_dora.encoders.base import ContextEncoder


def linear_probe_r2(z: np.ndarray, target: np.ndarray, train_fraction: float = 0.5, seed: int = 0) -> float:
    """R^2 of a least-squares linear probe predicting ``target`` from ``z``, on held-out samples.

    The samples are split at random: the probe is fitted on ``train_fraction`` of them and scored on the rest,
    so a representation that merely memorises its samples gets no credit. Chance level is 0.

    :param z: representations, shape ``(n, latent_dim)``
    :param target: the true value to predict (e.g. the task's log-scale u), shape ``(n,)``
    :param train_fraction: fraction of the samples used to fit the probe
    :param seed: seed of the split
    :return: the held-out R^2 (1 is perfect; 0 is predicting the mean; it can be negative)
    """
    z = np.asarray(z, dtype=np.float64).reshape(len(z), -1)
    target = np.asarray(target, dtype=np.float64).reshape(-1)
    if len(z) != len(target) or len(z) < 4:
        raise ValueError(f"Need as many z as targets, at least 4; got {len(z)} and {len(target)}.")
    order = np.random.default_rng(seed).permutation(len(z))
    n_fit = round(train_fraction * len(z))
    fit, held_out = order[:n_fit], order[n_fit:]
    design = np.column_stack([z, np.ones(len(z))])
    coef, *_ = np.linalg.lstsq(design[fit], target[fit], rcond=None)
    residual = target[held_out] - design[held_out] @ coef
    total = target[held_out] - target[held_out].mean()
    return float(1.0 - residual @ residual / max(total @ total, 1e-12))


def latent_columns(frame: pd.DataFrame) -> list[str]:
    """:return: the ``z_0, z_1, ...`` columns of a trace or a table of points, in order."""
    columns = [c for c in frame.columns if c.startswith("z_") and c[2:].isdigit()]
    if not columns:
        raise ValueError("No z_0, z_1, ... columns: record the trace with record_latents=True.")
    return sorted(columns, key=lambda c: int(c[2:]))


def steps_in_task(trace: pd.DataFrame) -> np.ndarray:
    """For each row of a trace: transitions of the current task seen so far by the window ending at this step
    (0 at an episode's first observation, 1 on the row whose ``task_changed`` is true, then counting up).

    :param trace: a trace from :func:`sb3_dora.evaluation.run_protocol` (``record_latents=True``)
    :return: integers, one per row
    """
    counts = np.zeros(len(trace), dtype=np.int64)
    for _, rows in trace.groupby(["protocol", "task", "episode"], sort=False).indices.items():
        rows = np.sort(rows)
        changed = trace["task_changed"].to_numpy()[rows]
        # The segment of each row starts at the last change (or the episode start) before or at it.
        segment_start = np.maximum.accumulate(np.where(changed, np.arange(len(rows)), 0))
        counts[rows] = np.arange(len(rows)) - segment_start + changed[segment_start].astype(np.int64)
    return counts


def settled(trace: pd.DataFrame, history_len: int) -> np.ndarray:
    """
    :return: for each row of a trace, whether its window lies entirely inside the current task (at least ``history_len``
        transitions of it: :func:`steps_in_task`).
    """
    return steps_in_task(trace) >= history_len


def task_mean_latents(trace: pd.DataFrame, history_len: int) -> pd.DataFrame:
    """The mean ``z`` of each task over the steps whose window lies entirely inside that task.

    :param trace: a trace with ``task_index`` and ``z_*`` columns
    :param history_len: ``H``: only rows with at least ``H`` transitions of the current task count
    :return: one row per task index, the mean of each ``z_*`` column
    """
    rows = trace[settled(trace, history_len)]
    if rows.empty:
        raise ValueError(f"No step has {history_len} transitions of one task: the episodes are too short.")
    return rows.groupby("task_index")[latent_columns(trace)].mean()


def adaptation_latency(trace: pd.DataFrame, history_len: int) -> pd.DataFrame:
    """Steps until ``z`` follows a change of dynamics.

    For each task change in a non-stationary trace: the number of transitions of the new dynamics the window
    has seen when ``z`` is first nearer the new task's mean than the old task's (means from
    :func:`task_mean_latents` over the same trace). NaN when that never happens before the next change.

    :param trace: a trace of a non-stationary protocol
    :param history_len: ``H`` (defines the settled steps of the task means)
    :return: one row per change: ``protocol``, ``task``, ``episode``, ``step``, ``old_task``, ``new_task``, ``latency``
    """
    means = task_mean_latents(trace, history_len)
    z_cols = latent_columns(trace)
    rows = []
    for (protocol, task, episode), group in trace.groupby(["protocol", "task", "episode"], sort=False):
        group = group.sort_values("step")
        z, task_index = group[z_cols].to_numpy(), group["task_index"].to_numpy()
        change_rows = np.flatnonzero(group["task_changed"].to_numpy())
        if len(change_rows) == 0:
            continue
        bounds = [*change_rows[1:], len(group)]
        for start, stop in zip(change_rows, bounds, strict=True):
            old, new = task_index[start - 1], task_index[start]
            if old not in means.index or new not in means.index:
                continue
            to_new = np.linalg.norm(z[start:stop] - means.loc[new].to_numpy(), axis=-1)
            to_old = np.linalg.norm(z[start:stop] - means.loc[old].to_numpy(), axis=-1)
            nearer = np.flatnonzero(to_new < to_old)
            latency = float(nearer[0] + 1) if len(nearer) else np.nan
            rows.append(
                {
                    "protocol": protocol,
                    "task": task,
                    "episode": episode,
                    "step": int(group["step"].iloc[start]),
                    "old_task": int(old),
                    "new_task": int(new),
                    "latency": latency,
                }
            )
    return pd.DataFrame(rows, columns=["protocol", "task", "episode", "step", "old_task", "new_task", "latency"])


def behaviour_latents(
    encoder: ContextEncoder,
    env_id: str,
    policies: Mapping[str, Callable[[np.ndarray], np.ndarray]],
    tasks: Sequence[int] = (0, 1, 2, 3, 4),
    split: str = "iid",
    n_rollouts: int = 20,
    seed: int = 0,
) -> pd.DataFrame:
    """The debias study (paper, Fig. 5): behaviour policies rolled out H steps in unseen dynamics, then encoded.

    Each policy plays ``n_rollouts`` episodes of ``history_len`` steps from the same initial states in each
    task; the window ending at the last state (H actions of that policy) is encoded.

    :param encoder: a trained context encoder
    :param env_id: a registered family id
    :param policies: name -> function from an observation to an action (e.g. a saved SAC model's predict)
    :param tasks: task indices of ``split`` (the paper: 5 unseen dynamics)
    :param split: the split of those tasks
    :param n_rollouts: rollouts per policy and task
    :param seed: seeds the initial states
    :return: one row per rollout: ``policy``, ``task``, ``log_scale``, ``z_0 .. z_{d-1}``
    """
    h = encoder.history_len
    windows, rows = [], []
    for k in tasks:
        env = gym.make(env_id, split=split, task=k)
        for name, policy in policies.items():
            for r in range(n_rollouts):
                obs, info = env.reset(seed=seed * 100_000 + 1000 * k + r)
                tokens = [np.concatenate([obs, np.zeros(encoder.act_dim)])]
                for _ in range(h):
                    action = np.asarray(policy(obs), dtype=np.float64).reshape(encoder.act_dim)
                    obs, _, terminated, truncated, _ = env.step(action)
                    tokens.append(np.concatenate([obs, action]))
                    if terminated or truncated:
                        break
                window = np.zeros((h, encoder.token_dim), dtype=np.float32)
                last = np.asarray(tokens[-h:], dtype=np.float32)
                window[h - len(last) :] = last
                windows.append(window)
                rows.append({"policy": name, "task": k, "log_scale": info["task"]["log_scale"]})
        env.close()
    with th.no_grad():
        device = next(encoder.parameters()).device
        z = encoder(th.as_tensor(np.stack(windows), device=device)).cpu().numpy()
    points = pd.DataFrame(rows)
    for d in range(z.shape[1]):
        points[f"z_{d}"] = z[:, d]
    return points


def policy_bias_ratio(points: pd.DataFrame) -> float:
    """How much ``z`` depends on the behaviour policy rather than on the dynamics (lower is better).

    The mean distance between the mean ``z`` of different policies within one dynamics, divided by the mean
    distance between the (policy-averaged) mean ``z`` of different dynamics.

    :param points: rows with ``policy``, ``task`` and ``z_*`` columns (e.g. from :func:`behaviour_latents`)
    :return: the ratio: 0 when the policies coincide in every dynamics
    :raises ValueError: with fewer than two policies or two tasks
    """
    z_cols = latent_columns(points)
    means = points.groupby(["task", "policy"])[z_cols].mean()
    tasks, policies = means.index.levels
    if len(tasks) < 2 or len(policies) < 2:
        raise ValueError("The policy-bias ratio needs at least two policies and two tasks.")
    cube = means.to_numpy().reshape(len(tasks), len(policies), len(z_cols))
    i, j = np.triu_indices(len(policies), 1)
    within = np.linalg.norm(cube[:, i] - cube[:, j], axis=-1).mean()
    centres = cube.mean(axis=1)
    a, b = np.triu_indices(len(tasks), 1)
    across = np.linalg.norm(centres[a] - centres[b], axis=-1).mean()
    return float(within / max(across, 1e-12))
