"""Weights & Biases tracking of the pipeline's trainings (``sb3-dora run|train|experiment --track``).

Each training (a method and a seed of a run folder) is one W&B run, named ``ENV__METHOD__SEED``, in the group of
its run folder, with the method's resolved settings as its config. Its metrics come from the training's own SB3
logger, through :class:`WandbOutputFormat`, so they are those of ``progress.csv`` at the same steps. A training
resumed from a checkpoint goes on in the same W&B run: the run's id is kept in the log folder
(``logs/METHOD/seed_S/wandb.json``) with the last step of each stage that was sent, and the steps a resumed
training logs again are not sent twice.

W&B's own settings apply as usual: ``WANDB_MODE=offline`` (or ``disabled``), ``WANDB_DIR``, ``WANDB_API_KEY``,
``WANDB_PROJECT`` and ``WANDB_ENTITY`` (the defaults of :class:`Tracking`), ... . They are read where the training
runs: the job processes of ``--n-jobs`` and a local Ray inherit this process's environment; the workers of a Ray
cluster need them in theirs.
"""

from __future__ import annotations

import importlib.util
import json
import numbers
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stable_baselines3.common.logger import KVWriter, Logger

from sb3_dora.atomic import written_atomically
from sb3_dora.checkpoint import log_stage

#: The W&B project of the trainings unless ``--wandb-project-name`` or ``WANDB_PROJECT`` names another.
DEFAULT_PROJECT = "sb3-dora"
#: The file of a training's log folder that keeps its W&B run's id and the steps sent.
STATE_FILE = "wandb.json"


def require_wandb() -> Any:
    """:return: the ``wandb`` module. :raises ValueError: naming the extra that installs it, when it is missing."""
    if importlib.util.find_spec("wandb") is None:
        raise ValueError(
            'Tracking (--track) needs Weights & Biases, which is not installed: pip install "sb3-dora[track]" (or '
            "pip install wandb), or leave --track out."
        )
    import wandb

    return wandb


@dataclass(frozen=True)
class Tracking:
    """Where the W&B runs of a run folder's trainings go. Made where the command runs, so that the defaults are
    that machine's environment, and sent with the jobs.

    :param project: the W&B project, default ``WANDB_PROJECT``, else ``"sb3-dora"``
    :param entity: the W&B entity (user or team), default ``WANDB_ENTITY``, else W&B's default entity
    :param group: the runs' group: the run folder's name (``sb3-dora run`` sets it), or None for none
    """

    project: str = field(default_factory=lambda: os.environ.get("WANDB_PROJECT") or DEFAULT_PROJECT)
    entity: str | None = field(default_factory=lambda: os.environ.get("WANDB_ENTITY") or None)
    group: str | None = None


class WandbOutputFormat(KVWriter):
    """An SB3 logger output that sends each dump to a W&B run.

    W&B's step must grow within a run, and a call with a smaller ``step`` is dropped; but DORA's stages share one
    SB3 step axis that starts again at 1 in the CQL stage, so ``run.log(values, step=step)`` would drop every CQL
    dump below the last encoder step. Each stage (:func:`~sb3_dora.checkpoint.log_stage`) has its own step metric
    instead, ``encoder/step`` and ``train/step`` (W&B's ``define_metric``), sent with its values, and W&B's own
    ``_step`` counts the dumps. Numbers are sent; other values (text, histograms, images) are left to TensorBoard.

    :param run: the W&B run
    :param state: the state file (:data:`STATE_FILE`), rewritten after each dump: the run's id and, per stage, the
        last step sent
    :param sent: per stage, the last step already sent; a dump at that step or before is not sent again
    """

    def __init__(self, run: Any, state: Path, sent: dict[str, int] | None = None) -> None:
        self.run = run
        self.state = Path(state)
        self.sent = dict(sent or {})
        self._defined: set[str] = set()

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        stages: dict[str, dict[str, float]] = {}
        for key, value in key_values.items():
            if "wandb" in (key_excluded.get(key) or ()) or not isinstance(value, numbers.Number):
                continue
            stages.setdefault(log_stage(key), {})[key] = value
        sent = False
        for stage, values in stages.items():
            if step <= self.sent.get(stage, -1):  # sent before: the steps after a checkpoint run again on resume
                continue
            self._define(stage, values)
            self.run.log({**values, f"{stage}/step": step})
            self.sent[stage], sent = step, True
        if sent:
            self.save_state()

    def save_state(self) -> None:
        """Write the run's id and the last step sent of each stage to the state file (atomically)."""
        with written_atomically(self.state) as tmp:
            tmp.write_text(json.dumps({"id": self.run.id, "sent": self.sent}))

    def _define(self, stage: str, values: dict[str, float]) -> None:
        """Plot each key against its stage's step metric (a key's prefix, ``train/*``, at its first dump)."""
        metric = f"{stage}/step"
        if metric not in self._defined:
            self.run.define_metric(metric)
            self._defined.add(metric)
        for key in values:
            prefix = key.rpartition("/")[0]
            pattern = f"{prefix}/*" if prefix else key
            if pattern not in self._defined:
                self.run.define_metric(pattern, step_metric=metric)
                self._defined.add(pattern)

    def close(self) -> None:
        """Nothing to close: the run is finished by :func:`tracked_training`, which knows whether it failed."""


def read_state(folder: str | os.PathLike) -> dict[str, Any] | None:
    """:return: a log folder's W&B state (``id``, ``sent``), or None when it has none or it cannot be read."""
    path = Path(folder) / STATE_FILE
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(state, dict) or not isinstance(state.get("id"), str) or not isinstance(state.get("sent"), dict):
        return None
    return state


@contextmanager
def tracked_training(
    logger: Logger, folder: str | os.PathLike, tracking: Tracking, name: str, config: dict[str, Any], resume: bool
) -> Iterator[Any]:
    """One training's W&B run, fed by its SB3 logger while the block runs (the training), finished after it:
    failed when the block raises (an interruption included; a resumed training goes on in the same run).

    :param logger: the training's logger (the model's, set before)
    :param folder: its log folder, where the run's id and the steps sent are kept (:data:`STATE_FILE`)
    :param tracking: project, entity and group
    :param name: the run's name (``ENV__METHOD__SEED``)
    :param config: the run's config (the method's settings)
    :param resume: the training goes on from a checkpoint: its W&B run too, if the folder names one (else, and
        for a fresh training, a new run)
    :return: the W&B run
    :raises ValueError: when wandb is not installed
    """
    wandb = require_wandb()
    state = read_state(folder) if resume else None
    run = wandb.init(
        project=tracking.project,
        entity=tracking.entity,
        group=tracking.group,
        name=name,
        config=config,
        id=state["id"] if state is not None else None,  # None: a new run, W&B's id (or WANDB_RUN_ID)
        resume="allow",
        reinit="create_new",  # one run per training, whatever else the process has open
    )
    output = WandbOutputFormat(run, Path(folder) / STATE_FILE, state["sent"] if state is not None else None)
    output.save_state()  # before any dump: a training interrupted before its first one still goes on in this run
    logger.output_formats.append(output)
    try:
        yield run
    except BaseException:
        run.finish(exit_code=1)
        raise
    else:
        run.finish()
    finally:
        logger.output_formats.remove(output)


__all__ = ["DEFAULT_PROJECT", "Tracking", "WandbOutputFormat", "read_state", "require_wandb", "tracked_training"]
