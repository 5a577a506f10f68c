"""The paper's test protocols: IID, OOD and non-stationary dynamics on each split's 10 test tasks.

Every protocol runs one or more episodes on each of the split's 10 tasks with deterministic actions and no
pre-collected context (the policy adapts from its own last H transitions, Algorithm 2), except the general OMRL
setting's ``iid-context`` and ``ood-context``: there a context episode of the task is played first, by the model
itself acting as in ``iid`` / ``ood`` (the paper says only "a certain policy"; the agent's own policy needs no
other data and is what a deployed agent would run), from other initial states; z is the mean of the encoder's z
over that episode's windows, and the test episode acts with it held fixed. Models without a context encoder play
the test episode as in ``iid`` / ``ood``. In the non-stationary
protocols the episode starts in task ``k`` and a new task of the split is drawn every ``change_every`` steps
from the env's seeded RNG. Scores are normalised as in the paper (Table 3):
``100 * (R - R_min) / (R_max - R_min)``, with ``R_min`` and ``R_max`` the lowest and highest finished-episode
returns of the offline datasets (``MultiTaskDataset.return_range()``).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import torch as th
from tqdm.auto import tqdm

import nonstationary_envs


@dataclass(frozen=True)
class Protocol:
    """One test protocol.

    :param name: short name used in tables (``"iid"``, ``"ns50"``, ...)
    :param split: the split whose 10 tasks are tested
    :param change_every: steps between task changes, None for stationary dynamics
    :param context: the general OMRL setting (the paper's appendix "Setting of OMRL"): before each test episode
        a context episode of the same task is played, z is the mean of the encoder's z over its windows, and the
        test episode acts with that z held fixed (see :func:`run_protocol`)
    """

    name: str
    split: str
    change_every: int | None = None
    context: bool = False


#: The paper's protocols: Table 1 (IID, OOD), Table 2 (non-stationary, every 50 steps) and the ablation (10, 30).
PROTOCOLS: dict[str, Protocol] = {
    "iid": Protocol("iid", "iid"),
    "ood": Protocol("ood", "ood"),
    "ns50": Protocol("ns50", "nonstationary", 50),
    "ns30": Protocol("ns30", "nonstationary", 30),
    "ns10": Protocol("ns10", "nonstationary", 10),
    "iid-context": Protocol("iid-context", "iid", context=True),
    "ood-context": Protocol("ood-context", "ood", context=True),
}
#: The context episode of a context protocol starts from this seed offset (other initial states than the test's).
CONTEXT_SEED_OFFSET = 50_000


def normalized_return(returns: np.ndarray | float, r_min: float, r_max: float) -> np.ndarray:
    """The paper's normalised return ``100 * (R - R_min) / (R_max - R_min)``.

    :param returns: episode returns
    :param r_min: lowest episode return of the offline datasets
    :param r_max: highest episode return of the offline datasets
    :return: the normalised returns (0: the worst dataset episode, 100: the best)
    :raises ValueError: if ``r_max <= r_min``
    """
    if not r_max > r_min:
        raise ValueError(f"The return range must have R_max > R_min, got ({r_min}, {r_max}).")
    return 100.0 * (np.asarray(returns, dtype=np.float64) - r_min) / (r_max - r_min)


def _protocol(name: str | Protocol) -> Protocol:
    if isinstance(name, Protocol):
        return name
    if name not in PROTOCOLS:
        raise ValueError(f"Unknown protocol {name!r}: the protocols are {', '.join(PROTOCOLS)}.")
    return PROTOCOLS[name]


def _has_encoder(model: Any) -> bool:
    """:return: whether the model infers a z (a context encoder with a latent of at least one dimension)."""
    encoder = getattr(getattr(model, "policy", None), "context_encoder", None)
    return encoder is not None and getattr(model, "latent_dim", 0) > 0


def _latent_of(model: Any, windows: np.ndarray) -> np.ndarray | None:
    """``z`` of the windows a model has just acted on, or None for a model without a context encoder."""
    encoder = getattr(getattr(model, "policy", None), "context_encoder", None)
    if encoder is None:
        return None
    with th.no_grad():
        return encoder(th.as_tensor(windows, device=model.policy.device)).cpu().numpy()


def run_protocol(
    model: Any,
    env_id: str,
    protocol: str | Protocol,
    n_episodes: int = 1,
    seed: int = 0,
    max_episode_steps: int | None = None,
    record_latents: bool = False,
) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """Run a model on the 10 tasks of a protocol, all tasks' episodes side by side in one batch.

    Episode ``e`` of task ``k`` starts in task ``k`` from ``reset(seed=seed * 100_000 + 1000 * e + k)``, so
    every method meets the same initial states and, in non-stationary protocols, the same task changes.

    :param model: anything with RecurrentPPO's ``predict(obs, state, episode_start, deterministic)``; a model whose
        ``observe_task`` is true (the oracle) gets envs made with ``observe_task=True``
    :param env_id: a registered family id
    :param protocol: a name of :data:`PROTOCOLS` or a :class:`Protocol`
    :param n_episodes: episodes per task
    :param seed: seeds the envs (initial states and, in non-stationary protocols, the task changes)
    :param max_episode_steps: shorter episodes than the family's 1000 steps (for quick checks)
    :param record_latents: also return the trace of ``z`` at every step (models with a context encoder)
    :return: one row per episode (``protocol``, ``split``, ``change_every``, ``task``, ``log_scale`` of the first
        task, ``episode``, ``return``, ``length``, ``task_changes``), and the trace or None: one row per step
        with ``protocol``, ``task``, ``episode``, ``step``, the current task's ``task_index`` and ``log_scale``,
        ``task_changed`` and ``z_0 .. z_{d-1}`` (z of the window ending at the step's observation)
    """
    protocol = _protocol(protocol)
    fixed_z = None
    if protocol.context and _has_encoder(model):
        context = Protocol(f"{protocol.name}:context", protocol.split)
        _, context_trace = run_protocol(
            model, env_id, context, n_episodes, seed + CONTEXT_SEED_OFFSET, max_episode_steps, record_latents=True
        )
        z_cols = [c for c in context_trace.columns if c.startswith("z_")]
        fixed_z = context_trace.groupby(["task", "episode"], sort=True)[z_cols].mean().to_numpy(np.float32)
    tasks = nonstationary_envs.task_set(env_id, protocol.split)
    runs = [(k, e) for k in range(len(tasks)) for e in range(n_episodes)]
    make_kwargs: dict[str, Any] = {"split": protocol.split, "change_every": protocol.change_every}
    if getattr(model, "observe_task", False):  # the oracle: its observations carry the true task parameter
        make_kwargs["observe_task"] = True
    if max_episode_steps is not None:
        make_kwargs["max_episode_steps"] = max_episode_steps
    envs = [gym.make(env_id, **make_kwargs) for _ in runs]
    seeds = [seed * 100_000 + 1000 * e + k for k, e in runs]
    first = [env.reset(seed=s, options={"task": k}) for env, s, (k, _) in zip(envs, seeds, runs, strict=True)]
    obs = np.stack([o for o, _ in first])
    n = len(envs)
    task_index = np.array([info["task"]["index"] for _, info in first])  # the task that produced obs
    log_scale = np.array([info["task"]["log_scale"] for _, info in first])
    returns, lengths, changes = np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    active = np.ones(n, dtype=bool)
    changed = np.zeros(n, dtype=bool)
    state, episode_start = None, np.ones(n, dtype=bool)
    steps: list[dict[str, np.ndarray]] = []  # the trace, one batch of active episodes per step
    while active.any():
        if fixed_z is None:
            actions, state = model.predict(obs, state=state, episode_start=episode_start, deterministic=True)
        else:  # the context protocols: the context episode's z, the same at every step
            actions = model.policy.predict_with_latent(obs, fixed_z)
        episode_start = np.zeros(n, dtype=bool)
        live = np.flatnonzero(active)
        if record_latents:  # a model without a context encoder (Prompt-DT) gets a trace without z columns
            z = fixed_z[live] if fixed_z is not None else _latent_of(model, state[0][live])
            z = np.zeros((len(live), 0), dtype=np.float32) if z is None else z
            steps.append(
                {"run": live, "step": lengths[live].copy(), "task_index": task_index[live].copy()}
                | {"log_scale": log_scale[live].copy(), "task_changed": changed[live].copy(), "z": z}
            )
        for i in live:
            next_obs, reward, terminated, truncated, info = envs[i].step(actions[i])
            returns[i] += float(reward)
            lengths[i] += 1
            # The change happens before the step's physics: the next observation is the new task's first.
            changed[i] = bool(info.get("task_changed", False))
            changes[i] += changed[i]
            task_index[i], log_scale[i] = info["task"]["index"], info["task"]["log_scale"]
            obs[i] = next_obs
            active[i] = not (terminated or truncated)
    for env in envs:
        env.close()
    run_task, run_episode = np.array([k for k, _ in runs]), np.array([e for _, e in runs])
    episodes = pd.DataFrame(
        {
            "protocol": protocol.name,
            "split": protocol.split,
            "change_every": protocol.change_every,
            "task": run_task,
            "log_scale": [tasks[k].log_scale for k in run_task],
            "episode": run_episode,
            "return": returns,
            "length": lengths,
            "task_changes": changes,
        }
    )
    if not steps:
        return episodes, None
    columns = {key: np.concatenate([step[key] for step in steps]) for key in steps[0]}
    trace = pd.DataFrame(
        {
            "protocol": protocol.name,
            "task": run_task[columns["run"]],
            "episode": run_episode[columns["run"]],
            **{key: columns[key] for key in ("step", "task_index", "log_scale", "task_changed")},
            **{f"z_{d}": columns["z"][:, d] for d in range(columns["z"].shape[1])},
        }
    )
    return episodes, trace


def evaluate(
    model: Any,
    env_id: str,
    protocols: Sequence[str | Protocol] = ("iid", "ood", "ns50"),
    return_range: tuple[float, float] | None = None,
    n_episodes: int = 1,
    seed: int = 0,
    max_episode_steps: int | None = None,
    label: str = "DORA",
    record_latents: bool = False,
    progress_bar: bool = False,
) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """Evaluate a model under several protocols, with normalised returns.

    :param model: a trained model (``predict`` with RecurrentPPO's contract)
    :param env_id: a registered family id
    :param protocols: names of :data:`PROTOCOLS`
    :param return_range: ``(R_min, R_max)`` of the offline datasets; default the model's dataset's
    :param n_episodes: episodes per task
    :param seed: the evaluation seed (also recorded in the ``seed`` column)
    :param max_episode_steps: shorter episodes (quick checks only; the paper uses 1000 steps)
    :param label: the method's name in the ``method`` column
    :param record_latents: also return the per-step trace of ``z`` (see :func:`run_protocol`)
    :param progress_bar: show a progress bar over the protocols
    :return: one row per episode, with ``env_id``, ``method``, ``seed``, ``normalized_return``, ``r_min``,
        ``r_max``; and the traces of all protocols (or None)
    :raises ValueError: without a return range, or for an unknown protocol
    """
    if return_range is None:
        dataset = getattr(model, "dataset", None)
        if dataset is None:
            raise ValueError("Pass return_range=(R_min, R_max) of the offline datasets (the model has no dataset).")
        return_range = dataset.return_range()
    frames, traces = [], []
    for protocol in tqdm(protocols, desc=f"evaluate seed {seed}", unit="protocol", disable=not progress_bar):
        episodes, trace = run_protocol(model, env_id, protocol, n_episodes, seed, max_episode_steps, record_latents)
        frames.append(episodes)
        if trace is not None:
            traces.append(trace)
    results = pd.concat(frames, ignore_index=True)
    results.insert(0, "seed", seed)
    results.insert(0, "method", label)
    results.insert(0, "env_id", env_id)
    results["normalized_return"] = normalized_return(results["return"].to_numpy(), *return_range)
    results["r_min"], results["r_max"] = return_range
    return results, (pd.concat(traces, ignore_index=True) if traces else None)


@contextmanager
def seeded_global_numpy(seed: int) -> Iterator[None]:
    """Within the block numpy's global generator is seeded with ``seed``; afterwards it is as the caller had it.

    rliable's bootstraps draw from the global generator (its ``random_state=`` still draws from it too, measured),
    so each estimate is seeded this way.
    """
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _seed_scores(results: pd.DataFrame) -> pd.Series:
    """Each seed's score: its mean normalised return over the protocol's tasks and episodes."""
    keys = ["env_id", "method", "protocol", "seed"]
    return results.groupby(keys, sort=False)["normalized_return"].mean()


def interquartile_means(results: pd.DataFrame, reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """The interquartile mean of the normalised return with its 95% stratified-bootstrap interval (rliable).

    The score matrix of each env, method and protocol is ``(seeds, tasks)`` (episodes of a task averaged), as
    rliable's ``get_interval_estimates`` expects.

    :param results: rows from :func:`evaluate`
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap (numpy's global generator is left as the caller had it)
    :return: one row per env, method and protocol: ``iqm``, ``iqm_low``, ``iqm_high``
    :raises ImportError: without rliable (``pip install "sb3-dora[eval]"``)
    """
    try:
        from rliable import library as rly
        from rliable import metrics
    except ImportError as error:  # an optional dependency: the extra pins the versions rliable works with
        raise ImportError('The interquartile mean needs rliable: pip install "sb3-dora[eval]"') from error
    rows = []
    for (env_id, method, protocol), group in results.groupby(["env_id", "method", "protocol"], sort=False):
        matrix = group.pivot_table(index="seed", columns="task", values="normalized_return", aggfunc="mean")
        scores = {method: matrix.to_numpy(dtype=np.float64)}
        with seeded_global_numpy(seed):
            point, interval = rly.get_interval_estimates(
                scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps
            )
        rows.append(
            {
                "env_id": env_id,
                "method": method,
                "protocol": protocol,
                "iqm": float(point[method][0]),
                "iqm_low": float(interval[method][0, 0]),
                "iqm_high": float(interval[method][1, 0]),
            }
        )
    return pd.DataFrame(rows)


def results_table(results: pd.DataFrame, iqm: pd.DataFrame | None = None) -> str:
    """The paper's table: mean +- std over seeds of the normalised return, per env and method (rows) and
    protocol (columns); with ``iqm``, the interquartile mean and its 95% interval under each cell.

    Each seed's score is its mean over the protocol's tasks and episodes; the std is over seeds (0 for one seed).

    :param results: rows from :func:`evaluate`, possibly of several envs, methods and seeds
    :param iqm: the output of :func:`interquartile_means` for the same results, or None
    :return: a markdown table
    """
    summary = _seed_scores(results).groupby(["env_id", "method", "protocol"], sort=False).agg(["mean", "std", "count"])
    intervals = {} if iqm is None else {(r.env_id, r.method, r.protocol): r for r in iqm.itertuples()}
    protocols = list(dict.fromkeys(results["protocol"]))
    lines = ["| env | method | " + " | ".join(protocols) + " |", "|" + "---|" * (len(protocols) + 2)]
    for (env_id, method), group in summary.groupby(level=[0, 1], sort=False):
        cells = []
        for protocol in protocols:
            if (env_id, method, protocol) not in group.index:
                cells.append("-")
                continue
            row = group.loc[(env_id, method, protocol)]
            std = 0.0 if row["count"] < 2 else row["std"]
            cell = f"{row['mean']:.1f} +- {std:.1f}"
            if (env_id, method, protocol) in intervals:
                r = intervals[(env_id, method, protocol)]
                cell += f" (IQM {r.iqm:.1f} [{r.iqm_low:.1f}, {r.iqm_high:.1f}])"
            cells.append(cell)
        lines.append(f"| {env_id} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
