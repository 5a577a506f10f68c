"""Behaviour-data collection: SB3's SAC trained on each training task, every transition it experiences kept.

The paper's datasets are the replay buffers of one SAC agent per training task (SPEC 3): a mix of policies from
random (the first ``learning_starts`` steps) to good, and a different behaviour policy in every task. Here a
wrapper records each transition exactly as the env produced it (terminated and truncated kept apart, the true
final observation kept), which is what the replay buffer holds, up to ``n_transitions``.

Tasks run in worker processes with one torch thread each, so the data do not depend on ``n_jobs``. A task is
written atomically when it is complete; a re-run skips finished tasks and collects the rest. An unfinished task
writes a checkpoint every N steps or M minutes and on Ctrl-C or SIGTERM (:mod:`sb3_dora.data.sac_checkpoint`),
and a re-run goes on from it to the data an uninterrupted run gives.
"""

from __future__ import annotations

import copy
import inspect
import json
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from tqdm.auto import tqdm

import nonstationary_envs
from sb3_dora.backends import Backend, Job, Notify, make_backend, torch_threads
from sb3_dora.checkpoint import CHECKPOINT_EVERY_MINUTES, CHECKPOINT_EVERY_STEPS, Checkpointer, load_latest
from sb3_dora.checkpoint import report as report_notes
from sb3_dora.config import default_config_path, load_hyperparams
from sb3_dora.data.sac_checkpoint import (
    CHECKPOINT_DIR,
    CheckpointBetweenRollouts,
    check_task_checkpoints,
    load_task_state,
    save_task_state,
    task_checkpoint_files,
    task_checkpoint_path,
)
from sb3_dora.data.storage import (
    META_FILE,
    MODEL_FILE,
    STORAGE_FORMATS,
    DatasetError,
    build_meta,
    describe_differences,
    task_dir_name,
    write_task_dataset,
)

#: rl-zoo keys that change the env or the training loop, which collection does not support.
_UNSUPPORTED_ZOO_KEYS = ("normalize", "n_envs", "env_wrapper", "vec_env_wrapper", "frame_stack", "callback")
_SAC_ARGS = set(inspect.signature(SAC.__init__).parameters) - {"self", "policy", "env", "seed", "verbose"}


class TransitionRecorder(gym.Wrapper):
    """Record every transition ``(s, a, r, s', terminated, truncated)`` into preallocated arrays.

    :param env: the env to record
    :param capacity: the number of transitions kept; later steps pass through unrecorded
    """

    def __init__(self, env: gym.Env, capacity: int) -> None:
        super().__init__(env)
        obs_space, act_space = env.observation_space, env.action_space
        self.capacity = int(capacity)
        self.size = 0
        self.arrays = {
            "observations": np.zeros((capacity, *obs_space.shape), dtype=obs_space.dtype),
            "actions": np.zeros((capacity, *act_space.shape), dtype=act_space.dtype),
            "rewards": np.zeros(capacity, dtype=np.float32),
            "next_observations": np.zeros((capacity, *obs_space.shape), dtype=obs_space.dtype),
            "terminated": np.zeros(capacity, dtype=bool),
            "truncated": np.zeros(capacity, dtype=bool),
        }
        self._last_obs: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._last_obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.size < self.capacity:
            i = self.size
            self.arrays["observations"][i] = self._last_obs
            self.arrays["actions"][i] = action
            self.arrays["rewards"][i] = reward
            self.arrays["next_observations"][i] = obs
            self.arrays["terminated"][i] = terminated
            self.arrays["truncated"][i] = truncated
            self.size += 1
        self._last_obs = obs
        return obs, reward, terminated, truncated, info

    def recorded(self) -> dict[str, np.ndarray]:
        """:return: the recorded transitions (views of the first ``size`` rows)."""
        return {key: array[: self.size] for key, array in self.arrays.items()}


