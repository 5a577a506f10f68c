"""Offline data: one dataset per training task, validated on load, served as H-windows.

Collection with SAC lives in :mod:`sb3_dora.data.collect` (``from sb3_dora.data.collect import collect``).
"""

from sb3_dora.data.dataset import MultiTaskDataset, load_task_datasets
from sb3_dora.data.storage import STORAGE_FORMATS, DatasetError, TaskDataset, load_task_dataset

__all__ = [
    "STORAGE_FORMATS",
    "DatasetError",
    "MultiTaskDataset",
    "TaskDataset",
    "load_task_dataset",
    "load_task_datasets",
]
