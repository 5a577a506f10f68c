"""Behaviour-data collection: SB3's SAC trained on the training tasks, every transition it experiences kept.

Two behaviour designs (:data:`BEHAVIOUR_DESIGNS`), stored in each task's ``meta.json`` and part of the data's
identity:

- ``per-task`` (default, the paper's): the datasets are the replay buffers of one SAC agent per training task, a
  mix of policies from random (the first ``learning_starts`` steps) to good, and a different behaviour policy in
  every task. The task then also identifies the behaviour policy: a context that carries the task carries the
  policy, and a contextual offline learner can be held near each task's own, maybe weaker, behaviour.
- ``shared``: one SAC agent over all the training tasks, the task redrawn uniformly at every episode among the
  tasks whose data is not yet complete (domain randomisation), its experience split by task into the same per-task
  datasets. Every task's data comes from the same sequence of policies, so the task no longer identifies the
  behaviour: what a context gains over no context is the dynamics'. A task's last episode is cut when its
  ``n_transitions`` are in (SAC sees a truncation there), so SAC runs exactly ``n_tasks * n_transitions`` steps.
  With ``shared_runs=R`` (beyond the paper), R such runs of ``n_tasks * n_transitions / R`` steps each give every
  task ``n_transitions / R`` transitions apiece: with R = n_tasks each run is as long as a per-task run, so the
  behaviour's quality matches the per-task design's while the task still does not identify the behaviour (one long
  shared run learns far more than ten short ones, which confounds a comparison of the two designs otherwise).

A wrapper records each transition exactly as the env produced it (terminated and truncated kept apart, the true
final observation kept), which is what the replay buffer holds, up to ``n_transitions`` per task.

Per-task tasks run in worker processes with one torch thread each, so the data do not depend on ``n_jobs``; the
shared design is one SAC run, one job. A task is
written atomically when it is complete; a re-run skips finished tasks and collects the rest. An unfinished task
writes a checkpoint every N steps or M minutes and on Ctrl-C or SIGTERM (:mod:`sb3_dora.data.sac_checkpoint`),
and a re-run goes on from it to the data an uninterrupted run gives.

Why one module of this length: both behaviour designs (and the shared design's several runs) share the
recorders, the SAC training loop with its checkpoints, the identity checks and the dataset writes; split, each
design would need the others' internals.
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
from sb3_dora.atomic import written_atomically
from sb3_dora.backends import Backend, Job, Notify, make_backend, torch_threads
from sb3_dora.checkpoint import CHECKPOINT_EVERY_MINUTES, CHECKPOINT_EVERY_STEPS, Checkpointer, load_latest
from sb3_dora.checkpoint import report as report_notes
from sb3_dora.config import default_config_path, load_hyperparams
from sb3_dora.data.sac_checkpoint import (
    CHECKPOINT_DIR,
    CheckpointBetweenRollouts,
    check_checkpoints,
    check_task_checkpoints,
    checkpoint_files,
    load_task_state,
    save_task_state,
    task_checkpoint_files,
    task_checkpoint_path,
)
from sb3_dora.data.storage import (
    ARRAY_KEYS,
    BEHAVIOUR_DESIGNS,
    META_FILE,
    MODEL_FILE,
    STORAGE_FORMATS,
    DatasetError,
    build_meta,
    describe_differences,
    family_namespace,
    minari_root,
    task_dir_name,
    update_reference_scores,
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
        self.arrays = _empty_arrays(obs_space, act_space, self.capacity)
        self._last_obs: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._last_obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.size < self.capacity:
            _put(self.arrays, self.size, (self._last_obs, action, reward, obs, terminated, truncated))
            self.size += 1
        self._last_obs = obs
        return obs, reward, terminated, truncated, info

    def recorded(self) -> dict[str, np.ndarray]:
        """:return: the recorded transitions (views of the first ``size`` rows)."""
        return {key: array[: self.size] for key, array in self.arrays.items()}


def _empty_arrays(obs_space: gym.spaces.Box, act_space: gym.spaces.Box, capacity: int) -> dict[str, np.ndarray]:
    return {
        "observations": np.zeros((capacity, *obs_space.shape), dtype=obs_space.dtype),
        "actions": np.zeros((capacity, *act_space.shape), dtype=act_space.dtype),
        "rewards": np.zeros(capacity, dtype=np.float32),
        "next_observations": np.zeros((capacity, *obs_space.shape), dtype=obs_space.dtype),
        "terminated": np.zeros(capacity, dtype=bool),
        "truncated": np.zeros(capacity, dtype=bool),
    }


def _put(arrays: dict[str, np.ndarray], i: int, transition: tuple[Any, ...]) -> None:
    for key, value in zip(ARRAY_KEYS, transition, strict=True):
        arrays[key][i] = value


class SharedBehaviourRecorder(gym.Wrapper):
    """The shared design's env: every reset draws a task among those whose data is not complete, and every
    transition is recorded into its task's arrays.

    The draw is uniform over the open tasks, from a generator of the wrapper's own (seeded by ``seed``), so it
    never shifts the env's or SAC's random streams. When a task's ``capacity`` transitions are in, the episode is
    cut there: the recorded transition keeps the env's own flags (an unfinished last episode, as a per-task
    dataset's), and SAC is told ``truncated`` so that it resets into an open task.

    After the last task is complete, a reset (SAC's VecEnv resets after every episode's end) stays in the last
    task and records nothing.

    :param env: a family's env made with ``split="train"`` (``reset(options={"task": k})`` picks the task)
    :param tasks: the training tasks that share the run
    :param capacity: transitions kept per task
    :param seed: seeds the task draws
    """

    def __init__(self, env: gym.Env, tasks: Sequence[int], capacity: int, seed: int) -> None:
        super().__init__(env)
        self.tasks = [int(k) for k in tasks]
        self.capacity = int(capacity)
        self.sizes = dict.fromkeys(self.tasks, 0)
        self.arrays = {k: _empty_arrays(env.observation_space, env.action_space, self.capacity) for k in self.tasks}
        self.current: int | None = None
        self._task_rng = np.random.default_rng([int(seed), 0x5EED])
        self._last_obs: np.ndarray | None = None

    @property
    def open_tasks(self) -> list[int]:
        """:return: the tasks whose data is not complete yet, in the order given."""
        return [k for k in self.tasks if self.sizes[k] < self.capacity]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        open_tasks = self.open_tasks
        if open_tasks:
            self.current = open_tasks[int(self._task_rng.integers(len(open_tasks)))]
        # else every task is complete (SAC's VecEnv resets after the last step): the last task again, unrecorded
        obs, info = self.env.reset(seed=seed, options={**(options or {}), "task": self.current})
        self._last_obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        task = self.current
        if self.sizes[task] < self.capacity:
            _put(self.arrays[task], self.sizes[task], (self._last_obs, action, reward, obs, terminated, truncated))
            self.sizes[task] += 1
        if self.sizes[task] == self.capacity:
            truncated = True  # this task is complete: the next episode goes to an open one
        self._last_obs = obs
        return obs, reward, terminated, truncated, info

    def recorded(self, task: int) -> dict[str, np.ndarray]:
        """:return: one task's recorded transitions (views of its first rows)."""
        return {key: array[: self.sizes[task]] for key, array in self.arrays[task].items()}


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
    namespace: str | None = None,
    minari_names: bool = False,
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
    :param namespace: the Minari namespace of the datasets' ids, default the family's
    :param minari_names: name the task folders ``task-XX-v0`` (``out`` is the namespace's folder in Minari's root)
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

    def make_env() -> gym.Env:
        return TransitionRecorder(gym.make(env_id, **env_kwargs), n_transitions)

    model = _train_sac(
        make_env,
        policy,
        sac_kwargs,
        run_seed,
        n_transitions,
        task_checkpoint_path(out, task),
        settings,
        report,
        checkpoint,
        on_checkpoint,
    )
    recorder = _recorder(model, TransitionRecorder)  # SAC's env wraps it; a resumed model's is the checkpoint's
    task_info = recorder.env.get_wrapper_attr("task").to_dict()
    task_info["parameter"] = nonstationary_envs.parameter_name(env_id)
    collection = _collection_meta("per-task", hyperparams, seed, run_seed, n_transitions)
    arrays = recorder.recorded()
    layout = dict(storage=storage, namespace=namespace, minari_names=minari_names)
    folder = _write_task(out, recorder, arrays, env_id, env_kwargs, task_info, collection, model, layout)
    for path in task_checkpoint_files(task):  # only once the dataset is in place
        (Path(out) / path).unlink(missing_ok=True)
    return folder


