"""Which tasks exist: the seeded task sets of the DORA protocol.

A task is one value of the changed dynamics parameter, written as a log-scale ``u`` with multiplier
``m = 1.5 ** u`` applied to the parameter's default (paper, appendix "Environment Details"):

- ``train`` and ``iid``: ``u ~ U[-1.5, 1.5]``;
- ``ood``: ``u ~ U([-1.8, -1.5] U [1.5, 1.8])``;
- ``nonstationary``: ``u ~ U[-1.8, 1.8]`` (the union of the two).

Each split holds ``N_TASKS`` tasks drawn once from a fixed seed, so every user, every run and every machine sees
the same tasks. The sets depend on the split only, not on the environment family: the family only decides *which*
parameter the multiplier scales.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

#: Base of the multiplier: ``m = MULTIPLIER_BASE ** u``.
MULTIPLIER_BASE = 1.5
#: Number of tasks in each split (paper: 10 training tasks and 10 test tasks per protocol).
N_TASKS = 10
#: The splits, in the order used to derive their seeds.
SPLITS = ("train", "iid", "ood", "nonstationary")
#: Largest ``|u|`` any split uses; an explicit log-scale outside ``[-LOG_SCALE_LIMIT, LOG_SCALE_LIMIT]`` is refused.
LOG_SCALE_LIMIT = 1.8
#: Seed of the task sets. Changing it changes every task of every split: never do so for a released version.
TASK_SET_SEED = 20240721

_IID_LIMIT = 1.5


@dataclass(frozen=True)
class Task(Mapping):
    """One task: a multiplier of the family's dynamics parameter.

    Readable as an object (``task.log_scale``) and as a mapping (``task["log_scale"]``, ``dict(task)``).

    :param index: position of the task in its split (``-1`` for a task given by an explicit log-scale)
    :param split: the split the task belongs to (``"custom"`` for an explicit log-scale)
    :param log_scale: ``u``, the exponent of the multiplier
    :param multiplier: ``m = 1.5 ** u``
    """

    index: int
    split: str
    log_scale: float
    multiplier: float

    def __getitem__(self, key: str) -> Any:
        if key not in self.__dataclass_fields__:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self.__dataclass_fields__)

    def __len__(self) -> int:
        return len(self.__dataclass_fields__)

    def to_dict(self) -> dict[str, Any]:
        """:return: a fresh plain ``dict`` of the task's fields."""
        return asdict(self)


def check_split(split: str) -> str:
    """Validate a split name.

    :param split: the name to check
    :return: ``split`` unchanged
    :raises ValueError: if it is not one of :data:`SPLITS`
    """
    if split not in SPLITS:
        raise ValueError(f"Unknown split {split!r}: the allowed splits are {', '.join(map(repr, SPLITS))}.")
    return split


def check_log_scale(log_scale: float) -> float:
    """Validate an explicit log-scale ``u``.

    :param log_scale: the value to check
    :return: ``log_scale`` as a float
    :raises ValueError: if it is not finite or lies outside ``[-1.8, 1.8]``
    """
    try:
        value = float(log_scale)
    except (TypeError, ValueError):
        raise ValueError(f"log_scale must be a number, got {log_scale!r}.") from None
    if not math.isfinite(value) or abs(value) > LOG_SCALE_LIMIT:
        raise ValueError(
            f"log_scale must be finite and within [-{LOG_SCALE_LIMIT}, {LOG_SCALE_LIMIT}] "
            f"(the union of the DORA splits), got {log_scale!r}."
        )
    return value


def make_task(log_scale: float, index: int = -1, split: str = "custom") -> Task:
    """Build a task from its log-scale.

    :param log_scale: ``u`` in ``[-1.8, 1.8]``
    :param index: the task's index in its split, ``-1`` for a custom task
    :param split: the split's name, ``"custom"`` for a task outside the fixed sets
    :return: the task with ``multiplier = 1.5 ** log_scale``
    """
    u = check_log_scale(log_scale)
    return Task(index=int(index), split=split, log_scale=u, multiplier=float(MULTIPLIER_BASE**u))


def _draw_log_scales(split: str) -> np.ndarray:
    # One independent, fixed stream per split: adding a split later never changes the existing ones.
    rng = np.random.default_rng([TASK_SET_SEED, SPLITS.index(split)])
    if split in ("train", "iid"):
        return rng.uniform(-_IID_LIMIT, _IID_LIMIT, N_TASKS)
    if split == "ood":
        magnitude = rng.uniform(_IID_LIMIT, LOG_SCALE_LIMIT, N_TASKS)
        return magnitude * rng.choice([-1.0, 1.0], N_TASKS)
    return rng.uniform(-LOG_SCALE_LIMIT, LOG_SCALE_LIMIT, N_TASKS)


_TASK_SETS: dict[str, tuple[Task, ...]] = {
    split: tuple(make_task(u, index=k, split=split) for k, u in enumerate(_draw_log_scales(split))) for split in SPLITS
}


def split_tasks(split: str) -> tuple[Task, ...]:
    """The fixed tasks of one split, whatever the environment family.

    :param split: one of :data:`SPLITS`
    :return: the split's :data:`N_TASKS` tasks, in index order
    """
    return _TASK_SETS[check_split(split)]


def check_task_index(index: int, split: str) -> int:
    """Validate a task index of a split.

    :param index: the index to check
    :param split: the split it indexes
    :return: ``index`` as an int
    :raises ValueError: if it is not an integer in ``[0, N_TASKS)``
    """
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= int(index) < N_TASKS:
        raise ValueError(
            f"Task index {index!r} is out of range for split {split!r}: use an integer from 0 to {N_TASKS - 1}."
        )
    return int(index)
