"""MultiTaskDataset: window layout, zero padding, episode and task boundaries, sampling, cross-task checks."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import synthetic_task

from sb3_dora.data import DatasetError, MultiTaskDataset


def token(t: float, prev_action_t: float | None) -> list[float]:
    """The token (s_t, a_{t-1}) of the synthetic data; a_{t-1} = 0 at an episode start."""
    return [t, t + 100, 0.0 if prev_action_t is None else -(prev_action_t + 1)]


ZERO = [0.0, 0.0, 0.0]


@pytest.fixture
def dataset() -> MultiTaskDataset:
    # Task 0: an episode of 3 (terminated), then an unfinished one of 5. Task 1: one finished episode of 4.
    return MultiTaskDataset(
        [synthetic_task(0, [3, 5], [True, False]), synthetic_task(1, [4], [True], base=1000.0)], history_len=4
    )


def test_window_layout_padding_and_boundaries(dataset: MultiTaskDataset) -> None:
    w = dataset.windows(np.array([0, 2, 3, 4, 7]))
    assert w.shape == (5, 4, 3) and w.dtype == np.float32
    np.testing.assert_array_equal(w[0], [ZERO, ZERO, ZERO, token(0, None)])
    np.testing.assert_array_equal(w[1], [ZERO, token(0, None), token(1, 0), token(2, 1)])
    # t = 3 starts the second episode: nothing of the first one leaks in, and a_{t-1} is zero.
    np.testing.assert_array_equal(w[2], [ZERO, ZERO, ZERO, token(3, None)])
    np.testing.assert_array_equal(w[3], [ZERO, ZERO, token(3, None), token(4, 3)])
    np.testing.assert_array_equal(w[4], [token(4, 3), token(5, 4), token(6, 5), token(7, 6)])


def test_windows_never_cross_tasks(dataset: MultiTaskDataset) -> None:
    # Global index 8 is task 1's first transition; task 0's unfinished last episode ends just before it.
    w = dataset.windows(np.array([8, 9]))
    np.testing.assert_array_equal(w[0], [ZERO, ZERO, ZERO, token(1000, None)])
    np.testing.assert_array_equal(w[1], [ZERO, ZERO, token(1000, None), token(1001, 1000)])
    np.testing.assert_array_equal(dataset.task_ids, [0] * 8 + [1] * 4)


def test_next_window_ends_at_the_next_state(dataset: MultiTaskDataset) -> None:
    nw = dataset.next_windows(np.array([2, 7]))
    # The last token is (s_{t+1}, a_t); the rest is the window of t shifted by one.
    np.testing.assert_array_equal(nw[0, :3], [token(0, None), token(1, 0), token(2, 1)])
    np.testing.assert_array_equal(nw[0, 3], [2.5, 102.5, -3.0])
    np.testing.assert_array_equal(nw[1, :3], dataset.windows(np.array([7]))[0, 1:])
    np.testing.assert_array_equal(nw[1, 3], [7.5, 107.5, -8.0])
    # Within an episode, the next window of t is the window of t + 1.
    np.testing.assert_array_equal(dataset.next_windows(np.array([4])), dataset.windows(np.array([5])))


def test_sampling_is_uniform_over_tasks_then_transitions(dataset: MultiTaskDataset) -> None:
    rng = np.random.default_rng(0)
    windows, task_ids = dataset.sample_windows(20000, rng)
    assert windows.shape == (20000, 4, 3)
    # Task 0 has 8 transitions and task 1 only 4, yet each is drawn half of the time.
    assert abs(np.mean(task_ids == 1) - 0.5) < 0.02
    t = dataset.sample_indices(20000, np.random.default_rng(1))
    counts = np.bincount(t, minlength=len(dataset))
    assert counts[:8].min() > 0.8 * 10000 / 8 and counts[8:].min() > 0.8 * 10000 / 4
    batch = dataset.sample_transitions(64, np.random.default_rng(2))
    np.testing.assert_array_equal(batch["windows"], dataset.windows(batch["indices"]))
    np.testing.assert_array_equal(batch["observations"], batch["windows"][:, -1, :2])
    np.testing.assert_array_equal(batch["next_observations"], batch["next_windows"][:, -1, :2])
    np.testing.assert_array_equal(batch["actions"], batch["next_windows"][:, -1, 2:])
    same = dataset.sample_transitions(64, np.random.default_rng(2))
    np.testing.assert_array_equal(same["indices"], batch["indices"])


def test_return_range_uses_finished_episodes(dataset: MultiTaskDataset) -> None:
    # Finished episodes: task 0's first (3 steps of reward 1), task 1's (4 steps); the unfinished one is left out.
    assert dataset.return_range() == (3.0, 4.0)
    assert dataset.n_tasks == 2 and dataset.token_dim == 3


def test_mixed_families_and_duplicate_indices_are_refused() -> None:
    with pytest.raises(DatasetError, match="mix env families"):
        MultiTaskDataset(
            [synthetic_task(0, [3], [True]), synthetic_task(1, [3], [True], env_id="DoraHopperGravity-v0")]
        )
    with pytest.raises(DatasetError, match=r"Task indices \[0\] appear more than once"):
        MultiTaskDataset([synthetic_task(0, [3], [True]), synthetic_task(0, [4], [True])])
    with pytest.raises(ValueError, match="history_len must be a positive integer"):
        MultiTaskDataset([synthetic_task(0, [3], [True])], history_len=0)


def test_replay_order_and_growing_buffer(dataset: MultiTaskDataset) -> None:
    # Whole episodes, round-robin over the tasks: task 0's first, task 1's first, then task 0's second.
    assert dataset.replay_order().tolist() == [0, 1, 2, 8, 9, 10, 11, 3, 4, 5, 6, 7]
    t = dataset.sample_indices(500, np.random.default_rng(0), buffer_size=5)
    assert set(t) == {0, 1, 2, 8, 9}


def test_a_subset_keeps_whole_tasks_and_part_of_their_data() -> None:
    from conftest import synthetic_task

    tasks = [synthetic_task(k, [4, 6, 5, 5], [True, True, True, False], base=1000.0 * k) for k in (0, 3, 7)]
    data = MultiTaskDataset(tasks, history_len=3)
    # Tasks 3 and 7 only: never a transition of task 0, each task's rows as they were.
    two = data.subset(tasks=[7, 3])
    assert two.task_indices.tolist() == [3, 7] and len(two) == 40
    for position, original in enumerate((1, 2)):
        np.testing.assert_array_equal(
            two.observations[two.task_ids == position], data.observations[data.task_ids == original]
        )
    # Its windows hold only those tasks' states (s_t = 1000 k + t) or the zero padding.
    firsts = two.windows(np.arange(len(two)))[..., 0]
    assert np.all((firsts == 0) | ((firsts >= 3000) & (firsts < 3020)) | ((firsts >= 7000) & (firsts < 7020)))
    # The first half of each task in collection order: 10 of 20 transitions, the second episode cut after 6.
    half = data.subset(fraction=0.5)
    assert len(half) == 30 and half.counts.tolist() == [10, 10, 10]
    np.testing.assert_array_equal(half.observations[:10], data.observations[:10])
    assert half.tasks[0].meta["episode_returns"] == [4.0, 6.0]  # the finished episodes kept (rewards are 1)
    # A seeded random half of whole finished episodes (the unfinished last one is never chosen).
    random_half = data.subset(fraction=0.5, mode="random", seed=1)
    assert random_half.counts.min() >= 10
    for task in random_half.tasks:
        assert sum(task.meta["episode_lengths"]) == len(task.arrays["rewards"])  # whole episodes only
    assert data.subset(fraction=0.5, mode="random", seed=1).counts.tolist() == random_half.counts.tolist()
    with pytest.raises(ValueError, match=r"no task\(s\) \[5\]: its tasks are \[0, 3, 7\]"):
        data.subset(tasks=[5])
    with pytest.raises(ValueError, match=r"fraction must be in \(0, 1\]"):
        data.subset(fraction=0.0)