def collect_shared(
    env_id: str,
    tasks: Sequence[int],
    out: str | os.PathLike,
    n_transitions: int,
    seed: int,
    hyperparams: dict[str, Any],
    storage: str = "minari",
    namespace: str | None = None,
    minari_names: bool = False,
    report: Callable[[int], None] | None = None,
    checkpoint: dict[str, Any] | None = None,
    on_checkpoint: Callable[[Path], None] | None = None,
) -> list[Path]:
    """The shared behaviour design: one SAC run over ``tasks``, the task redrawn at every episode, its transitions
    written as one dataset per task (``out/task_XX``, each with the run's final SAC model).

    SAC runs ``len(tasks) * n_transitions`` steps (:class:`SharedBehaviourRecorder`). The run checkpoints and
    resumes as a per-task one does (``out/checkpoints/shared.zip``); tasks already written are kept.

    :param env_id: a registered family id
    :param tasks: indices of the ``train`` tasks that share the run
    :param out: the dataset folder
    :param n_transitions: transitions kept per task
    :param seed: the collection seed (the run's own seed and the task draws are derived from it)
    :param hyperparams: the env id's entry of the SAC config
    :param storage: ``"minari"`` or ``"npz"``
    :param namespace: the Minari namespace of the datasets' ids, default the family's
    :param minari_names: name the task folders ``task-XX-v0`` (``out`` is the namespace's folder in Minari's root)
    :param report: called with the number of new env steps, for progress bars
    :param checkpoint: ``every_steps`` and ``every_minutes`` (None for none), default 10,000 steps or 10 minutes
    :param on_checkpoint: called with the checkpoint's path after each checkpoint is written
    :return: the tasks' folders
    :raises DatasetError: if the run's checkpoint was written with other settings
    """
    _, policy, sac_kwargs = sac_hyperparams(hyperparams)
    tasks = [int(k) for k in tasks]
    run_seed = shared_seed(seed)
    settings = shared_settings(env_id, tasks, n_transitions, seed, hyperparams)
    ckpt = shared_checkpoint_path(out)
    check_checkpoints(ckpt, settings)

    def make_env() -> gym.Env:
        return SharedBehaviourRecorder(gym.make(env_id, split="train"), tasks, n_transitions, run_seed)

    model = _train_sac(
        make_env,
        policy,
        sac_kwargs,
        run_seed,
        len(tasks) * n_transitions,
        ckpt,
        settings,
        report,
        checkpoint,
        on_checkpoint,
    )
    recorder = _recorder(model, SharedBehaviourRecorder)
    collection = {**_collection_meta("shared", hyperparams, seed, run_seed, n_transitions), "tasks": tasks}
    train_tasks = nonstationary_envs.task_set(env_id, "train")
    folders = []
    for k in tasks:
        folder = Path(out) / task_dir_name(k, minari_names)
        if not (folder / META_FILE).is_file():  # a rerun after an interruption among the writes
            task_info = {**train_tasks[k].to_dict(), "parameter": nonstationary_envs.parameter_name(env_id)}
            arrays = recorder.recorded(k)
            env_kwargs = {"split": "train", "task": k}  # the env whose dynamics made this task's transitions
            layout = dict(storage=storage, namespace=namespace, minari_names=minari_names)
            folder = _write_task(out, recorder, arrays, env_id, env_kwargs, task_info, collection, model, layout)
        folders.append(folder)
    for path in checkpoint_files(ckpt.relative_to(out)):  # only once every dataset is in place
        (Path(out) / path).unlink(missing_ok=True)
    return folders


