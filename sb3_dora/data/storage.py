"""One task's offline dataset on disk: Minari (the default) or a dependency-free ``.npz``, validated on load.

A task's dataset is a folder::

    task_03/
        meta.json          env id and kwargs, task (index, u, m), spaces, collection algorithm, its
                           hyperparameters and seed, episode returns and lengths, the arrays' checksum
        data/              a Minari dataset (``minari.MinariDataset("task_03/data")`` reads it), or
        transitions.npz    the same arrays in one uncompressed npz (read with ``allow_pickle=False``)
        sac_model.zip      the behaviour policy, when the data came from ``sb3-dora collect``

A family's tasks sit side by side in one folder, in one of two layouts:

- a plain folder (``sb3-dora collect --out DIR``, a run's ``data/``): ``DIR/task_00``, ``DIR/task_01``, ...;
- a Minari namespace in Minari's root (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``; ``sb3-dora
  collect`` without ``--out``): ``ROOT/sb3-dora/cheetah-gravity/task-03-v0``, so that
  ``minari.load_dataset("sb3-dora/cheetah-gravity/task-03-v0")`` and ``minari list local`` find every task.

Either way each task's Minari dataset has the id ``NAMESPACE/task-XX-v0``, the task's env as ``env_spec`` (so
``recover_environment()`` makes it), the family's non-stationary test env (a task change every 50 steps) as
``eval_env_spec``, and the normalised score's range as ``ref_min_score`` / ``ref_max_score``. Data written by
earlier versions (a ``minari/`` sub-folder) still load.

The folder is written under a temporary name and renamed into place (atomic on POSIX), so a task folder is always
complete: an interrupted write leaves a temporary folder, never a partial dataset.

Why one module of this length: the on-disk format, its validation and the Minari metadata are one contract
read and written in one place.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from minari.serialization import deserialize_space, serialize_space

#: Version of the on-disk layout, checked on load.
FORMAT_VERSION = 1
#: Storage formats: Minari (HDF5 backend) and plain ``.npz``.
STORAGE_FORMATS = ("minari", "npz")
META_FILE = "meta.json"
NPZ_FILE = "transitions.npz"
#: The Minari dataset's sub-folder of a task folder (Minari's own name for it, so that a task folder in Minari's root
#: is a Minari dataset); data of earlier versions have it as ``minari/``.
MINARI_DIR = "data"
LEGACY_MINARI_DIR = "minari"
#: The first part of every Minari namespace this package writes: ``sb3-dora/<family>``.
NAMESPACE_ROOT = "sb3-dora"
#: The test env recorded as each dataset's ``eval_env_spec``: the non-stationary split, a task change every 50 steps.
EVAL_CHANGE_EVERY = 50
MODEL_FILE = "sac_model.zip"
#: The behaviour designs of collected data (:mod:`sb3_dora.data.collect`): ``per-task``, one SAC run per task (the
#: paper's, the default), or ``shared``, one SAC run over all the tasks. A task's ``meta.json`` records it under
#: ``collection.design`` (data without it is ``per-task``).
BEHAVIOUR_DESIGNS = ("per-task", "shared")
#: Per-transition arrays, in the order the checksum reads them.
ARRAY_KEYS = ("observations", "actions", "rewards", "next_observations", "terminated", "truncated")


class DatasetError(ValueError):
    """An offline dataset is missing, damaged or inconsistent; the message says which file and how to fix it."""


def describe_differences(before: dict[str, Any], now: dict[str, Any]) -> str:
    """
    :return: the settings that differ, ``"key: old there, new now; ..."`` (empty when none do), for the messages that
        refuse to mix data or resume from a checkpoint collected otherwise.
    """
    keys = [*now, *(key for key in before if key not in now)]
    return "; ".join(
        f"{key}: {before.get(key)!r} there, {now.get(key)!r} now" for key in keys if before.get(key) != now.get(key)
    )


def task_dir_name(index: int, minari_names: bool = False) -> str:
    """
    :return: the folder name of a task's dataset: ``task_XX`` in a plain folder, ``task-XX-v0`` (the last part of its
        Minari id) in a Minari namespace
    """
    return f"task-{index:02d}-v0" if minari_names else f"task_{index:02d}"


_TASK_DIR = re.compile(r"task_(\d+)|task-(\d+)-v\d+")


def task_folders(path: str | os.PathLike) -> list[Path]:
    """:return: the task folders of a family's folder (either layout), in name order"""
    return sorted(p for p in Path(path).iterdir() if p.is_dir() and _TASK_DIR.fullmatch(p.name))