def record_rollouts(
    env: gym.Env,
    n_transitions: int,
    policy: Callable[[np.ndarray], np.ndarray] | None = None,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Run a policy in an env and record ``n_transitions`` transitions, resetting at each episode end.

    :param env: the env (e.g. ``gymnasium.make(ID, split="iid", task=k)``)
    :param n_transitions: transitions to record
    :param policy: maps an observation to an action; default uniformly random actions
    :param seed: seeds the env and the random actions
    :return: the per-transition arrays, as a task dataset stores them
    """
    recorder = TransitionRecorder(env, n_transitions)
    recorder.action_space.seed(seed)
    obs, _ = recorder.reset(seed=seed)
    while recorder.size < n_transitions:
        action = recorder.action_space.sample() if policy is None else policy(obs)
        obs, _, terminated, truncated, _ = recorder.step(action)
        if terminated or truncated:
            obs, _ = recorder.reset()
    return {key: array.copy() for key, array in recorder.recorded().items()}


class _ReportProgress(BaseCallback):
    """Report the number of new env steps to ``report`` every ``every`` steps."""

    def __init__(self, report: Callable[[int], None], every: int = 500) -> None:
        super().__init__()
        self.report = report
        self.every = every
        self._reported = 0

    def _on_step(self) -> bool:
        if self.num_timesteps - self._reported >= self.every:
            self.report(self.num_timesteps - self._reported)
            self._reported = self.num_timesteps
        return True

    def _on_training_end(self) -> None:
        self.report(self.num_timesteps - self._reported)
        self._reported = self.num_timesteps


def sac_hyperparams(hyperparams: dict[str, Any]) -> tuple[int, str, dict[str, Any]]:
    """Split an rl-zoo SAC entry into the budget, the policy and the keyword arguments of ``SAC``.

    :param hyperparams: one env id's entry of ``zoo_configs/sac.yml``
    :return: ``n_timesteps``, the policy name and the remaining ``SAC`` keyword arguments
    :raises ValueError: for keys that collection does not support or that ``SAC`` does not take
    """
    kwargs = copy.deepcopy(hyperparams)  # SAC writes into policy_kwargs; the config must stay as it was read
    n_timesteps = int(float(kwargs.pop("n_timesteps")))
    policy = kwargs.pop("policy", "MlpPolicy")
    unsupported = [k for k in kwargs if k in _UNSUPPORTED_ZOO_KEYS]
    if unsupported:
        raise ValueError(f"Collection does not support the rl-zoo keys {unsupported}: remove them from the config.")
    unknown = sorted(set(kwargs) - _SAC_ARGS)
    if unknown:
        raise ValueError(f"Unknown SAC hyperparameters {unknown}: see stable_baselines3.SAC for the allowed ones.")
    for key, value in kwargs.items():
        if isinstance(value, str) and value.startswith("lin_"):
            raise ValueError(f"Schedules such as {key}={value!r} are not supported: give a constant.")
    return n_timesteps, policy, kwargs


def task_seed(seed: int, task: int) -> int:
    """:return: the seed of one task's SAC run, derived from the collection seed and the task index."""
    return int(np.random.SeedSequence([int(seed), int(task)]).generate_state(1)[0] % (2**31))


def collect_task(
    env_id: str,
    task: int,
    out: str | os.PathLike,
    n_transitions: int,
    seed: int,
    hyperparams: dict[str, Any],
    storage: str = "minari",
    report: Callable[[int], None] | None = None,
    checkpoint: dict[str, Any] | None = None,
    on_checkpoint: Callable[[Path], None] | None = None,
) -> Path:
    """Train SAC on one training task and write its transitions as ``out/task_XX``.

    The task goes on from its checkpoint (``out/checkpoints/task_XX.zip``, else the previous one) when there is
    one, writes one every ``checkpoint["every_steps"]`` SAC steps or ``checkpoint["every_minutes"]`` and on Ctrl-C
    or SIGTERM, and removes it once the dataset is written.

    :param env_id: a registered family id
    :param task: index of the task in the ``train`` split
    :param out: the dataset folder
    :param n_transitions: transitions kept (SAC trains for exactly this many env steps)
    :param seed: the collection seed (the task's own seed is derived from it)
    :param hyperparams: the env id's entry of the SAC config
    :param storage: ``"minari"`` or ``"npz"``
    :param report: called with the number of new env steps, for progress bars
    :param checkpoint: ``every_steps`` and ``every_minutes`` (None for none), default 10,000 steps or 10 minutes
    :param on_checkpoint: called with the checkpoint's path after each checkpoint is written
    :return: the task's folder
    :raises DatasetError: if the task's checkpoint was written with other settings
    """
    _, policy, sac_kwargs = sac_hyperparams(hyperparams)
    env_kwargs = {"split": "train", "task": int(task)}
    run_seed = task_seed(seed, task)
    settings = task_settings(env_id, task, n_transitions, seed, hyperparams)
    check_task_checkpoints(out, task, settings)
    every = {"every_steps": CHECKPOINT_EVERY_STEPS, "every_minutes": CHECKPOINT_EVERY_MINUTES, **(checkpoint or {})}
    ckpt = task_checkpoint_path(out, task)
    with torch_threads(1):  # the data do not depend on the backend
        model, notes = load_latest(ckpt, lambda path: load_task_state(path, device=sac_kwargs.get("device", "auto")))
        report_notes(notes)
        if model is None:
            env = TransitionRecorder(gym.make(env_id, **env_kwargs), n_transitions)
            model = SAC(policy, env, seed=run_seed, verbose=0, **sac_kwargs)
        recorder = _recorder(model)  # SAC's env wraps it; a resumed model's is the checkpoint's
        checkpointer = Checkpointer(
            ckpt,
            save=lambda path: save_task_state(model, path, settings),
            on_write=on_checkpoint,
            resume_hint="run the same command again to go on from there.",
            **every,
        )
        callbacks = [CheckpointBetweenRollouts(checkpointer)]
        if report is not None:
            callbacks.append(_ReportProgress(report))
        with checkpointer:
            model.learn(
                total_timesteps=n_transitions - model.num_timesteps,
                callback=CallbackList(callbacks),
                reset_num_timesteps=False,  # a fresh model resets its env all the same: it has no last observation
                progress_bar=False,
            )
    task_info = recorder.env.get_wrapper_attr("task").to_dict()
    task_info["parameter"] = nonstationary_envs.parameter_name(env_id)
    collection = {
        "algorithm": "SAC",
        "library": "stable-baselines3",
        "hyperparameters": dict(hyperparams),
        "seed": int(seed),
        "task_seed": run_seed,
        "n_transitions": int(n_transitions),
        "versions": _versions(),
    }
    arrays = recorder.recorded()
    meta = build_meta(
        arrays, env_id, env_kwargs, task_info, recorder.observation_space, recorder.action_space, collection
    )
    folder = write_task_dataset(out, arrays, meta, storage=storage, extra_files={MODEL_FILE: model.save})
    for path in task_checkpoint_files(task):  # only once the dataset is in place
        (Path(out) / path).unlink(missing_ok=True)
    return folder


def task_settings(env_id: str, task: int, n_transitions: int, seed: int, hyperparams: dict[str, Any]) -> dict:
    """:return: what identifies a task's collection, as its checkpoint records it (JSON-compatible)."""
    return json.loads(
        json.dumps(
            {
                "env": env_id,
                "task": int(task),
                "transitions": int(n_transitions),
                "seed": int(seed),
                "hyperparameters": hyperparams,
            }
        )
    )


def _recorder(model: SAC) -> TransitionRecorder:
    """:return: the :class:`TransitionRecorder` inside SAC's (vectorised, monitored) env."""
    env = model.get_env().envs[0]
    while not isinstance(env, TransitionRecorder):
        env = env.env
    return env


def _versions() -> dict[str, str]:
    import mujoco
    import stable_baselines3

    return {
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "gymnasium": gym.__version__,
        "mujoco": mujoco.__version__,
        "nonstationary_envs": nonstationary_envs.__version__,
    }


def _remove_stale_temporaries(out: Path) -> None:
    """Delete temporary folders left by interrupted runs whose process is gone."""
    for path in out.glob(".tmp-*"):
        try:
            pid = int(path.name.split("-")[2])
            os.kill(pid, 0)
        except (IndexError, ValueError, ProcessLookupError):
            shutil.rmtree(path, ignore_errors=True)
        except PermissionError:  # alive, owned by someone else
            pass


def _check_finished(folder: Path, env_id: str, n_transitions: int, seed: int, hyperparams: dict[str, Any]) -> None:
    meta = json.loads((folder / META_FILE).read_text())
    before = {
        "env": meta["env_id"],
        "transitions": meta["collection"]["n_transitions"],
        "seed": meta["collection"]["seed"],
        "hyperparameters": meta["collection"]["hyperparameters"],
    }
    now = {"env": env_id, "transitions": n_transitions, "seed": seed, "hyperparameters": hyperparams}
    details = describe_differences(before, now)
    if details:
        raise DatasetError(
            f"{folder} was collected with other settings ({details}): use another --out, or delete {folder} "
            "to collect it again."
        )


def _collect_job(root: Path, kwargs: dict[str, Any], notify: Notify) -> None:
    sent = task_checkpoint_files(kwargs["task"])  # a remote worker's checkpoints come home as they are written
    collect_task(out=root, report=notify.progress, on_checkpoint=lambda _: notify.files(sent), **kwargs)


def collect(
    env_id: str,
    out: str | os.PathLike,
    tasks: Sequence[int] | None = None,
    transitions: int | None = None,
    n_jobs: int = 1,
    seed: int = 0,
    storage: str = "minari",
    config: str | os.PathLike | None = None,
    overrides: dict[str, Any] | None = None,
    progress_bar: bool = True,
    backend: Backend | None = None,
    checkpoint: dict[str, Any] | None = None,
) -> list[Path]:
    """Collect one offline dataset per training task (``sb3-dora collect``).

    :param env_id: a registered family id, e.g. ``"DoraPendulumGravity-v0"``
    :param out: the dataset folder (created if needed)
    :param tasks: indices of the ``train`` tasks to collect, default all 10
    :param transitions: transitions per task, default the config's ``n_timesteps`` (the paper's budget)
    :param n_jobs: tasks collected in parallel worker processes
    :param seed: the collection seed: the same seed gives the same data
    :param storage: ``"minari"`` (default) or ``"npz"``
    :param config: an rl-zoo SAC config, default the packaged ``zoo_configs/sac.yml``
    :param overrides: entries replacing the config's (e.g. a preset's smaller ``policy_kwargs``)
    :param progress_bar: show a progress bar over all transitions
    :param backend: where the tasks run (:mod:`sb3_dora.backends`), default ``n_jobs`` local processes
    :param checkpoint: how often an unfinished task writes its checkpoint: ``every_steps`` SAC steps and
        ``every_minutes`` (None for none), default 10,000 steps or 10 minutes; an interrupted task goes on from it
    :return: the folders of all requested tasks (collected now or before)
    :raises ValueError: for bad arguments; :class:`DatasetError` when ``out`` holds other data or other settings'
        checkpoints
    """
    nonstationary_envs.task_set(env_id, "train")  # validates the id
    if storage not in STORAGE_FORMATS:
        raise ValueError(f"Unknown storage {storage!r}: the allowed storages are {', '.join(STORAGE_FORMATS)}.")
    if int(n_jobs) < 1:
        raise ValueError(f"n_jobs must be at least 1, got {n_jobs}.")
    hyperparams = {**load_hyperparams(env_id, config or default_config_path("sac")), **(overrides or {})}
    budget, _, _ = sac_hyperparams(hyperparams)
    n_transitions = int(transitions if transitions is not None else budget)
    if n_transitions < 1:
        raise ValueError(f"transitions must be at least 1, got {transitions}.")
    tasks = list(range(nonstationary_envs.N_TASKS)) if tasks is None else [int(k) for k in tasks]
    for k in tasks:
        nonstationary_envs.tasks.check_task_index(k, "train")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"Task indices repeat in {tasks}.")

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(out)
    folders = {k: out / task_dir_name(k) for k in tasks}
    todo = []
    for k, folder in folders.items():
        if (folder / META_FILE).is_file():
            _check_finished(folder, env_id, n_transitions, seed, hyperparams)
        else:
            check_task_checkpoints(out, k, task_settings(env_id, k, n_transitions, seed, hyperparams))
            todo.append(k)
    if not todo:
        return list(folders.values())

    kwargs = dict(
        env_id=env_id,
        n_transitions=n_transitions,
        seed=seed,
        hyperparams=hyperparams,
        storage=storage,
        checkpoint=checkpoint,
    )
    jobs = [
        Job(
            f"collect task {k}",
            _collect_job,
            args=({**kwargs, "task": k},),
            reads=tuple(task_checkpoint_files(k)),
            # The dataset lands before the checkpoints' removal (removals land last).
            writes=(*task_checkpoint_files(k), task_dir_name(k)),
            units=n_transitions,
        )
        for k in todo
    ]
    bar = tqdm(
        total=len(todo) * n_transitions,
        unit="transition",
        desc=f"collect {len(todo)} task(s)",
        disable=not progress_bar,
        smoothing=0.05,
    )
    with bar:
        (backend or make_backend("local", min(int(n_jobs), len(jobs)))).run(out, jobs, bar)
    checkpoints = out / CHECKPOINT_DIR
    if checkpoints.is_dir() and not any(checkpoints.iterdir()):
        checkpoints.rmdir()
    return list(folders.values())