def shared_part_sizes(n_transitions: int, runs: int) -> list[int]:
    """
    :return: the transitions per task that each of ``runs`` shared runs records (they add up to
        ``n_transitions``; the first runs take one more when it does not divide).
    """
    base, extra = divmod(int(n_transitions), int(runs))
    return [base + (1 if run < extra else 0) for run in range(int(runs))]


def shared_part_path(out: str | os.PathLike, run: int) -> Path:
    """
    :return: where a finished run of a multi-run shared design keeps its recorded transitions until every run is
        finished (its final SAC model beside it, ``..._sac.zip``).
    """
    return Path(out) / CHECKPOINT_DIR / f"shared_{int(run)}.npz"


def _part_model_path(part: Path) -> Path:
    return part.with_name(f"{part.stem}_sac.zip")


def check_shared_part(part: Path, settings: dict[str, Any]) -> None:
    """Refuse a finished run's part recorded with other settings (a collection of before into the same folder).

    :raises DatasetError: naming the part and the fix
    """
    with np.load(part) as stored:
        recorded = json.loads(str(stored["settings"]))
    details = describe_differences(recorded, settings)
    if details:
        raise DatasetError(
            f"{part} is a shared run's part recorded with other settings ({details}): collect into another folder "
            f"(--out), or delete {part.parent} to collect the runs again."
        )


