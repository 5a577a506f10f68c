"""Checkpoints of one collection task: SAC, its replay buffer, the env and every random state in one zip.

A task of the paper's collection is 200,000 SAC steps, about 40 minutes of one core of this project's CPU at the
rates of ``docs/performance.md`` ("Environments and collection"); without a checkpoint an interruption lost all
of it. A checkpoint here holds what the
rest of the run depends on, so that a resumed task gives the data an uninterrupted one gives, bit for bit:

- ``model.zip``: SAC's own save (weights, optimizers, the entropy coefficient, the step and episode counters, the
  last observation);
- ``replay_buffer.pkl``: SAC's own ``save_replay_buffer``;
- ``env.pkl``: the vectorised env whole, the recorder's arrays included. Gymnasium's MuJoCo envs pickle through
  ``EzPickle``, which builds a fresh env from the constructor's arguments and so loses the simulation's state
  (positions, velocities, the solver's warm start, the task's gravity); here such objects are pickled with their
  attributes instead, MuJoCo's ``MjModel`` and ``MjData`` by value;
- ``random.pkl``: the global torch, numpy and Python generators and the action space's generator (SAC's ``load``
  reseeds all four with the run's seed);
- ``settings.json``: what the task was collected with, checked before a resume.

A checkpoint is written between two of SAC's rollouts (after a step's transition and its gradient step, before
the next action is drawn), the one point at which SAC's whole state is in these objects. The resumed data are
identical on a CPU (tested); on a GPU some kernels are not deterministic, so a resumed task there goes on
correctly but not bit for bit.

Not covered: ``use_sde`` (gSDE's exploration matrix is redrawn on load, so a resumed run with it is not the same
as an uninterrupted one; the packaged config does not use it).
"""

from __future__ import annotations

import io
import json
import os
import pickle
import random
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium.utils import EzPickle
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_dora.checkpoint import Checkpointer, previous_path
from sb3_dora.data.storage import DatasetError, describe_differences, task_dir_name
from sb3_dora.trust import load_sb3, restricted_loads

#: The folder of a dataset folder that holds its unfinished tasks' checkpoints.
CHECKPOINT_DIR = "checkpoints"
_SETTINGS = "settings.json"


def task_checkpoint_path(out: str | os.PathLike, task: int) -> Path:
    """
    :return: where an unfinished collection task keeps its checkpoint (``checkpoints/task_XX.zip``, and the previous one
        beside it).
    """
    return Path(out) / CHECKPOINT_DIR / f"{task_dir_name(task)}.zip"


def task_checkpoint_files(task: int) -> list[str]:
    """:return: a task's checkpoint files relative to the dataset folder, the previous one first."""
    return checkpoint_files(task_checkpoint_path(Path(), task))


def checkpoint_files(path: str | os.PathLike) -> list[str]:
    """:return: a checkpoint's files (the previous one first, then ``path``), as paths of the same kind."""
    path = Path(path)
    return [str(previous_path(path)), str(path)]


def _rebuild(cls: type, state: dict[str, Any]) -> Any:
    obj = cls.__new__(cls)
    obj.__dict__.update(state)
    return obj


class _StatePickler(pickle.Pickler):
    """Pickle ``EzPickle`` objects with their attributes (their state), not with their constructor's arguments."""

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, EzPickle):
            return _rebuild, (type(obj), dict(obj.__dict__))
        return NotImplemented


def dumps_env(env: VecEnv) -> bytes:
    """:return: the env pickled with its whole state (see the module's docstring)."""
    buffer = io.BytesIO()
    _StatePickler(buffer, protocol=pickle.HIGHEST_PROTOCOL).dump(env)
    return buffer.getvalue()


def _random_states(model: SAC) -> dict[str, Any]:
    return {
        "torch": torch.get_rng_state(),
        "torch_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None,
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "action_space": model.action_space.np_random.bit_generator.state,
    }


