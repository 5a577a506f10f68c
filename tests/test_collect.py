"""SAC behaviour-data collection: end to end through both storages, determinism, resume after interruption."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sb3_dora.data import MultiTaskDataset, load_task_dataset, load_task_datasets
from sb3_dora.data.collect import collect, sac_hyperparams
from sb3_dora.data.storage import DatasetError, checksum


def test_collected_end_to_end(collected: Path) -> None:
    tasks = load_task_datasets(collected)
    assert [t.task_index for t in tasks] == [0, 1]
    for task in tasks:
        assert len(task) == 300
        assert task.meta["storage"] == "minari"
        assert task.meta["env_kwargs"] == {"split": "train", "task": task.task_index}
        assert task.meta["collection"]["algorithm"] == "SAC"
        assert task.meta["collection"]["hyperparameters"]["learning_starts"] == 100
        assert task.meta["task"]["parameter"] == "gravity"
        assert task.meta["task"]["multiplier"] == pytest.approx(1.5 ** task.meta["task"]["log_scale"])
        assert task.meta["episode_returns"] and len(task.meta["episode_returns"]) == len(task.meta["episode_lengths"])
        assert (task.path / "sac_model.zip").is_file()
        # Consecutive transitions of an episode chain: s'_t == s_{t+1}.
        done = task.arrays["terminated"] | task.arrays["truncated"]
        inside = ~done[:-1]
        np.testing.assert_array_equal(
            task.arrays["next_observations"][:-1][inside], task.arrays["observations"][1:][inside]
        )
    dataset = MultiTaskDataset(tasks)
    assert dataset.return_range()[0] < dataset.return_range()[1]


def test_saved_sac_model_loads_and_acts(collected: Path) -> None:
    from stable_baselines3 import SAC

    model = SAC.load(collected / "task_00" / "sac_model.zip", device="cpu")
    task = load_task_dataset(collected / "task_00")
    action, _ = model.predict(task.arrays["observations"][:5], deterministic=True)
    assert action.shape == (5, 1) and np.all(np.abs(action) <= 1)


def test_same_seed_same_data_in_workers_and_npz(collected: Path, tiny_sac_config: Path, tmp_path: Path) -> None:
    collect(
        "DoraPendulumGravity-v0",
        tmp_path,
        tasks=[1, 0],
        n_jobs=2,
        storage="npz",
        config=tiny_sac_config,
        progress_bar=False,
    )
    for reference, again in zip(load_task_datasets(collected), load_task_datasets(tmp_path), strict=True):
        assert again.meta["storage"] == "npz"
        assert checksum(again.arrays) == checksum(reference.arrays) == again.meta["checksum"]
    other_seed = tmp_path / "seed1"
    collect(
        "DoraPendulumGravity-v0",
        other_seed,
        tasks=[0],
        seed=1,
        storage="npz",
        config=tiny_sac_config,
        progress_bar=False,
    )
    assert (
        load_task_dataset(other_seed / "task_00").meta["checksum"]
        != load_task_dataset(collected / "task_00").meta["checksum"]
    )


def test_resume_after_an_interrupted_run(collected: Path, tiny_sac_config: Path, tmp_path: Path) -> None:
    out = tmp_path / "data"
    command = [
        sys.executable,
        "-m",
        "sb3_dora.cli",
        "collect",
        "--env",
        "DoraPendulumGravity-v0",
        "--out",
        str(out),
        "--tasks",
        "0,1,2",
        "--n-jobs",
        "2",
        "--config",
        str(tiny_sac_config),
        "--no-progress",
    ]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "task_00").exists() and not (out / "task_01").exists():
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, "no task finished in time"
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)  # Ctrl-C
    _, stderr = process.communicate(timeout=60)
    assert process.returncode in (0, 130), stderr
    if process.returncode == 130:
        assert "finished tasks are kept" in stderr
    finished = load_task_datasets(out)  # whatever is there is complete and valid
    assert 1 <= len(finished) <= 3

    # A stale temporary folder from a process that no longer exists is cleaned up on the next run.
    stale = out / ".tmp-task_02-999999999-deadbeef"
    stale.mkdir(exist_ok=True)
    mtimes = {t.path.name: (t.path / "meta.json").stat().st_mtime_ns for t in finished}
    collect("DoraPendulumGravity-v0", out, tasks=[0, 1, 2], config=tiny_sac_config, progress_bar=False)
    tasks = load_task_datasets(out)
    assert [t.task_index for t in tasks] == [0, 1, 2]
    assert not [p for p in out.iterdir() if p.name.startswith(".tmp")]
    for name, mtime in mtimes.items():  # finished tasks were skipped, not collected again
        assert (out / name / "meta.json").stat().st_mtime_ns == mtime
    for reference, again in zip(load_task_datasets(collected), tasks[:2], strict=True):
        assert again.meta["checksum"] == reference.meta["checksum"]


def test_rerun_with_other_settings_is_refused(collected: Path, tiny_sac_config: Path) -> None:
    with pytest.raises(DatasetError, match=r"other settings \(transitions: 300 there, 400 now\)"):
        collect("DoraPendulumGravity-v0", collected, tasks=[0], transitions=400, config=tiny_sac_config)
    with pytest.raises(DatasetError, match=r"env: 'DoraPendulumGravity-v0' there, 'DoraHopperGravity-v0' now"):
        collect(
            "DoraHopperGravity-v0",
            collected,
            tasks=[0],
            transitions=300,
            config=Path(__file__).parents[1] / "zoo_configs" / "sac.yml",
        )


def test_bad_collection_arguments(tmp_path: Path, tiny_sac_config: Path) -> None:
    with pytest.raises(ValueError, match="registered families"):
        collect("HalfCheetah-v5", tmp_path)
    with pytest.raises(ValueError, match="use an integer from 0 to 9"):
        collect("DoraPendulumGravity-v0", tmp_path, tasks=[10], config=tiny_sac_config)
    with pytest.raises(ValueError, match="n_jobs must be at least 1"):
        collect("DoraPendulumGravity-v0", tmp_path, n_jobs=0)
    with pytest.raises(ValueError, match="Unknown storage"):
        collect("DoraPendulumGravity-v0", tmp_path, storage="csv")
    with pytest.raises(ValueError, match="has no entry for 'DoraCheetahDof-v0'"):
        collect("DoraCheetahDof-v0", tmp_path, config=tiny_sac_config)
    with pytest.raises(ValueError, match=r"Unknown SAC hyperparameters \['learning_rat'\]"):
        sac_hyperparams({"n_timesteps": 10, "learning_rat": 0.1})
    with pytest.raises(ValueError, match="does not support the rl-zoo keys"):
        sac_hyperparams({"n_timesteps": 10, "normalize": True})


def test_packaged_sac_config_has_the_paper_budgets() -> None:
    import nonstationary_envs
    from sb3_dora.config import default_config_path, load_hyperparams

    for env_id in [e for e in nonstationary_envs.FAMILIES if e.startswith("Dora")]:
        budget, policy, _ = sac_hyperparams(load_hyperparams(env_id, default_config_path("sac")))
        assert budget == (40_000 if env_id == "DoraPendulumGravity-v0" else 200_000)
        assert policy == "MlpPolicy"