def _remove_shared_parts(out: Path, runs: int) -> None:
    """Remove every run's part, final model and checkpoints (once the tasks are written, or left over from an
    interrupted removal)."""
    for run in range(runs):
        part = shared_part_path(out, run)
        for path in (_part_model_path(part), part, *checkpoint_files(shared_checkpoint_path(out, run))):
            Path(path).unlink(missing_ok=True)


def collect_shared_run(
    env_id: str,
    tasks: Sequence[int],
    out: str | os.PathLike,
    n_transitions: int,
    seed: int,
    hyperparams: dict[str, Any],
    runs: int,
    run: int,
    report: Callable[[int], None] | None = None,
    checkpoint: dict[str, Any] | None = None,
    on_checkpoint: Callable[[Path], None] | None = None,
) -> Path:
    """One run of a multi-run shared design (``shared_runs > 1``): SAC over ``tasks`` as :func:`collect_shared`'s
    run, recording its part (:func:`shared_part_sizes`) of every task's transitions, kept in
    :func:`shared_part_path` until :func:`write_shared_parts` joins the parts. Skipped when that part is there;
    checkpointed and resumed as any run (``checkpoints/shared_RUN.zip``).

    :param runs: the number of runs
    :param run: this run's index (its seed and task draws are its own, :func:`shared_seed`)
    :return: the part's path
    """
    part = shared_part_path(out, run)
    settings = shared_settings(env_id, tasks, n_transitions, seed, hyperparams, runs=runs, run=run)
    if part.is_file():
        check_shared_part(part, settings)
        return part
    _, policy, sac_kwargs = sac_hyperparams(hyperparams)
    tasks = [int(k) for k in tasks]
    size, run_seed = shared_part_sizes(n_transitions, runs)[run], shared_seed(seed, run)
    ckpt = shared_checkpoint_path(out, run)
    check_checkpoints(ckpt, settings)

    def make_env() -> gym.Env:
        return SharedBehaviourRecorder(gym.make(env_id, split="train"), tasks, size, run_seed)

    args = (sac_kwargs, run_seed, len(tasks) * size, ckpt, settings, report, checkpoint, on_checkpoint)
    model = _train_sac(make_env, policy, *args)
    recorder = _recorder(model, SharedBehaviourRecorder)
    arrays = {f"task{k}__{key}": value for k in tasks for key, value in recorder.recorded(k).items()}
    with written_atomically(_part_model_path(part)) as tmp:
        model.save(tmp)
    with written_atomically(part) as tmp, open(tmp, "wb") as file:  # the part last: its presence marks the run done
        np.savez(file, settings=np.array(json.dumps(settings, sort_keys=True)), **arrays)
    for path in checkpoint_files(ckpt.relative_to(out)):
        (Path(out) / path).unlink(missing_ok=True)
    return part