def _set_random_states(model: SAC, states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    if states.get("torch_cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["torch_cuda"])
    np.random.set_state(states["numpy"])
    random.setstate(states["python"])
    model.action_space.np_random.bit_generator.state = states["action_space"]


def save_task_state(model: SAC, path: str | os.PathLike, settings: dict[str, Any]) -> None:
    """Write a collection task's whole state to one zip.

    :param model: the SAC model, between two rollouts
    :param path: the zip to write
    :param settings: what the task is collected with (env, task, transitions, seed, hyperparameters)
    """
    model_bytes, buffer_bytes = io.BytesIO(), io.BytesIO()
    model.save(model_bytes)
    model.save_replay_buffer(buffer_bytes)
    # Stored, not compressed: the arrays are float noise, and writing must stay cheap against the steps.
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as archive:
        archive.writestr(_SETTINGS, json.dumps(settings, sort_keys=True))
        archive.writestr("model.zip", model_bytes.getvalue())
        archive.writestr("replay_buffer.pkl", buffer_bytes.getvalue())
        archive.writestr("env.pkl", dumps_env(model.get_env()))
        archive.writestr("random.pkl", pickle.dumps(_random_states(model), protocol=pickle.HIGHEST_PROTOCOL))


def load_task_state(path: str | os.PathLike, device: str = "auto", trusted: bool = False) -> SAC:
    """Read a collection task's state back: SAC with its replay buffer and env, and the random states as they were.

    Every pickle of the checkpoint (SAC's pickled fields, the replay buffer, the env, the random states) is read
    by :class:`sb3_dora.trust.RestrictedUnpickler` unless ``trusted``.

    :param path: a zip from :func:`save_task_state`
    :param device: the torch device of the model (``"auto"``, SAC's default: a GPU when there is one)
    :param trusted: unpickle as SB3 and pickle do, whatever the file names
    :return: the model, ready for ``learn(..., reset_num_timesteps=False)``
    :raises UntrustedFileError: if a pickle names anything outside the allowed types (and not ``trusted``)
    """

    def loads(name: str) -> Any:
        data = archive.read(name)
        return pickle.loads(data) if trusted else restricted_loads(data, f"{path} ({name})")

    with zipfile.ZipFile(path) as archive:
        env = loads("env.pkl")
        model = load_sb3(SAC, io.BytesIO(archive.read("model.zip")), trusted=trusted, device=device)
        buffer = loads("replay_buffer.pkl")
        states = loads("random.pkl")
    if not isinstance(buffer, ReplayBuffer):
        raise DatasetError(f"{path} is damaged: its replay_buffer.pkl holds a {type(buffer).__name__}.")
    model.replay_buffer = buffer  # what SAC's load_replay_buffer does, for SB3's ReplayBuffer
    model.replay_buffer.device = model.device
    model.set_env(env, force_reset=False)  # keeps the last observation: the env goes on from its state
    _set_random_states(model, states)  # after load, which reseeded them
    return model


def read_task_settings(path: str | os.PathLike) -> dict[str, Any] | None:
    """
    :return: the settings a checkpoint was written with, or None when the file is absent or unreadable (a damaged
        checkpoint is skipped when the task resumes).
    """
    try:
        with zipfile.ZipFile(path) as archive:
            return json.loads(archive.read(_SETTINGS))
    except (OSError, zipfile.BadZipFile, KeyError, ValueError):
        return None


def check_task_checkpoints(out: str | os.PathLike, task: int, settings: dict[str, Any]) -> None:
    """Refuse to resume a task from a checkpoint written with other settings.

    :param out: the dataset folder
    :param task: the task index
    :param settings: the settings of this collection
    :raises DatasetError: naming the differences and the checkpoint to delete
    """
    check_checkpoints(task_checkpoint_path(out, task), settings, what="task")


def check_checkpoints(path: Path, settings: dict[str, Any], what: str = "run") -> None:
    """Refuse to resume a collection from a checkpoint (``path`` or the previous one) written with other settings.

    :param path: the checkpoint
    :param settings: the settings of this collection
    :param what: what the checkpoint is of, in the message (``"task"``, ``"run"``)
    :raises DatasetError: naming the differences and the checkpoint to delete
    """
    for candidate in (path, previous_path(path)):
        before = read_task_settings(candidate)
        if before is None or before == settings:
            continue
        raise DatasetError(
            f"The checkpoint {candidate} of an unfinished {what} was written with other settings "
            f"({describe_differences(before, settings)}): use "
            f"another --out, or delete {path} and {previous_path(path)} to collect this {what} from the beginning."
        )


class CheckpointBetweenRollouts(BaseCallback):
    """Offer a :class:`~sb3_dora.checkpoint.Checkpointer` a checkpoint at the start of every rollout but the
    first one of a ``learn`` call (nothing has run since the state was built or loaded); one rollout (one env step
    and its gradient steps with ``train_freq=1``) counts as one checkpointer step.

    :param checkpointer: writes the checkpoint when one is due, and stops the run on Ctrl-C or SIGTERM
    """

    def __init__(self, checkpointer: Checkpointer) -> None:
        super().__init__()
        self.checkpointer = checkpointer
        self._started = False

    def _on_rollout_start(self) -> None:
        if self._started:
            self.checkpointer.after_step(f"SAC step {self.num_timesteps}")
        self._started = True

    def _on_step(self) -> bool:
        return True