def family_namespace(env_id: str) -> str:
    """The Minari namespace of a family's datasets: ``sb3-dora/`` and the id in kebab case without ``Dora`` and its
    version (``DoraCheetahGravity-v0`` -> ``sb3-dora/cheetah-gravity``).

    :param env_id: a registered family id
    :return: the namespace
    """
    name = re.sub(r"-v\d+$", "", env_id.rsplit(":", 1)[-1]).removeprefix("Dora")
    return f"{NAMESPACE_ROOT}/" + re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "-", name).lower()


def minari_dataset_id(namespace: str, index: int) -> str:
    """:return: the Minari id of one task's dataset, ``NAMESPACE/task-XX-v0``"""
    return f"{namespace}/{task_dir_name(index, minari_names=True)}"


def minari_root() -> Path:
    """:return: Minari's local root of datasets (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``)"""
    from minari.storage import get_dataset_path

    return get_dataset_path()


def resolve_data_folder(source: str | os.PathLike) -> Path:
    """The folder of a family's datasets given as a folder or as a Minari namespace in Minari's root.

    An existing folder wins over a namespace of the same name.

    :param source: a folder written by ``sb3-dora collect --out``, or a namespace such as
        ``"sb3-dora/cheetah-gravity"`` (written by ``sb3-dora collect`` without ``--out``)
    :return: the folder
    :raises DatasetError: if it is neither
    """
    path = Path(source)
    if path.is_dir():
        return path
    text = str(source)
    if not text.startswith((".", "/", "~")) and re.fullmatch(r"[-\w]+(/[-\w]+)+", text):
        folder = minari_root() / text
        if folder.is_dir():
            return folder
        raise DatasetError(
            f"{text} is neither a folder nor a Minari namespace in {minari_root()} (MINARI_DATASETS_PATH): collect "
            "it with `sb3-dora collect --env ENV` (into Minari's root), or pass a folder of `sb3-dora collect --out`."
        )
    raise DatasetError(f"{path} is not a folder: collect data first with `sb3-dora collect --out {path} ...`.")


def space_to_dict(space: gym.Space) -> dict[str, Any]:
    """Describe a Box space in JSON-compatible form (Minari's serialisation: type, dtype, shape, low, high).

    :param space: a ``gymnasium.spaces.Box``
    :return: its description
    :raises DatasetError: for any other kind of space
    """
    if not isinstance(space, gym.spaces.Box):
        raise DatasetError(f"Only Box spaces are supported by the offline datasets, got {space}.")
    return serialize_space(space, to_string=False)


def space_from_dict(spec: dict[str, Any]) -> gym.spaces.Box:
    """:return: the Box space described by :func:`space_to_dict` (Minari's deserialisation)"""
    return deserialize_space(spec)


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """A content checksum of a dataset's arrays (their dtypes, shapes and bytes).

    :param arrays: the per-transition arrays, keyed by :data:`ARRAY_KEYS`
    :return: the sha256 hex digest
    """
    digest = hashlib.sha256()
    for key in ARRAY_KEYS:
        array = np.ascontiguousarray(arrays[key])
        digest.update(f"{key}:{array.dtype.str}:{array.shape}".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def episode_bounds(terminated: np.ndarray, truncated: np.ndarray) -> np.ndarray:
    """Start and end (exclusive) of every episode in a transition sequence.

    An episode ends after a transition that is terminated or truncated; the last one may be unfinished (the
    collection budget ran out mid-episode).

    :param terminated: per-transition termination flags
    :param truncated: per-transition truncation flags
    :return: an int array of shape ``(n_episodes, 2)``
    """
    n = len(terminated)
    ends = np.flatnonzero(np.logical_or(terminated, truncated)) + 1
    if n and (len(ends) == 0 or ends[-1] != n):
        ends = np.append(ends, n)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    return np.stack([starts, ends], axis=1).astype(np.int64) if n else np.zeros((0, 2), np.int64)


def finished_episode_returns(arrays: dict[str, np.ndarray]) -> tuple[list[float], list[int]]:
    """Returns and lengths of the episodes that ended (terminated or truncated), in order.

    :param arrays: the per-transition arrays
    :return: the returns and the lengths; an unfinished last episode is left out
    """
    done = np.logical_or(arrays["terminated"], arrays["truncated"])
    bounds = episode_bounds(arrays["terminated"], arrays["truncated"])
    finished = [(s, e) for s, e in bounds if done[e - 1]]
    cumulative = np.concatenate([[0.0], np.cumsum(arrays["rewards"], dtype=np.float64)])
    return [float(cumulative[e] - cumulative[s]) for s, e in finished], [int(e - s) for s, e in finished]


@dataclass
class TaskDataset:
    """The transitions of one training task, with their metadata.

    :param arrays: per-transition arrays keyed by :data:`ARRAY_KEYS`: observations and next observations of
        shape ``(n, *obs_shape)`` in the observation space's dtype, actions of shape ``(n, *act_shape)`` in the
        action space's dtype, rewards (float32), terminated and truncated (bool)
    :param meta: the dataset's metadata (see the module docstring)
    :param path: the folder it was loaded from, if any
    """

    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]
    path: Path | None = field(default=None)

    @property
    def task_index(self) -> int:
        """Index of the task in the ``train`` split."""
        return int(self.meta["task"]["index"])

    @property
    def env_id(self) -> str:
        """The environment family the data comes from."""
        return str(self.meta["env_id"])

    @property
    def observation_space(self) -> gym.spaces.Box:
        """The observation space the data was collected in."""
        return space_from_dict(self.meta["observation_space"])

    @property
    def action_space(self) -> gym.spaces.Box:
        """The action space the data was collected in."""
        return space_from_dict(self.meta["action_space"])

    def __len__(self) -> int:
        return len(self.arrays["rewards"])