def write_shared_parts(
    env_id: str,
    tasks: Sequence[int],
    out: str | os.PathLike,
    n_transitions: int,
    seed: int,
    hyperparams: dict[str, Any],
    runs: int,
    storage: str = "minari",
    namespace: str | None = None,
    minari_names: bool = False,
) -> list[Path]:
    """Join the parts of a multi-run shared design into one dataset per task: each task's transitions from run 0,
    then run 1, ...; the last transition of every part but the last is marked ``truncated`` when its episode had
    not ended (the next part begins with another run's reset, so an episode never spans two runs). Each task
    folder's ``sac_model.zip`` is the last run's final model. The parts are removed once every task is written.

    :return: the tasks' folders
    """
    tasks = [int(k) for k in tasks]
    parts = [shared_part_path(out, run) for run in range(runs)]
    for run, part in enumerate(parts):
        check_shared_part(part, shared_settings(env_id, tasks, n_transitions, seed, hyperparams, runs=runs, run=run))
    collection = {**_collection_meta("shared", hyperparams, seed, shared_seed(seed), n_transitions), "tasks": tasks}
    collection.update(shared_runs=int(runs), run_seeds=[shared_seed(seed, run) for run in range(runs)])
    del collection["task_seed"]  # one seed per run instead
    train_tasks = nonstationary_envs.task_set(env_id, "train")
    probe = gym.make(env_id, split="train")
    spaces = probe.observation_space, probe.action_space
    probe.close()
    folders = []
    loaded = []
    for part in parts:
        with np.load(part) as stored:
            loaded.append(dict(stored))
    for k in tasks:
        folder = Path(out) / task_dir_name(k, minari_names)
        if not (folder / META_FILE).is_file():
            segments = [{key: part[f"task{k}__{key}"] for key in ARRAY_KEYS} for part in loaded]
            for segment in segments[:-1]:
                if len(segment["truncated"]) and not segment["terminated"][-1]:
                    segment["truncated"] = segment["truncated"].copy()
                    segment["truncated"][-1] = True
            arrays = {key: np.concatenate([segment[key] for segment in segments]) for key in ARRAY_KEYS}
            task_info = {**train_tasks[k].to_dict(), "parameter": nonstationary_envs.parameter_name(env_id)}
            meta = build_meta(arrays, env_id, {"split": "train", "task": k}, task_info, *spaces, collection)
            model_file = _part_model_path(parts[-1])
            folder = write_task_dataset(
                out,
                arrays,
                meta,
                extra_files={MODEL_FILE: lambda tmp, src=model_file: shutil.copyfile(src, tmp)},
                storage=storage,
                namespace=namespace,
                minari_names=minari_names,
            )
        folders.append(folder)
    _remove_shared_parts(Path(out), runs)  # only once every dataset is in place
    return folders


def _write_task(
    out: str | os.PathLike,
    recorder: gym.Wrapper,
    arrays: dict[str, np.ndarray],
    env_id: str,
    env_kwargs: dict[str, Any],
    task_info: dict[str, Any],
    collection: dict[str, Any],
    model: SAC,
    layout: dict[str, Any],
) -> Path:
    """Write one task's recorded transitions as its dataset, with the behaviour policy's final model.

    :param layout: :func:`write_task_dataset`'s ``storage``, ``namespace`` and ``minari_names``
    :return: the task's folder
    """
    spaces = recorder.observation_space, recorder.action_space
    meta = build_meta(arrays, env_id, env_kwargs, task_info, *spaces, collection)
    return write_task_dataset(out, arrays, meta, extra_files={MODEL_FILE: model.save}, **layout)


def _train_sac(
    make_env: Callable[[], gym.Env],
    policy: str,
    sac_kwargs: dict[str, Any],
    run_seed: int,
    n_steps: int,
    ckpt: Path,
    settings: dict[str, Any],
    report: Callable[[int], None] | None,
    checkpoint: dict[str, Any] | None,
    on_checkpoint: Callable[[Path], None] | None,
) -> SAC:
    """SAC for ``n_steps`` env steps on ``make_env()``, from its checkpoint ``ckpt`` (else the previous one) when
    there is one, checkpointing every N steps or M minutes and on Ctrl-C or SIGTERM.

    :return: the trained model, its env the recorder (or the checkpoint's copy of it)
    """
    every = {"every_steps": CHECKPOINT_EVERY_STEPS, "every_minutes": CHECKPOINT_EVERY_MINUTES, **(checkpoint or {})}
    with torch_threads(1):  # the data do not depend on the backend
        model, notes = load_latest(ckpt, lambda path: load_task_state(path, device=sac_kwargs.get("device", "auto")))
        report_notes(notes)
        if model is None:
            model = SAC(policy, make_env(), seed=run_seed, verbose=0, **sac_kwargs)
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
                total_timesteps=n_steps - model.num_timesteps,
                callback=CallbackList(callbacks),
                reset_num_timesteps=False,  # a fresh model resets its env all the same: it has no last observation
                progress_bar=False,
            )
    return model


def _collection_meta(design: str, hyperparams: dict[str, Any], seed: int, run_seed: int, n: int) -> dict[str, Any]:
    """:return: the ``collection`` entry of a task's ``meta.json``."""
    return {
        "algorithm": "SAC",
        "library": "stable-baselines3",
        "design": design,
        "hyperparameters": dict(hyperparams),
        "seed": int(seed),
        "task_seed": run_seed,
        "n_transitions": int(n),
        "versions": _versions(),
    }


