"""Offline data: one dataset per training task, validated on load, served as H-windows; SAC collection."""

from sb3_dora.data.dataset import MultiTaskDataset, load_task_datasets
from sb3_dora.data.storage import STORAGE_FORMATS, DatasetError, TaskDataset, load_task_dataset

__all__ = [
    "STORAGE_FORMATS",
    "DatasetError",
    "MultiTaskDataset",
    "TaskDataset",
    "collect",
    "load_task_dataset",
    "load_task_datasets",
]


def __getattr__(name: str):
    # collect pulls in torch and SB3; loading data for inspection does not need them.
    if name == "collect":
        from sb3_dora.data.collect import collect

        return collect
    raise AttributeError(name)