def build_meta(
    arrays: dict[str, np.ndarray],
    env_id: str,
    env_kwargs: dict[str, Any],
    task: dict[str, Any],
    observation_space: gym.Space,
    action_space: gym.Space,
    collection: dict[str, Any],
) -> dict[str, Any]:
    """Assemble a dataset's metadata, with the episode returns and checksum computed from its arrays.

    :param arrays: the per-transition arrays
    :param env_id: the family's Gymnasium id
    :param env_kwargs: keyword arguments of ``gymnasium.make`` that recreate the task's env
    :param task: the task's fields (index, log_scale, multiplier, parameter, ...)
    :param observation_space: the env's observation space
    :param action_space: the env's action space
    :param collection: how the data was collected (algorithm, hyperparameters, seed, ...)
    :return: the metadata dict
    """
    returns, lengths = finished_episode_returns(arrays)
    return {
        "format_version": FORMAT_VERSION,
        "env_id": env_id,
        "env_kwargs": dict(env_kwargs),
        "task": dict(task),
        "observation_space": space_to_dict(observation_space),
        "action_space": space_to_dict(action_space),
        "collection": dict(collection),
        "n_transitions": len(arrays["rewards"]),
        "episode_returns": returns,
        "episode_lengths": lengths,
        "checksum": checksum(arrays),
    }


def env_spec(env_id: str, **kwargs: Any) -> gym.envs.registration.EnvSpec:
    """The registered spec of a family with some of its ``gymnasium.make`` keyword arguments fixed.

    :param env_id: a registered family id
    :param kwargs: keyword arguments that join the registration's (``split``, ``task``, ``change_every``)
    :return: the spec (``gymnasium.make(spec)`` makes that env)
    :raises DatasetError: if the spec cannot be written as JSON (Minari stores it so)
    """
    import nonstationary_envs  # noqa: F401  (registers the families)

    spec = gym.spec(env_id)
    spec = dataclasses.replace(spec, kwargs={**spec.kwargs, **kwargs})
    try:
        spec.to_json()
    except (TypeError, ValueError) as error:
        raise DatasetError(f"The env spec of {env_id} with {kwargs} cannot be stored as JSON: {error}.") from None
    return spec