def shared_seed(seed: int, run: int = 0) -> int:
    """
    :return: the seed of a shared design's SAC run (and of its task draws), derived from the collection seed
        (run 0's is the one-run design's).
    """
    entropy = [int(seed), 0x5EED] if run == 0 else [int(seed), 0x5EED, int(run)]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0] % (2**31))


def shared_checkpoint_path(out: str | os.PathLike, run: int | None = None) -> Path:
    """
    :return: where an unfinished shared-design run keeps its checkpoint (and the previous one beside it): the
        one-run design's, or run ``run``'s of several.
    """
    return Path(out) / CHECKPOINT_DIR / ("shared.zip" if run is None else f"shared_{int(run)}.zip")


def shared_settings(
    env_id: str,
    tasks: Sequence[int],
    n_transitions: int,
    seed: int,
    hyperparams: dict[str, Any],
    runs: int = 1,
    run: int | None = None,
) -> dict[str, Any]:
    """
    :return: what identifies a shared-design run, as its checkpoint records it (JSON-compatible; the number of
        runs and the run's index only when there are several).
    """
    settings = {
        "env": env_id,
        "design": "shared",
        "tasks": [int(k) for k in tasks],
        "transitions": int(n_transitions),
        "seed": int(seed),
        "hyperparameters": hyperparams,
    }
    if runs != 1:
        settings.update(runs=int(runs), run=run)
    return json.loads(json.dumps(settings))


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


def _recorder(model: SAC, kind: type[gym.Wrapper]) -> Any:
    """:return: the recorder (a ``kind``) inside SAC's (vectorised, monitored) env."""
    env = model.get_env().envs[0]
    while not isinstance(env, kind):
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


def _identity(
    env_id: str, design: str, tasks: Sequence[int], n: int, seed: int, hyperparams: dict, runs: int = 1
) -> dict:
    """
    :return: what identifies a finished task's data: the shared design's also depends on the tasks it shared
        (and on its number of runs, when several).
    """
    identity = {"env": env_id, "design": design, "transitions": n, "seed": seed, "hyperparameters": hyperparams}
    if design != "shared":
        return identity
    return {**identity, "tasks": [int(k) for k in tasks], **({"shared_runs": runs} if runs != 1 else {})}


def _check_finished(
    folder: Path,
    env_id: str,
    design: str,
    tasks: Sequence[int],
    n: int,
    seed: int,
    hyperparams: dict[str, Any],
    runs: int = 1,
) -> None:
    meta = json.loads((folder / META_FILE).read_text())
    collection = meta["collection"]
    before_design = collection.get("design", "per-task")  # data of earlier versions is the paper's design
    before = _identity(
        meta["env_id"],
        before_design,
        collection.get("tasks", []),
        collection["n_transitions"],
        collection["seed"],
        collection["hyperparameters"],
        collection.get("shared_runs", 1),
    )
    details = describe_differences(before, _identity(env_id, design, tasks, n, seed, hyperparams, runs))
    if details:
        raise DatasetError(
            f"{folder} was collected with other settings ({details}): collect into another folder (--out) or "
            f"Minari namespace (--namespace), or delete {folder} to collect it again."
        )


def _collect_job(root: Path, kwargs: dict[str, Any], notify: Notify) -> None:
    sent = task_checkpoint_files(kwargs["task"])  # a remote worker's checkpoints come home as they are written
    collect_task(out=root, report=notify.progress, on_checkpoint=lambda _: notify.files(sent), **kwargs)


def _collect_shared_job(root: Path, kwargs: dict[str, Any], notify: Notify) -> None:
    sent = checkpoint_files(shared_checkpoint_path(Path()))
    collect_shared(out=root, report=notify.progress, on_checkpoint=lambda _: notify.files(sent), **kwargs)


def _collect_shared_run_job(root: Path, kwargs: dict[str, Any], notify: Notify) -> None:
    sent = checkpoint_files(shared_checkpoint_path(Path(), kwargs["run"]))
    collect_shared_run(out=root, report=notify.progress, on_checkpoint=lambda _: notify.files(sent), **kwargs)


