"""Datasets by Minari id: a family collected into Minari's root is found, loaded and recovered by Minari itself, by
every command of ours, and by what d3rlpy's Minari loader reads."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import RANDOM_SAC_YAML, synthetic_task

from sb3_dora.cli import main
from sb3_dora.data import DatasetError, MultiTaskDataset, load_task_dataset
from sb3_dora.data.storage import family_namespace, write_task_dataset

NAMESPACE = "sb3-dora/pendulum-gravity"


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two Pendulum-gravity tasks of 200 random-action transitions, collected by `sb3-dora collect` without --out
    into a Minari root of the test's own."""
    root = tmp_path_factory.mktemp("minari_root")
    config = tmp_path_factory.mktemp("config") / "random.yml"
    config.write_text(RANDOM_SAC_YAML)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        arguments = ["collect", "--env", "DoraPendulumGravity-v0", "--tasks", "0,1", "--transitions", "200"]
        assert main([*arguments, "--config", str(config), "--no-progress"]) == 0
    return root


@pytest.fixture
def in_root(minari_root: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    return minari_root


def test_family_namespaces() -> None:
    assert family_namespace("DoraCheetahGravity-v0") == "sb3-dora/cheetah-gravity"
    assert family_namespace("DoraCheetahDof-v0") == "sb3-dora/cheetah-dof"
    assert family_namespace("nonstationary_envs:DoraHopperGravity-v0") == "sb3-dora/hopper-gravity"


def test_minari_lists_and_loads_each_task_by_id(in_root: Path) -> None:
    import minari
    from minari.namespace import get_namespace_metadata, list_local_namespaces

    ids = [f"{NAMESPACE}/task-00-v0", f"{NAMESPACE}/task-01-v0"]
    assert sorted(minari.list_local_datasets()) == ids
    assert NAMESPACE in list_local_namespaces()
    assert get_namespace_metadata(NAMESPACE)["env_id"] == "DoraPendulumGravity-v0"
    dataset = minari.load_dataset(ids[1])
    assert dataset.total_steps == 200 and dataset.id == ids[1]
    ours = load_task_dataset(in_root / NAMESPACE / "task-01-v0")
    episodes = list(dataset.iterate_episodes())
    np.testing.assert_array_equal(np.concatenate([e.actions for e in episodes]), ours.arrays["actions"])
    metadata = dataset.storage.metadata
    assert metadata["algorithm_name"] == "SAC" and metadata["behaviour_design"] == "per-task"
    assert metadata["task"]["index"] == 1 and metadata["collection"]["n_transitions"] == 200


@pytest.mark.smoke
def test_the_minari_cli_lists_the_tasks(in_root: Path) -> None:
    from minari.cli import app
    from typer.testing import CliRunner

    result = CliRunner().invoke(app, ["list", "local"], env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    assert f"{NAMESPACE}/task-00-v0" in result.output and f"{NAMESPACE}/task-01-v0" in result.output


def test_recover_environment_gives_the_task_and_the_nonstationary_test(in_root: Path) -> None:
    import minari

    dataset = minari.load_dataset(f"{NAMESPACE}/task-01-v0")
    meta = load_task_dataset(in_root / NAMESPACE / "task-01-v0").meta
    env = dataset.recover_environment()
    _, info = env.reset(seed=0)
    assert info["task"]["index"] == 1 and info["task"]["split"] == "train"
    assert info["task"]["multiplier"] == pytest.approx(meta["task"]["multiplier"])
    test_env = dataset.recover_environment(eval_env=True)
    assert test_env.get_wrapper_attr("change_every") == 50
    _, info = test_env.reset(seed=0)
    assert info["task"]["split"] == "nonstationary"


def test_reference_scores_are_the_family_range_in_every_task(in_root: Path) -> None:
    import minari

    family = MultiTaskDataset.load(NAMESPACE)  # by namespace, as every command takes it
    assert family.n_tasks == 2
    low, high = family.return_range()
    for task in ("task-00-v0", "task-01-v0"):
        dataset = minari.load_dataset(f"{NAMESPACE}/{task}")
        # task 0 was written before task 1 existed: its range was updated once the family was complete
        assert (dataset.storage.metadata["ref_min_score"], dataset.storage.metadata["ref_max_score"]) == (low, high)
    own = [r for r in load_task_dataset(in_root / NAMESPACE / "task-00-v0").meta["episode_returns"]]
    others = [r for r in load_task_dataset(in_root / NAMESPACE / "task-01-v0").meta["episode_returns"]]
    assert (low, high) == (min(own + others), max(own + others))


def test_what_d3rlpys_minari_loader_reads(in_root: Path) -> None:
    """d3rlpy 2.8 pins gymnasium 1.0, so it cannot be installed beside this package: this test reads what
    ``d3rlpy.datasets.get_minari`` reads, the way it reads it."""
    import minari

    dataset = minari.load_dataset(f"{NAMESPACE}/task-00-v0", download=True)  # found locally: nothing downloads
    env = dataset.recover_environment()
    env.unwrapped.render_mode = None
    assert isinstance(env.observation_space, gym.spaces.Box)
    assert env.spec.max_episode_steps == 1000
    steps = 0
    for episode in dataset:
        assert len(episode.observations) == len(episode.actions) + 1
        assert len(episode.rewards) == len(episode.terminations) == len(episode.truncations) == len(episode.actions)
        steps += len(episode.actions)
    assert steps == dataset.total_steps == 200


def test_every_command_takes_the_namespace(in_root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from sb3_dora import DORA
    from sb3_dora.zoo import prepare_train_arguments

    assert main(["inspect", NAMESPACE]) == 0
    assert "DoraPendulumGravity-v0, 2 task(s)" in capsys.readouterr().out
    model = DORA(dataset=NAMESPACE, encoder_steps=2, batch_size=8, policy_kwargs={"net_arch": [8]}, device="cpu")
    assert model.dataset.n_tasks == 2
    argv = ["--env", "DoraPendulumGravity-v0", "-params", f"dataset:'{NAMESPACE}'"]
    assert "-params" in prepare_train_arguments(argv, str(in_root))


def test_a_second_collection_with_other_settings_is_refused(in_root: Path, tmp_path: Path) -> None:
    config = tmp_path / "random.yml"
    config.write_text(RANDOM_SAC_YAML)
    before = json.loads((in_root / NAMESPACE / "task-00-v0" / "meta.json").read_text())
    arguments = ["collect", "--env", "DoraPendulumGravity-v0", "--tasks", "0", "--transitions", "300"]
    assert main([*arguments, "--config", str(config), "--no-progress"]) == 1
    assert json.loads((in_root / NAMESPACE / "task-00-v0" / "meta.json").read_text()) == before


def test_an_unknown_namespace_says_how_to_collect_it(in_root: Path) -> None:
    with pytest.raises(DatasetError, match=r"neither a folder nor a Minari namespace.*sb3-dora collect --env"):
        MultiTaskDataset.load("sb3-dora/no-such-family")


def test_a_bad_namespace_is_refused_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["collect", "--env", "DoraPendulumGravity-v0", "--out", str(tmp_path), "--namespace", "a b"]) == 1
    assert "Invalid Minari namespace 'a b'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_a_folder_datasets_minari_id_and_env_spec(tmp_path: Path) -> None:
    from minari import MinariDataset

    task = synthetic_task(3, [3, 5], [True, False])
    folder = write_task_dataset(tmp_path, task.arrays, task.meta)
    dataset = MinariDataset(folder / "data")
    assert dataset.id == "sb3-dora/pendulum-gravity/task-03-v0"
    _, info = dataset.recover_environment().reset(seed=0)
    assert info["task"]["index"] == 3 and info["task"]["split"] == "train"
    # alone in its folder the task's range is its own finished episode's
    assert (dataset.storage.metadata["ref_min_score"], dataset.storage.metadata["ref_max_score"]) == (3.0, 3.0)


def test_data_of_earlier_versions_still_load(tmp_path: Path) -> None:
    task = synthetic_task(0, [3, 5], [True, False])
    folder = write_task_dataset(tmp_path, task.arrays, task.meta)
    shutil.move(folder / "data", folder / "minari")  # the sub-folder's name before Minari ids
    np.testing.assert_array_equal(load_task_dataset(folder).arrays["rewards"], task.arrays["rewards"])