def _write_minari(folder: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer
    from minari.dataset.minari_storage import MinariStorage

    storage = MinariStorage.new(
        folder.resolve(),
        observation_space=space_from_dict(meta["observation_space"]),
        action_space=space_from_dict(meta["action_space"]),
        env_spec=env_spec(meta["env_id"], **meta["env_kwargs"]),
        data_format="hdf5",
    )
    episodes = []
    for i, (start, end) in enumerate(episode_bounds(arrays["terminated"], arrays["truncated"])):
        # Minari keeps T + 1 observations per episode: the T states and the last next state.
        observations = np.concatenate([arrays["observations"][start:end], arrays["next_observations"][end - 1 : end]])
        episodes.append(
            EpisodeBuffer(
                id=i,
                observations=observations,
                actions=arrays["actions"][start:end],
                rewards=arrays["rewards"][start:end],
                terminations=arrays["terminated"][start:end],
                truncations=arrays["truncated"][start:end],
            )
        )
    storage.update_episodes(episodes)
    collection = meta["collection"]
    eval_spec = env_spec(meta["env_id"], split="nonstationary", change_every=EVAL_CHANGE_EVERY)
    storage.update_metadata(
        {
            "dataset_id": meta["dataset_id"],
            "algorithm_name": str(collection.get("algorithm", "")),
            "minari_version": minari.__version__,
            "eval_env_spec": eval_spec.to_json(),
            # Until the family's other tasks are in, the range is this task's own (update_reference_scores).
            **reference_scores([meta]),
            # What the data's identity is made of beyond the env: the task and how its behaviour was collected.
            "task": meta["task"],
            "behaviour_design": str(collection.get("design", "per-task")),
            "collection": collection,
        }
    )


def reference_scores(metas: list[dict[str, Any]]) -> dict[str, float]:
    """The normalised score's range over some tasks' data: the lowest and highest finished-episode return.

    :param metas: the tasks' metadata
    :return: ``ref_min_score`` and ``ref_max_score`` (none without a finished episode)
    """
    returns = [r for meta in metas for r in meta["episode_returns"]]
    return {"ref_min_score": float(min(returns)), "ref_max_score": float(max(returns))} if returns else {}


def update_reference_scores(folder: str | os.PathLike) -> None:
    """Write the range of the normalised score over all the tasks of a family's folder into each task's Minari
    metadata (``ref_min_score``, ``ref_max_score``), as the range that :meth:`MultiTaskDataset.return_range`
    gives; called after each collection, since a task written earlier knew only its own returns.

    :param folder: the family's folder (either layout)
    """
    from minari.dataset.minari_storage import METADATA_FILE_NAME

    from sb3_dora.atomic import written_atomically

    tasks = [
        (task, json.loads((task / META_FILE).read_text()))
        for task in task_folders(folder)
        if (task / META_FILE).is_file()
    ]
    scores = reference_scores([meta for _, meta in tasks])
    for task, _ in tasks:
        path = task / MINARI_DIR / METADATA_FILE_NAME
        if not path.is_file():  # npz storage, or data of an earlier version
            continue
        metadata = json.loads(path.read_text())
        if all(metadata.get(key) == value for key, value in scores.items()):
            continue
        with written_atomically(path) as tmp:
            tmp.write_text(json.dumps({**metadata, **scores}))


def _read_minari(folder: Path) -> dict[str, np.ndarray]:
    from minari import MinariDataset

    dataset = MinariDataset(folder.resolve())
    episodes = list(dataset.iterate_episodes())
    # No dtype conversion: a dtype that differs from the spaces must reach validate_arrays.
    return {
        "observations": np.concatenate([e.observations[:-1] for e in episodes]),
        "actions": np.concatenate([e.actions for e in episodes]),
        "rewards": np.concatenate([e.rewards for e in episodes]),
        "next_observations": np.concatenate([e.observations[1:] for e in episodes]),
        "terminated": np.concatenate([e.terminations for e in episodes]),
        "truncated": np.concatenate([e.truncations for e in episodes]),
    }


def write_task_dataset(
    out_dir: str | os.PathLike,
    arrays: dict[str, np.ndarray],
    meta: dict[str, Any],
    storage: str = "minari",
    extra_files: dict[str, Callable[[Path], Any]] | None = None,
    namespace: str | None = None,
    minari_names: bool = False,
) -> Path:
    """Write one task's dataset atomically as ``out_dir/task_XX`` (or ``out_dir/task-XX-v0``).

    :param out_dir: the multi-task dataset folder
    :param arrays: the per-transition arrays
    :param meta: metadata from :func:`build_meta`
    :param storage: ``"minari"`` or ``"npz"``
    :param extra_files: more files of the task's folder: name -> a function that writes it to the path it is
        given (e.g. ``{"sac_model.zip": model.save}``)
    :param namespace: the Minari namespace of the dataset's id (``NAMESPACE/task-XX-v0``), default the family's
        (:func:`family_namespace`)
    :param minari_names: name the folder by the last part of its Minari id (``out_dir`` is the namespace's folder
        in Minari's root)
    :return: the task's folder
    :raises DatasetError: for an unknown storage, invalid arrays, or a task folder that already exists
    """
    if storage not in STORAGE_FORMATS:
        raise DatasetError(f"Unknown storage {storage!r}: the allowed storages are {', '.join(STORAGE_FORMATS)}.")
    validate_arrays(arrays, meta, where=f"task {meta['task']['index']}")
    index = int(meta["task"]["index"])
    meta = {**meta, "dataset_id": minari_dataset_id(namespace or family_namespace(meta["env_id"]), index)}
    out_dir = Path(out_dir)
    final = out_dir / task_dir_name(index, minari_names)
    if final.exists():
        raise DatasetError(f"{final} already exists: remove it to collect this task again.")
    tmp = out_dir / f".tmp-{final.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        meta = {**meta, "storage": storage}
        if storage == "npz":
            with open(tmp / NPZ_FILE, "wb") as f:
                np.savez(f, **arrays)
        else:
            _write_minari(tmp / MINARI_DIR, arrays, meta)
        for name, write in (extra_files or {}).items():
            write(tmp / name)
        with open(tmp / META_FILE, "w") as f:
            json.dump(meta, f, indent=1)
        for path in tmp.rglob("*"):  # the data reach the disk before the folder gets its final name
            if path.is_file():
                with open(path, "rb") as f:
                    os.fsync(f.fileno())
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def validate_arrays(arrays: dict[str, np.ndarray], meta: dict[str, Any], where: str) -> None:
    """Check the arrays against the spaces in ``meta``: keys, lengths, shapes, dtypes, finite values.

    :param arrays: the per-transition arrays
    :param meta: the dataset's metadata
    :param where: the dataset's name, for the messages
    :raises DatasetError: naming the first problem found
    """
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise DatasetError(f"{where}: arrays {missing} are missing; a dataset holds {list(ARRAY_KEYS)}.")
    obs_space, act_space = meta["observation_space"], meta["action_space"]
    expected = {
        "observations": (tuple(obs_space["shape"]), np.dtype(obs_space["dtype"])),
        "next_observations": (tuple(obs_space["shape"]), np.dtype(obs_space["dtype"])),
        "actions": (tuple(act_space["shape"]), np.dtype(act_space["dtype"])),
        "rewards": ((), np.dtype(np.float32)),
        "terminated": ((), np.dtype(bool)),
        "truncated": ((), np.dtype(bool)),
    }
    n = len(arrays["rewards"])
    if n == 0:
        raise DatasetError(f"{where}: the dataset holds no transitions.")
    for key, (shape, dtype) in expected.items():
        array = arrays[key]
        if array.shape != (n, *shape):
            raise DatasetError(
                f"{where}: {key} has shape {array.shape}, expected {(n, *shape)} from the spaces in {META_FILE}."
            )
        if array.dtype != dtype:
            raise DatasetError(f"{where}: {key} has dtype {array.dtype}, expected {dtype} from the spaces.")
        if dtype.kind == "f" and not np.all(np.isfinite(array)):
            bad = int(np.flatnonzero(~np.isfinite(array).reshape(n, -1).all(axis=1))[0])
            raise DatasetError(f"{where}: {key} holds non-finite values (first at transition {bad}).")


def load_task_dataset(folder: str | os.PathLike) -> TaskDataset:
    """Load and validate one task's dataset folder.

    :param folder: a ``task_XX`` folder written by :func:`write_task_dataset`
    :return: the dataset
    :raises DatasetError: for a missing or damaged file, arrays that do not match the spaces, non-finite
        values, or a checksum that does not match the metadata
    """
    folder = Path(folder)
    meta_path = folder / META_FILE
    if not meta_path.is_file():
        raise DatasetError(f"{meta_path} is missing: {folder} is not a complete task dataset; collect it again.")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DatasetError(f"{meta_path} is not valid JSON ({error}): the file is damaged; collect again.") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise DatasetError(
            f"{meta_path}: format version {meta.get('format_version')!r}, this sb3-dora reads {FORMAT_VERSION}."
        )
    storage = meta.get("storage")
    if storage not in STORAGE_FORMATS:
        raise DatasetError(f"{meta_path}: unknown storage {storage!r}, expected one of {STORAGE_FORMATS}.")
    data_path = folder / NPZ_FILE
    if storage != "npz":
        legacy = folder / LEGACY_MINARI_DIR
        data_path = legacy if legacy.is_dir() and not (folder / MINARI_DIR).exists() else folder / MINARI_DIR
    if not data_path.exists():
        raise DatasetError(f"{data_path} is missing: the dataset in {folder} is incomplete; collect it again.")
    try:
        if storage == "npz":
            with np.load(data_path, allow_pickle=False) as npz:
                arrays = {key: npz[key] for key in npz.files}
        else:
            arrays = _read_minari(data_path)
    except Exception as error:  # zipfile, h5py and numpy each raise their own kinds on damaged files
        raise DatasetError(
            f"{data_path} could not be read ({type(error).__name__}: {error}): the file is truncated or damaged; "
            "collect this task again."
        ) from None
    validate_arrays(arrays, meta, where=str(folder))
    if checksum(arrays) != meta["checksum"]:
        raise DatasetError(f"{folder}: the arrays do not match the checksum in {META_FILE}: the data were altered.")
    return TaskDataset(arrays=arrays, meta=meta, path=folder)