def collect(
    env_id: str,
    out: str | os.PathLike | None,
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
    design: str = "per-task",
    namespace: str | None = None,
    shared_runs: int = 1,
) -> list[Path]:
    """Collect one offline dataset per training task (``sb3-dora collect``).

    :param env_id: a registered family id, e.g. ``"DoraPendulumGravity-v0"``
    :param out: the dataset folder (created if needed; its tasks are ``task_XX``), or None for the family's Minari
        namespace in Minari's root (``MINARI_DATASETS_PATH``; tasks ``task-XX-v0``, each found by
        ``minari.load_dataset("sb3-dora/<family>/task-XX-v0")``)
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
    :param design: the behaviour design (:data:`BEHAVIOUR_DESIGNS`): ``"per-task"``, one SAC run per task (the
        paper's), or ``"shared"``, one SAC run over all ``tasks`` (see the module docstring)
    :param namespace: the Minari namespace of the datasets' ids (and, without ``out``, their folder in Minari's
        root), default the family's: ``sb3-dora/cheetah-gravity`` for ``DoraCheetahGravity-v0``
    :param shared_runs: the shared design's number of SAC runs (beyond the paper; default 1): each records
        ``transitions / shared_runs`` of every task's transitions in ``len(tasks) * transitions / shared_runs``
        steps, so ``shared_runs = len(tasks)`` gives each run a per-task run's length (see the module docstring);
        the runs are jobs of their own (``n_jobs`` of them at once)
    :return: the folders of all requested tasks (collected now or before)
    :raises ValueError: for bad arguments; :class:`DatasetError` when ``out`` holds other data or other settings'
        checkpoints
    """
    nonstationary_envs.task_set(env_id, "train")  # validates the id
    if storage not in STORAGE_FORMATS:
        raise ValueError(f"Unknown storage {storage!r}: the allowed storages are {', '.join(STORAGE_FORMATS)}.")
    if int(n_jobs) < 1:
        raise ValueError(f"n_jobs must be at least 1, got {n_jobs}.")
    if design not in BEHAVIOUR_DESIGNS:
        raise ValueError(f"Unknown behaviour design {design!r}: use one of {', '.join(BEHAVIOUR_DESIGNS)}.")
    if isinstance(shared_runs, bool) or not isinstance(shared_runs, (int, np.integer)) or shared_runs < 1:
        raise ValueError(f"shared_runs must be an integer >= 1, got {shared_runs!r}.")
    if shared_runs != 1 and design != "shared":
        raise ValueError(f"shared_runs={shared_runs} needs design='shared' (a per-task design has one run per task).")
    hyperparams = {**load_hyperparams(env_id, config or default_config_path("sac")), **(overrides or {})}
    budget, _, _ = sac_hyperparams(hyperparams)
    n_transitions = int(transitions if transitions is not None else budget)
    if n_transitions < 1:
        raise ValueError(f"transitions must be at least 1, got {transitions}.")
    if shared_runs > n_transitions:
        raise ValueError(f"shared_runs={shared_runs} is more than the {n_transitions} transitions per task: use fewer.")
    tasks = list(range(nonstationary_envs.N_TASKS)) if tasks is None else [int(k) for k in tasks]
    for k in tasks:
        nonstationary_envs.tasks.check_task_index(k, "train")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"Task indices repeat in {tasks}.")

    minari_names = out is None
    namespace = _checked_namespace(namespace or family_namespace(env_id))
    out = _namespace_folder(namespace, env_id) if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(out)
    folders = {k: out / task_dir_name(k, minari_names) for k in tasks}
    todo = []
    for k, folder in folders.items():
        if (folder / META_FILE).is_file():
            _check_finished(folder, env_id, design, tasks, n_transitions, seed, hyperparams, shared_runs)
        else:
            if design == "per-task":
                check_task_checkpoints(out, k, task_settings(env_id, k, n_transitions, seed, hyperparams))
            todo.append(k)
    if not todo:
        if shared_runs > 1:
            _remove_shared_parts(out, shared_runs)  # left over from an interrupted removal
        return list(folders.values())
    if design == "shared" and shared_runs == 1:
        check_checkpoints(shared_checkpoint_path(out), shared_settings(env_id, tasks, n_transitions, seed, hyperparams))
    for run in range(shared_runs if shared_runs > 1 else 0):
        run_settings = shared_settings(env_id, tasks, n_transitions, seed, hyperparams, runs=shared_runs, run=run)
        check_checkpoints(shared_checkpoint_path(out, run), run_settings)
        if shared_part_path(out, run).is_file():
            check_shared_part(shared_part_path(out, run), run_settings)

    kwargs = dict(
        env_id=env_id,
        n_transitions=n_transitions,
        seed=seed,
        hyperparams=hyperparams,
        storage=storage,
        checkpoint=checkpoint,
        namespace=namespace,
        minari_names=minari_names,
    )
    if design == "per-task":
        jobs = [
            Job(
                f"collect task {k}",
                _collect_job,
                args=({**kwargs, "task": k},),
                reads=tuple(task_checkpoint_files(k)),
                # The dataset lands before the checkpoints' removal (removals land last).
                writes=(*task_checkpoint_files(k), task_dir_name(k, minari_names)),
                units=n_transitions,
            )
            for k in todo
        ]
    elif shared_runs > 1:  # one job per unfinished run; the parts are joined below, once they are all in
        sizes = shared_part_sizes(n_transitions, shared_runs)
        run_kwargs = {k: v for k, v in kwargs.items() if k not in ("storage", "namespace", "minari_names")}
        jobs = []
        for run in range(shared_runs):
            part = shared_part_path(Path(), run)
            if (out / part).is_file():
                continue
            files = checkpoint_files(shared_checkpoint_path(Path(), run))
            jobs.append(
                Job(
                    f"collect tasks {','.join(map(str, tasks))} (shared behaviour, run {run + 1} of {shared_runs})",
                    _collect_shared_run_job,
                    args=({**run_kwargs, "tasks": tasks, "runs": shared_runs, "run": run},),
                    reads=tuple(files),
                    writes=(*files, str(_part_model_path(part)), str(part)),
                    units=len(tasks) * sizes[run],
                )
            )
    else:  # one SAC run writes every task: it runs all its steps even when some tasks were written before
        shared = checkpoint_files(shared_checkpoint_path(Path()))
        jobs = [
            Job(
                f"collect tasks {','.join(map(str, tasks))} (shared behaviour)",
                _collect_shared_job,
                args=({**kwargs, "tasks": tasks},),
                reads=tuple(shared),
                writes=(*shared, *(task_dir_name(k, minari_names) for k in todo)),
                units=len(tasks) * n_transitions,
            )
        ]
    bar = tqdm(
        total=sum(job.units for job in jobs),
        unit="transition",
        desc=f"collect {len(todo)} task(s)",
        disable=not progress_bar,
        smoothing=0.05,
    )
    with bar:
        if jobs:
            (backend or make_backend("local", min(int(n_jobs), len(jobs)))).run(out, jobs, bar)
    if shared_runs > 1:
        layout = dict(storage=storage, namespace=namespace, minari_names=minari_names)
        write_shared_parts(env_id, tasks, out, n_transitions, seed, hyperparams, shared_runs, **layout)
    checkpoints = out / CHECKPOINT_DIR
    if checkpoints.is_dir() and not any(checkpoints.iterdir()):
        checkpoints.rmdir()
    update_reference_scores(out)  # the tasks written before this run knew only their own returns
    return list(folders.values())


def _checked_namespace(namespace: str) -> str:
    """
    :return: the namespace, if Minari accepts it (letters, digits, ``-``, ``_``, parts joined by ``/``)
    :raises ValueError: otherwise
    """
    from minari.namespace import validate_namespace

    try:
        validate_namespace(namespace)
    except ValueError as error:
        raise ValueError(
            f"Invalid Minari namespace {namespace!r} ({error}): use for example 'sb3-dora/my-family'."
        ) from None
    return namespace


def _namespace_folder(namespace: str, env_id: str) -> Path:
    """
    :return: the folder of a namespace in Minari's root, created with its ``namespace_metadata.json`` (which
        ``minari list local`` and :func:`minari.namespace.list_local_namespaces` read) if it has none
    """
    from minari.namespace import NAMESPACE_METADATA_FILENAME, create_namespace

    folder = minari_root() / namespace
    if not (folder / NAMESPACE_METADATA_FILENAME).is_file():
        create_namespace(
            namespace,
            description=f"sb3-dora: one offline dataset per training task of {env_id}, collected with SAC.",
            env_id=env_id,
        )
    return folder
