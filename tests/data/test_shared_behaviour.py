"""The shared behaviour design: one SAC run over all the training tasks, the task redrawn at every episode, its
experience split by task into per-task datasets."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import CHECKPOINT_EVERY_40, acting_at_env_step
from stable_baselines3 import SAC

from sb3_dora.data import MultiTaskDataset, load_task_dataset, load_task_datasets
from sb3_dora.data.collect import SharedBehaviourRecorder, collect, shared_checkpoint_path
from sb3_dora.data.sac_checkpoint import load_task_state
from sb3_dora.data.storage import DatasetError

#: Hopper falls within tens of steps under random actions, so a few hundred transitions hold many episodes of
#: each task; SAC's gradient steps start at 100.
HOPPER_SAC_YAML = """
DoraHopperGravity-v0:
  n_timesteps: 200
  policy: 'MlpPolicy'
  learning_starts: 100
  batch_size: 32
  buffer_size: 1000
  policy_kwargs:
    net_arch: [16]
"""
TASKS = [0, 3]  # gravity multipliers 1.5^u far apart (u 1.08 and -1.49)


@pytest.fixture(scope="module")
def hopper_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("config") / "sac.yml"
    path.write_text(HOPPER_SAC_YAML)
    return path


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory, hopper_config: Path) -> Path:
    out = tmp_path_factory.mktemp("shared")
    collect("DoraHopperGravity-v0", out, tasks=TASKS, config=hopper_config, progress_bar=False, design="shared")
    return out


def _replayed_next_observations(env_id: str, task: int, arrays: dict[str, np.ndarray]) -> np.ndarray:
    """Each recorded ``(s, a)`` stepped again in ``task``'s env from the state ``s`` describes (Hopper's observation
    is its state but the x position, which its dynamics do not depend on)."""
    env = gym.make(env_id, split="train", task=task)
    env.reset(seed=0)
    base = env.unwrapped
    nq = base.model.nq
    replayed = []
    for obs, action in zip(arrays["observations"], arrays["actions"], strict=True):
        base.set_state(np.concatenate([[0.0], obs[: nq - 1]]), obs[nq - 1 :])
        replayed.append(env.step(action)[0])
    env.close()
    return np.array(replayed)


def test_one_run_split_exactly_by_task_each_from_its_own_dynamics(shared: Path) -> None:
    tasks = load_task_datasets(shared)
    assert [t.task_index for t in tasks] == TASKS
    u = [t.meta["task"]["log_scale"] for t in tasks]
    assert abs(u[0] - u[1]) > 2
    for task in tasks:
        assert len(task) == 200  # exactly the budget of each task
        collection = task.meta["collection"]
        assert collection["design"] == "shared" and collection["tasks"] == TASKS
        assert task.meta["env_kwargs"] == {"split": "train", "task": task.task_index}
        assert len(task.meta["episode_returns"]) >= 3  # episodes of this task, with the other task's between them
    # One SAC run: the same seed and the same final behaviour policy in every task's folder.
    assert tasks[0].meta["collection"]["task_seed"] == tasks[1].meta["collection"]["task_seed"]
    a, b = (SAC.load(t.path / "sac_model.zip", device="cpu").policy.state_dict() for t in tasks)
    assert all(th.equal(a[k], b[k]) for k in a)
    assert SAC.load(tasks[0].path / "sac_model.zip", device="cpu").num_timesteps == 400  # 2 tasks x 200 steps
    # Every transition came from its own task's dynamics, and not from the other task's.
    for task, other in ((tasks[0], tasks[1]), (tasks[1], tasks[0])):
        arrays = task.arrays
        own = _replayed_next_observations("DoraHopperGravity-v0", task.task_index, arrays)
        np.testing.assert_allclose(own, arrays["next_observations"], atol=1e-5)
        wrong = _replayed_next_observations("DoraHopperGravity-v0", other.task_index, arrays)
        assert np.abs(wrong - arrays["next_observations"]).max(axis=1).min() > 1e-3


def test_the_task_is_redrawn_per_episode_among_the_open_tasks() -> None:
    env = SharedBehaviourRecorder(gym.make("DoraHopperGravity-v0", split="train"), [2, 5, 8], capacity=30, seed=0)
    drawn, steps = [], 0
    while env.open_tasks:
        env.reset(seed=0 if not drawn else None)
        drawn.append(env.current)
        assert env.get_wrapper_attr("task").index == env.current  # the env runs the drawn task's dynamics
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done, steps = terminated or truncated, steps + 1
    assert env.sizes == {2: 30, 5: 30, 8: 30} and steps == 90  # cut where each task is complete
    assert set(drawn) == {2, 5, 8} and len(drawn) > 3
    last = env.current
    env.reset()  # SAC's VecEnv resets after the last step: nothing more is recorded
    env.step(env.action_space.sample())
    assert env.current == last and env.sizes == {2: 30, 5: 30, 8: 30}


def test_an_interrupted_shared_run_goes_on_to_the_same_data(
    shared: Path, hopper_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def crash() -> None:
        raise RuntimeError("simulated crash")

    out = tmp_path / "data"
    # Checkpoints at SAC steps 40, 80, ...; the crash at step 250 comes after the gradient steps began.
    with (
        acting_at_env_step(monkeypatch, 250, crash, recorder=SharedBehaviourRecorder),
        pytest.raises(RuntimeError, match="simulated crash"),
    ):
        collect(
            "DoraHopperGravity-v0",
            out,
            tasks=TASKS,
            config=hopper_config,
            progress_bar=False,
            design="shared",
            checkpoint=CHECKPOINT_EVERY_40,
        )
    assert not list(out.glob("task_*"))
    assert load_task_state(shared_checkpoint_path(out)).num_timesteps == 240
    collect("DoraHopperGravity-v0", out, tasks=TASKS, config=hopper_config, progress_bar=False, design="shared")
    for k in TASKS:
        name = f"task_{k:02d}"
        assert load_task_dataset(out / name).meta["checksum"] == load_task_dataset(shared / name).meta["checksum"]
    assert not (out / "checkpoints").exists()


def test_designs_do_not_mix_in_one_data_folder(shared: Path, hopper_config: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"other settings \(design: 'shared' there, 'per-task' now"):
        collect("DoraHopperGravity-v0", shared, tasks=TASKS, config=hopper_config, progress_bar=False)
    with pytest.raises(DatasetError, match=r"tasks: \[0, 3\] there, \[0, 3, 9\] now"):  # other tasks shared the run
        collect("DoraHopperGravity-v0", shared, tasks=[0, 3, 9], config=hopper_config, design="shared")
    with pytest.raises(ValueError, match="Unknown behaviour design 'pooled': use one of per-task, shared"):
        collect("DoraHopperGravity-v0", tmp_path, config=hopper_config, design="pooled")
    # Two folders of one family, one of each design, copied into one: refused at load.
    mixed = tmp_path / "mixed"
    collect("DoraHopperGravity-v0", mixed, tasks=[3], transitions=60, config=hopper_config, progress_bar=False)
    (shared / "task_00").rename(mixed / "task_00")
    try:
        with pytest.raises(DatasetError, match="mix behaviour designs"):
            MultiTaskDataset.load(mixed)
    finally:
        (mixed / "task_00").rename(shared / "task_00")


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory, hopper_config: Path) -> Path:
    out = tmp_path_factory.mktemp("two_runs")
    collect("DoraHopperGravity-v0", out, tasks=TASKS, config=hopper_config, progress_bar=False, **TWO_RUNS)
    return out


#: Two shared runs of 200 SAC steps, each recording 100 of every task's 200 transitions.
TWO_RUNS = dict(design="shared", shared_runs=2)


def test_shared_runs_each_give_every_task_its_part(two_runs: Path, hopper_config: Path, tmp_path: Path) -> None:
    # Run 0 of two is the one-run design with half the transitions (its seed, its 2 x 100 steps): the first half
    # of every task's data is that run's, exactly; the second half is run 1's.
    half = tmp_path / "half"
    collect(
        "DoraHopperGravity-v0",
        half,
        tasks=TASKS,
        transitions=100,
        config=hopper_config,
        progress_bar=False,
        design="shared",
    )
    for k in TASKS:
        name = f"task_{k:02d}"
        joined, first = load_task_dataset(two_runs / name), load_task_dataset(half / name)
        assert len(joined.arrays["rewards"]) == 200
        for key in ("observations", "actions", "rewards", "next_observations", "terminated"):
            assert np.array_equal(joined.arrays[key][:100], first.arrays[key])
        assert np.array_equal(joined.arrays["truncated"][:99], first.arrays["truncated"][:99])
        # The part's end ends an episode (the next row is another run's reset): truncated unless it terminated.
        assert joined.arrays["terminated"][99] or joined.arrays["truncated"][99]
        assert not np.array_equal(joined.arrays["observations"][100:], first.arrays["observations"])
        # Both parts are the task's own dynamics.
        replayed = _replayed_next_observations("DoraHopperGravity-v0", k, joined.arrays)
        assert np.allclose(replayed, joined.arrays["next_observations"], atol=1e-6)
        collection = joined.meta["collection"]
        assert collection["shared_runs"] == 2 and len(set(collection["run_seeds"])) == 2
    assert not (two_runs / "checkpoints").exists()  # the parts are gone once the tasks are written


def test_an_interrupted_run_of_several_goes_on_to_the_same_data(
    two_runs: Path, hopper_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def crash() -> None:
        raise RuntimeError("simulated crash")

    out = tmp_path / "data"
    # Run 0 takes the env steps 1 to 200, run 1 the next 200: the crash is at run 1's step 130, after its
    # checkpoint at step 120.
    with (
        acting_at_env_step(monkeypatch, 330, crash, recorder=SharedBehaviourRecorder),
        pytest.raises(RuntimeError, match="simulated crash"),
    ):
        collect(
            "DoraHopperGravity-v0",
            out,
            tasks=TASKS,
            config=hopper_config,
            progress_bar=False,
            checkpoint=CHECKPOINT_EVERY_40,
            **TWO_RUNS,
        )
    assert (out / "checkpoints" / "shared_0.npz").is_file() and not list(out.glob("task_*"))
    assert load_task_state(shared_checkpoint_path(out, 1)).num_timesteps == 120
    # A finished run's part of this collection is not taken into another one (here another seed).
    other = r"shared_0\.npz is a shared run's part recorded with other settings \(seed: 0 there, 1 now\)"
    with pytest.raises(DatasetError, match=other):
        collect("DoraHopperGravity-v0", out, tasks=TASKS, config=hopper_config, seed=1, **TWO_RUNS)
    collect("DoraHopperGravity-v0", out, tasks=TASKS, config=hopper_config, progress_bar=False, **TWO_RUNS)
    for k in TASKS:
        name = f"task_{k:02d}"
        assert load_task_dataset(out / name).meta["checksum"] == load_task_dataset(two_runs / name).meta["checksum"]
    assert not (out / "checkpoints").exists()  # parts, final models and run 1's checkpoints all removed


def test_the_number_of_runs_is_part_of_the_datas_identity(shared: Path, two_runs: Path, hopper_config: Path) -> None:
    with pytest.raises(DatasetError, match=r"other settings \(.*shared_runs"):
        collect("DoraHopperGravity-v0", shared, tasks=TASKS, config=hopper_config, progress_bar=False, **TWO_RUNS)
    with pytest.raises(DatasetError, match=r"other settings \(.*shared_runs"):
        collect(
            "DoraHopperGravity-v0", two_runs, tasks=TASKS, config=hopper_config, progress_bar=False, design="shared"
        )
    with pytest.raises(ValueError, match="shared_runs=2 needs design='shared'"):
        collect("DoraHopperGravity-v0", two_runs, tasks=TASKS, config=hopper_config, shared_runs=2)
    with pytest.raises(ValueError, match="shared_runs must be an integer >= 1, got 0"):
        collect("DoraHopperGravity-v0", two_runs, tasks=TASKS, config=hopper_config, design="shared", shared_runs=0)
