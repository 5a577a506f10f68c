"""The multi-task offline dataset: every training task's transitions, served as H-windows and transitions.

Window layout (paper, Section 3.4): the context at time ``t`` is ``tau_{t-H:t} = (a_{t-H}, s_{t-H+1}, ...,
a_{t-1}, s_t)``, stored as ``H`` tokens ``concat(s_j, a_{j-1})`` for ``j = t-H+1 .. t``. It never holds ``a_t``.
A window never crosses an episode boundary: positions before the episode's first state are zero tokens (zero
left-padding), and the action before an episode's first state is zero.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

import nonstationary_envs
from sb3_dora.data.storage import (
    DatasetError,
    TaskDataset,
    build_meta,
    episode_bounds,
    load_task_dataset,
    resolve_data_folder,
    task_folders,
)


def load_task_datasets(path: str | os.PathLike) -> list[TaskDataset]:
    """Load every task folder of a collected family (``task_XX``, or ``task-XX-v0`` in a Minari namespace), each
    validated.

    :param path: the folder written by ``sb3-dora collect --out``, or a family's Minari namespace in Minari's root
        (``"sb3-dora/cheetah-gravity"``, written by ``sb3-dora collect`` without ``--out``)
    :return: the task datasets, ordered by task index
    :raises DatasetError: if the folder or namespace is missing, holds no task, or a task is invalid
    """
    path = resolve_data_folder(path)
    folders = task_folders(path)
    if not folders:
        raise DatasetError(
            f"{path} holds no task dataset (task_XX folders): collect data first with `sb3-dora collect --out {path}`."
        )
    return sorted((load_task_dataset(folder) for folder in folders), key=lambda t: t.task_index)


class MultiTaskDataset:
    """One offline dataset per training task, concatenated, with vectorised window sampling.

    All arrays are float32 (observations, actions, rewards) and indexed by a global transition index; the
    task of a transition is ``task_ids[i]`` (its position ``0..n_tasks-1`` in this dataset, ordered by the
    tasks' index in the ``train`` split).

    :param tasks: the tasks' datasets, of one env family, with distinct task indices and identical spaces
    :param history_len: ``H``, the number of tokens in a window
    :param observe_task: append each transition's task parameter ``u`` to its observations (the ``oracle``
        reference row; the data as ``gymnasium.make(id, observe_task=True)`` would have produced them)
    """

    def __init__(self, tasks: Sequence[TaskDataset], history_len: int = 8, observe_task: bool = False) -> None:
        if not tasks:
            raise DatasetError("A multi-task dataset needs at least one task dataset.")
        if int(history_len) < 1:
            raise ValueError(f"history_len must be a positive integer, got {history_len!r}.")
        tasks = sorted(tasks, key=lambda t: t.task_index)
        families = sorted({t.env_id for t in tasks})
        if len(families) > 1:
            raise DatasetError(
                f"The datasets mix env families {families}: a multi-task dataset holds the tasks of one family; "
                "collect each family into its own folder."
            )
        indices = [t.task_index for t in tasks]
        duplicates = sorted({i for i in indices if indices.count(i) > 1})
        if duplicates:
            where = [str(t.path) for t in tasks if t.task_index in duplicates]
            raise DatasetError(f"Task indices {duplicates} appear more than once ({', '.join(where)}): keep one each.")
        first = tasks[0]
        for task in tasks[1:]:
            if task.meta["observation_space"] != first.meta["observation_space"] or (
                task.meta["action_space"] != first.meta["action_space"]
            ):
                raise DatasetError(f"Task {task.task_index} has other spaces than task {first.task_index}.")
        designs = {t.task_index: (t.meta.get("collection") or {}).get("design", "per-task") for t in tasks}
        if len(set(designs.values())) > 1:
            raise DatasetError(
                f"The datasets mix behaviour designs (task: design {designs}): a task's data means something else "
                "in each; collect each design into its own folder."
            )

        self.history_len = int(history_len)
        self.observe_task = bool(observe_task)
        self.tasks = list(tasks)
        self.env_id = first.env_id
        self.observation_space: gym.spaces.Box = first.observation_space
        self.action_space: gym.spaces.Box = first.action_space
        self.task_indices = np.array(indices, dtype=np.int64)
        self.log_scales = np.array([t.meta["task"]["log_scale"] for t in tasks], dtype=np.float64)
        self.multipliers = np.array([t.meta["task"]["multiplier"] for t in tasks], dtype=np.float64)

        def cat(key: str, dtype: Any) -> np.ndarray:
            return np.concatenate([t.arrays[key] for t in tasks]).astype(dtype, copy=False)

        self.counts = np.array([len(t) for t in tasks], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.int64)
        self.task_ids = np.repeat(np.arange(len(tasks)), self.counts)
        base_obs_dim = int(np.prod(first.observation_space.shape))
        self.observations = cat("observations", np.float32).reshape(-1, base_obs_dim)
        self.actions = cat("actions", np.float32).reshape(-1, self.act_dim)
        self.rewards = cat("rewards", np.float32)
        self.next_observations = cat("next_observations", np.float32).reshape(-1, base_obs_dim)
        self.terminated = cat("terminated", bool)
        self.truncated = cat("truncated", bool)
        if self.observe_task:
            u = self.log_scales[self.task_ids].astype(np.float32)[:, None]
            self.observations = np.concatenate([self.observations, u], axis=1)
            self.next_observations = np.concatenate([self.next_observations, u], axis=1)
            self.observation_space = nonstationary_envs.task_observation_space(self.observation_space)
        # Each transition's episode start, so that a window can stop at it without a Python loop per sample.
        # An episode starts after a finished transition and at each task's first transition (a task's
        # unfinished last episode never runs into the next task).
        is_start = np.zeros(len(self.rewards), dtype=bool)
        is_start[1:] = np.logical_or(self.terminated, self.truncated)[:-1]
        is_start[self.offsets] = True
        self.episode_start = np.maximum.accumulate(np.where(is_start, np.arange(len(is_start)), 0))
        self._positions = np.arange(-self.history_len + 1, 1, dtype=np.int64)
        self._replay_order: np.ndarray | None = None  # computed on first use (the authors' growing buffer)

    @classmethod
    def load(cls, path: str | os.PathLike, history_len: int = 8, observe_task: bool = False) -> MultiTaskDataset:
        """Load a family written by ``sb3-dora collect``.

        :param path: the dataset folder, or the family's Minari namespace (``"sb3-dora/cheetah-gravity"``)
        :param history_len: ``H``
        :param observe_task: append the task parameter ``u`` to the observations (the oracle's input)
        :return: the validated multi-task dataset
        """
        return cls(load_task_datasets(path), history_len=history_len, observe_task=observe_task)

    @property
    def n_tasks(self) -> int:
        """Number of training tasks."""
        return len(self.tasks)

    @property
    def obs_dim(self) -> int:
        """Size of a flattened observation."""
        return int(np.prod(self.observation_space.shape))

    @property
    def act_dim(self) -> int:
        """Size of a flattened action."""
        return int(np.prod(self.action_space.shape))

    @property
    def token_dim(self) -> int:
        """Size of one window token ``concat(s_j, a_{j-1})``."""
        return self.obs_dim + self.act_dim

    def __len__(self) -> int:
        return len(self.rewards)

    def return_range(self) -> tuple[float, float]:
        """Lowest and highest finished-episode return over all tasks (the normalised score's R_min, R_max).

        :return: ``(R_min, R_max)``
        :raises DatasetError: if no task holds a finished episode
        """
        returns = [r for t in self.tasks for r in t.meta["episode_returns"]]
        if not returns:
            raise DatasetError("No dataset holds a finished episode: collect more transitions per task.")
        return float(min(returns)), float(max(returns))

    def _history(self, t: np.ndarray, length: int) -> np.ndarray:
        """Tokens ``concat(s_j, a_{j-1})`` for ``j = t-length+1 .. t``, zero before the episode of ``t``."""
        j = t[:, None] + self._positions[self.history_len - length :]
        start = self.episode_start[t][:, None]
        states = np.where((j >= start)[..., None], self.observations[np.maximum(j, 0)], 0.0)
        actions = np.where((j - 1 >= start)[..., None], self.actions[np.maximum(j - 1, 0)], 0.0)
        return np.concatenate([states, actions], axis=-1, dtype=np.float32)

    def windows(self, t: np.ndarray) -> np.ndarray:
        """Windows ending at ``s_t`` for the transitions ``t``.

        :param t: global transition indices, shape ``(B,)``
        :return: float32 array of shape ``(B, H, obs_dim + act_dim)``
        """
        return self._history(np.asarray(t, dtype=np.int64), self.history_len)

    def next_windows(self, t: np.ndarray) -> np.ndarray:
        """Windows ending at ``s_{t+1}`` (the next observation) for the transitions ``t``.

        :param t: global transition indices, shape ``(B,)``
        :return: float32 array of shape ``(B, H, obs_dim + act_dim)``; its last token is ``(s_{t+1}, a_t)``
        """
        t = np.asarray(t, dtype=np.int64)
        last = np.concatenate([self.next_observations[t], self.actions[t]], axis=-1)[:, None]
        return np.concatenate([self._history(t, self.history_len - 1), last], axis=1)

    def replay_order(self) -> np.ndarray:
        """Every transition in the order the DORA authors' encoder buffer receives them: whole episodes,
        round-robin over the tasks (each task's first episode, then each task's second, ...).

        :return: global transition indices, a permutation of ``range(len(self))``
        """
        starts = np.flatnonzero(self.episode_start == np.arange(len(self)))
        # Each episode's rank within its task (tasks are contiguous and ordered: count from the task's first),
        # then each transition's episode rank: one stable sort by (rank, task) keeps the episodes whole.
        task_of = self.task_ids[starts]
        rank = np.arange(len(starts)) - np.searchsorted(task_of, task_of)
        episode_rank = rank[np.searchsorted(starts, np.arange(len(self)), side="right") - 1]
        return np.lexsort((np.arange(len(self)), self.task_ids, episode_rank))

    def sample_indices(self, batch_size: int, rng: np.random.Generator, buffer_size: int | None = None) -> np.ndarray:
        """Transition indices drawn as Algorithm 1 does: a task uniformly, then a transition uniformly within it.

        :param batch_size: number of indices
        :param rng: the random generator
        :param buffer_size: draw uniformly from the first ``buffer_size`` transitions of :meth:`replay_order`
            instead (the authors' growing encoder buffer); None: the whole dataset, task first
        :return: global transition indices, shape ``(batch_size,)``
        """
        if buffer_size is not None:
            if self._replay_order is None:
                self._replay_order = self.replay_order()
            size = min(max(int(buffer_size), 1), len(self))
            return self._replay_order[rng.integers(size, size=batch_size)]
        task = rng.integers(self.n_tasks, size=batch_size)
        return self.offsets[task] + (rng.random(batch_size) * self.counts[task]).astype(np.int64)

    def sample_windows(
        self, batch_size: int, rng: np.random.Generator, buffer_size: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """A batch for encoder training (Algorithm 1).

        :param batch_size: number of windows
        :param rng: the random generator
        :param buffer_size: see :meth:`sample_indices`
        :return: windows of shape ``(B, H, token_dim)`` and their task ids ``(B,)``
        """
        t = self.sample_indices(batch_size, rng, buffer_size)
        return self.windows(t), self.task_ids[t]

    def subset(
        self, tasks: Sequence[int] | None = None, fraction: float = 1.0, mode: str = "first", seed: int = 0
    ) -> MultiTaskDataset:
        """Some of the tasks and part of each task's data, for the paper's studies (Table 5: half the data;
        Table 6: 5 or 8 training tasks), taken from the collected data, never collected again.

        :param tasks: indices in the ``train`` split of the tasks to keep (default all)
        :param fraction: share of each task's transitions to keep, in ``(0, 1]``
        :param mode: ``"first"`` (default): the first ``fraction`` of each task's transitions in collection order
            (the earlier, weaker part of the SAC replay buffer; the last episode kept may be cut, as the data's
            last episode may be); ``"random"``: a seeded random choice of whole finished episodes, in their
            order, until ``fraction`` of the transitions are kept
        :param seed: the seed of ``"random"``
        :return: a new dataset with the same history length and observations
        :raises ValueError: for unknown task indices, a fraction outside ``(0, 1]`` or an unknown mode
        """
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"fraction must be in (0, 1], got {fraction}.")
        if mode not in ("first", "random"):
            raise ValueError(f"Unknown mode {mode!r}: use 'first' or 'random'.")
        have = [t.task_index for t in self.tasks]
        chosen = have if tasks is None else [int(k) for k in tasks]
        missing = sorted(set(chosen) - set(have))
        if missing or not chosen:
            raise ValueError(f"The dataset has no task(s) {missing or chosen}: its tasks are {have}.")
        kept = [_task_fraction(t, fraction, mode, seed) for t in self.tasks if t.task_index in chosen]
        return MultiTaskDataset(kept, self.history_len, observe_task=self.observe_task)

    def sample_transitions(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """A batch for the policy stage: transitions with the windows ending at ``s_t`` and at ``s_{t+1}``.

        :param batch_size: number of transitions
        :param rng: the random generator
        :return: ``observations``, ``actions``, ``rewards``, ``next_observations``, ``terminated``, ``windows``,
            ``next_windows``, ``task_ids`` and ``indices``
        """
        t = self.sample_indices(batch_size, rng)
        return {
            "observations": self.observations[t],
            "actions": self.actions[t],
            "rewards": self.rewards[t],
            "next_observations": self.next_observations[t],
            "terminated": self.terminated[t],
            "windows": self.windows(t),
            "next_windows": self.next_windows(t),
            "task_ids": self.task_ids[t],
            "indices": t,
        }


def _task_fraction(task: TaskDataset, fraction: float, mode: str, seed: int) -> TaskDataset:
    """``fraction`` of one task's transitions (see :meth:`MultiTaskDataset.subset`), with its metadata rebuilt."""
    if fraction == 1.0:
        return task
    n = len(task.arrays["rewards"])
    target = max(1, round(fraction * n))
    if mode == "first":
        rows = np.arange(target)
    else:
        done = np.logical_or(task.arrays["terminated"], task.arrays["truncated"])
        bounds = [(s, e) for s, e in episode_bounds(task.arrays["terminated"], task.arrays["truncated"]) if done[e - 1]]
        if not bounds:
            raise DatasetError(f"Task {task.task_index} has no finished episode to choose from: use mode='first'.")
        order = np.random.default_rng([int(seed), task.task_index]).permutation(len(bounds))
        sizes = np.array([e - s for s, e in bounds])[order]
        chosen = np.sort(order[: int(np.searchsorted(np.cumsum(sizes), target)) + 1])
        rows = np.concatenate([np.arange(*bounds[i]) for i in chosen])
    arrays = {key: value[rows] for key, value in task.arrays.items()}
    meta = dict(task.meta)
    meta["collection"] = {**meta["collection"], "subset": {"fraction": fraction, "mode": mode, "seed": int(seed)}}
    rebuilt = build_meta(
        arrays,
        meta["env_id"],
        meta["env_kwargs"],
        meta["task"],
        task.observation_space,
        task.action_space,
        meta["collection"],
    )
    return TaskDataset(arrays=arrays, meta={**meta, **rebuilt}, path=task.path)
