"""SAC behaviour-data collection: end to end through both storages, determinism, resume after interruption (of a
whole run, and of a task from its checkpoint)."""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import acting_at_env_step, collect_until_a_step_fails
from stable_baselines3 import SAC
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_dora.checkpoint import TrainingInterrupted, previous_path
from sb3_dora.data import MultiTaskDataset, load_task_dataset, load_task_datasets
from sb3_dora.data.collect import collect, sac_hyperparams
from sb3_dora.data.sac_checkpoint import dumps_env, load_task_state, task_checkpoint_path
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


@pytest.mark.smoke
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


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_resume_after_an_interrupted_run(
    signum: signal.Signals, collected: Path, tiny_sac_config: Path, tmp_path: Path
) -> None:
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
    process.send_signal(signum)  # SIGTERM to the command alone: it stops its workers as Ctrl-C does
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


def _same_as_uninterrupted(out: Path, collected: Path) -> None:
    """Task 0 in ``out`` has the data and the behaviour policy of the uninterrupted collection, and its checkpoints
    are gone."""
    reference, again = load_task_dataset(collected / "task_00"), load_task_dataset(out / "task_00")
    assert again.meta["checksum"] == reference.meta["checksum"]
    a = SAC.load(out / "task_00" / "sac_model.zip", device="cpu").policy.state_dict()
    b = SAC.load(collected / "task_00" / "sac_model.zip", device="cpu").policy.state_dict()
    assert all(th.equal(a[k], b[k]) for k in b)
    assert not (out / "checkpoints").exists()


@pytest.mark.parametrize(
    ("crash", "damaged"),
    [(60, False), (150, False), (150, True)],
    ids=["among-the-random-steps", "after-learning-starts", "current-checkpoint-damaged"],
)
def test_an_interrupted_task_goes_on_from_its_checkpoint_to_the_same_data(
    crash: int,
    damaged: bool,
    collected: Path,
    tiny_sac_config: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # learning_starts is 100: the crash at step 60 comes in the random actions, the one at step 150 after SAC's
    # gradient steps began. Checkpoints are written at SAC steps 40, 80 and 120.
    out = tmp_path / "data"
    collect_until_a_step_fails(out, tiny_sac_config, crash, monkeypatch)
    ckpt = task_checkpoint_path(out, 0)
    assert not (out / "task_00").exists()
    assert load_task_state(ckpt).num_timesteps == (crash - 1) // 40 * 40
    if damaged:  # a checkpoint cut short, as a full disk leaves it: the previous one (step 80) is used
        ckpt.write_bytes(ckpt.read_bytes()[:1000])
    collect("DoraPendulumGravity-v0", out, tasks=[0], config=tiny_sac_config, progress_bar=False)
    err = capsys.readouterr().err
    resumed_from = previous_path(ckpt) if damaged else ckpt
    assert f"resuming from checkpoint {resumed_from}" in err
    assert (f"checkpoint {ckpt} is damaged" in err) == damaged
    _same_as_uninterrupted(out, collected)


def test_sigterm_stops_a_task_with_a_checkpoint_that_other_settings_cannot_resume(
    collected: Path, tiny_sac_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def sigterm() -> None:
        os.kill(os.getpid(), signal.SIGTERM)  # the checkpointer's handler records it

    out = tmp_path / "data"
    with (
        acting_at_env_step(monkeypatch, 70, sigterm) as calls,
        pytest.raises(TrainingInterrupted, match=r"SIGTERM after SAC step 70: .*run the same command again") as stop,
    ):
        collect("DoraPendulumGravity-v0", out, tasks=[0], config=tiny_sac_config, progress_bar=False)
    assert stop.value.checkpoint == task_checkpoint_path(out, 0)
    assert load_task_state(stop.value.checkpoint).num_timesteps == 70
    assert len(calls) == 70  # it stopped before the next step

    with pytest.raises(DatasetError, match=r"checkpoint .*task_00.zip .*other settings \(seed: 0 there, 1 now\)"):
        collect("DoraPendulumGravity-v0", out, tasks=[0], seed=1, config=tiny_sac_config, progress_bar=False)
    collect("DoraPendulumGravity-v0", out, tasks=[0], config=tiny_sac_config, progress_bar=False)
    _same_as_uninterrupted(out, collected)


def test_an_env_pickled_with_its_state_goes_on_as_the_original() -> None:
    def make() -> DummyVecEnv:
        env = DummyVecEnv([lambda: Monitor(gym.make("DoraCheetahTorso-v0", split="train", task=3))])
        env.seed(1)
        env.reset()
        return env

    env, actions = make(), np.random.default_rng(0).uniform(-1, 1, (1200, 1, 6)).astype(np.float32)
    for action in actions[:137]:  # mid-episode: positions, velocities, the solver's warm start, the torso's mass
        env.step(action)
    copies = {"with its state": pickle.loads(dumps_env(env)), "by EzPickle": pickle.loads(pickle.dumps(env))}
    ends = 0
    same = dict.fromkeys(copies, True)
    for action in actions[137:]:  # 1063 steps: across the end of the episode at 1000 and the reset
        obs, rewards, dones, _ = env.step(action)
        ends += int(dones[0])
        for name, copy in copies.items():
            obs2, rewards2, _, _ = copy.step(action)
            same[name] &= np.array_equal(obs, obs2) and np.array_equal(rewards, rewards2)
    assert ends == 1
    assert same == {"with its state": True, "by EzPickle": False}


def test_rerun_with_other_settings_is_refused(collected: Path, tiny_sac_config: Path) -> None:
    with pytest.raises(DatasetError, match=r"other settings \(transitions: 300 there, 400 now\)"):
        collect("DoraPendulumGravity-v0", collected, tasks=[0], transitions=400, config=tiny_sac_config)
    with pytest.raises(DatasetError, match=r"env: 'DoraPendulumGravity-v0' there, 'DoraHopperGravity-v0' now"):
        collect(
            "DoraHopperGravity-v0",
            collected,
            tasks=[0],
            transitions=300,
            config=Path(__file__).parents[2] / "zoo_configs" / "sac.yml",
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
        pendulum = env_id in ("DoraPendulumGravity-v0", "DoraPendulumActuator-v0")  # the second: not the paper's
        assert budget == (40_000 if pendulum else 200_000)
        assert policy == "MlpPolicy"
