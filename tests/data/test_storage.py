"""Task datasets on disk: round trip through both storages, atomic writes, and every validation error."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import synthetic_task

from sb3_dora.data import DatasetError, MultiTaskDataset, load_task_dataset, load_task_datasets
from sb3_dora.data.storage import ARRAY_KEYS, META_FILE, NPZ_FILE, write_task_dataset


def _write(tmp_path: Path, storage: str, index: int = 0, **kwargs) -> Path:
    task = synthetic_task(index, [3, 5], [True, False], **kwargs)
    return write_task_dataset(tmp_path, task.arrays, task.meta, storage=storage)


@pytest.mark.parametrize("storage", ["minari", "npz"])
def test_round_trip(tmp_path: Path, storage: str) -> None:
    original = synthetic_task(3, [3, 5], [True, False])
    folder = write_task_dataset(tmp_path, original.arrays, original.meta, storage=storage)
    assert folder.name == "task_03"
    loaded = load_task_dataset(folder)
    for key in ARRAY_KEYS:
        np.testing.assert_array_equal(loaded.arrays[key], original.arrays[key])
        assert loaded.arrays[key].dtype == original.arrays[key].dtype
    assert loaded.meta["storage"] == storage
    assert loaded.meta["episode_returns"] == [3.0] and loaded.meta["episode_lengths"] == [3]
    assert loaded.observation_space.shape == (2,) and loaded.task_index == 3
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]


def test_minari_storage_is_readable_by_minari(tmp_path: Path) -> None:
    from minari import MinariDataset

    folder = _write(tmp_path, "minari")
    dataset = MinariDataset(str((folder / "data").resolve()))
    assert dataset.total_episodes == 2 and dataset.total_steps == 8
    episode = next(dataset.iterate_episodes())
    assert episode.observations.shape == (4, 2) and episode.terminations[-1]


def test_a_finished_task_is_never_overwritten(tmp_path: Path) -> None:
    folder = _write(tmp_path, "npz")
    before = (folder / NPZ_FILE).read_bytes()
    with pytest.raises(DatasetError, match="already exists"):
        _write(tmp_path, "npz")
    assert (folder / NPZ_FILE).read_bytes() == before


def test_a_failed_write_leaves_nothing(tmp_path: Path) -> None:
    task = synthetic_task(0, [3], [True])

    def broken_writer(path: Path) -> None:
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_task_dataset(tmp_path, task.arrays, task.meta, storage="npz", extra_files={"model.zip": broken_writer})
    assert list(tmp_path.iterdir()) == []


def test_missing_files(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="is not a folder"):
        load_task_datasets(tmp_path / "nothing")
    with pytest.raises(DatasetError, match="holds no task dataset"):
        load_task_datasets(tmp_path)
    folder = _write(tmp_path, "npz")
    (folder / NPZ_FILE).unlink()
    with pytest.raises(DatasetError, match=r"transitions.npz is missing.*collect it again"):
        load_task_dataset(folder)
    (folder / META_FILE).unlink()
    with pytest.raises(DatasetError, match=r"meta.json is missing"):
        load_task_dataset(folder)


@pytest.mark.parametrize("storage", ["minari", "npz"])
def test_truncated_files(tmp_path: Path, storage: str) -> None:
    folder = _write(tmp_path, storage)
    data = folder / NPZ_FILE if storage == "npz" else folder / "data" / "main_data.hdf5"
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    with pytest.raises(DatasetError, match="truncated or damaged"):
        load_task_dataset(folder)
    meta = folder / META_FILE
    meta.write_text(meta.read_text()[:40])
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_task_dataset(folder)


def _replace_arrays(folder: Path, **changes: np.ndarray) -> None:
    with np.load(folder / NPZ_FILE) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays.update(changes)
    np.savez(folder / NPZ_FILE, **arrays)


def test_shape_dtype_and_value_errors(tmp_path: Path) -> None:
    folder = _write(tmp_path, "npz")
    good = load_task_dataset(folder).arrays
    _replace_arrays(folder, observations=np.zeros((8, 3)))
    with pytest.raises(DatasetError, match=r"observations has shape \(8, 3\), expected \(8, 2\)"):
        load_task_dataset(folder)
    _replace_arrays(folder, observations=good["observations"].astype(np.float32))
    with pytest.raises(DatasetError, match="observations has dtype float32, expected float64"):
        load_task_dataset(folder)
    actions = good["actions"].copy()
    actions[5] = np.nan
    _replace_arrays(folder, observations=good["observations"], actions=actions)
    with pytest.raises(DatasetError, match=r"actions holds non-finite values \(first at transition 5\)"):
        load_task_dataset(folder)
    rewards = good["rewards"].copy()
    rewards[0] = 7.0
    _replace_arrays(folder, actions=good["actions"], rewards=rewards)
    with pytest.raises(DatasetError, match="do not match the checksum"):
        load_task_dataset(folder)
    with pytest.raises(DatasetError, match="non-finite"):
        bad = synthetic_task(1, [3], [True])
        bad.arrays["rewards"][1] = np.inf
        write_task_dataset(tmp_path, bad.arrays, bad.meta, storage="npz")
    other = synthetic_task(2, [3], [True])
    with pytest.raises(DatasetError, match="Unknown storage 'parquet'"):
        write_task_dataset(tmp_path, other.arrays, other.meta, storage="parquet")


def test_mixed_families_and_duplicates_on_disk(tmp_path: Path) -> None:
    _write(tmp_path, "npz", index=0)
    _write(tmp_path, "minari", index=1)
    assert MultiTaskDataset.load(tmp_path).n_tasks == 2
    shutil.copytree(tmp_path / "task_00", tmp_path / "task_05")
    with pytest.raises(DatasetError, match=r"Task indices \[0\] appear more than once"):
        MultiTaskDataset.load(tmp_path)
    shutil.rmtree(tmp_path / "task_05")
    meta_path = tmp_path / "task_01" / META_FILE
    meta = json.loads(meta_path.read_text())
    meta["env_id"] = "DoraHopperGravity-v0"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="mix env families"):
        MultiTaskDataset.load(tmp_path)
