"""Checkpoints of a training: written every N gradient steps or M minutes and on Ctrl-C / SIGTERM, found again
on resume, never replaced by a partial one.

A checkpoint is the model's own SB3 zip (``DORA.save``), which carries the training state besides the weights
and optimizers: the numpy and torch random states, the step counters of both stages, the encoder stage's
training buffers while it runs (task means; CORRO's CVAE) and the logger's partial sums and position. So
``DORA.load(checkpoint).learn(remaining, reset_num_timesteps=False)`` goes on exactly where the training stopped.

Two files are kept, ``NAME.zip`` and ``NAME.prev.zip``: a new checkpoint is written under a temporary name,
then the current one becomes the previous one, then the new one takes its place. Whatever the moment of a crash,
one complete checkpoint remains; a damaged one is detected when it is loaded, and the previous one is used.
"""

from __future__ import annotations

import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import FrameType
from typing import Any, TypeVar

import torch as th
from stable_baselines3.common.logger import CSVOutputFormat, KVWriter, Logger, TensorBoardOutputFormat, configure

from sb3_dora.atomic import written_atomically
from sb3_dora.trust import UntrustedFileError

#: Defaults: cheap against the training (docs/performance.md, "Checkpoints").
CHECKPOINT_EVERY_STEPS = 10_000
CHECKPOINT_EVERY_MINUTES = 10.0

Model = TypeVar("Model")
_TRAINING_RESUME_HINT = (
    "run the same command again (or DORA.load('{path}') and learn on with reset_num_timesteps=False) to go on from "
    "there."
)


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped a training after it wrote a checkpoint (a KeyboardInterrupt, so that code that
    stops on Ctrl-C stops on it too).

    :param message: what was interrupted and how to go on
    :param checkpoint: the checkpoint written
    """

    def __init__(self, message: str, checkpoint: Path) -> None:
        super().__init__(message)
        self.checkpoint = checkpoint


def on_cpu(state: Any) -> Any:
    """``state`` with every tensor in it (in dicts, lists and tuples) on the CPU. A checkpoint's training state is
    pickled with the model's data, where SB3's ``load`` has no ``map_location``: a tensor pickled on a GPU could
    not be loaded on a machine without one. CPU tensors are kept as they are, not copied."""
    if isinstance(state, th.Tensor):
        return state.cpu()
    if isinstance(state, dict):
        return {key: on_cpu(value) for key, value in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(on_cpu(value) for value in state)
    return state


def previous_path(path: Path) -> Path:
    """:return: where the checkpoint before ``path`` is kept (``NAME.prev.zip``)."""
    return path.with_name(f"{path.stem}.prev{path.suffix}")


class Checkpointer:
    """Decides when to write a training's checkpoint, writes it, and turns Ctrl-C and SIGTERM into a checkpoint.

    Use it as a context manager around the training (it installs the signal handlers in the main thread) and call
    :meth:`after_step` after every gradient step.

    :param path: the checkpoint file (``.zip``)
    :param every_steps: write every this many gradient steps (None: never by count)
    :param every_minutes: write when this many minutes have passed since the last one (None: never by time)
    :param save: writes the model to a path (``model.save``)
    :param on_write: called with the checkpoint's path after each write (a remote worker sends it home)
    :param resume_hint: how to go on from the checkpoint, for the message of an interruption (``{path}`` is
        replaced by the checkpoint's path); default that of a training
    """

    def __init__(
        self,
        path: str | os.PathLike,
        save: Callable[[Path], None],
        every_steps: int | None = CHECKPOINT_EVERY_STEPS,
        every_minutes: float | None = CHECKPOINT_EVERY_MINUTES,
        on_write: Callable[[Path], None] | None = None,
        resume_hint: str = _TRAINING_RESUME_HINT,
    ) -> None:
        self.path = Path(path)
        if self.path.suffix != ".zip":
            raise ValueError(f"A checkpoint is an SB3 zip: give a path ending in .zip, got {self.path}.")
        for name, value in (("every_steps", every_steps), ("every_minutes", every_minutes)):
            if value is not None and not value > 0:
                raise ValueError(f"checkpoint {name} must be positive or None, got {value!r}.")
        self.save = save
        self.on_write = on_write
        self.resume_hint = resume_hint
        self.every_steps = every_steps
        self.every_minutes = every_minutes
        self.signal_name: str | None = None
        self._steps = 0
        self._last_time = time.monotonic()
        self._previous_handlers: dict[int, Any] = {}

    def _request_stop(self, signum: int, frame: FrameType | None) -> None:
        self.signal_name = signal.Signals(signum).name

    def __enter__(self) -> Checkpointer:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous_handlers[signum] = signal.signal(signum, self._request_stop)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous_handlers.items():
            signal.signal(signum, handler)
        self._previous_handlers.clear()

    def write(self) -> Path:
        """Write a checkpoint now: the new one under a temporary name, then the rotation current -> previous.

        :return: the checkpoint's path
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.stem}.new{self.path.suffix}")
        try:
            self.save(tmp)
            if self.path.is_file():
                os.replace(self.path, previous_path(self.path))
            os.replace(tmp, self.path)
        finally:
            tmp.unlink(missing_ok=True)
        self._steps = 0
        self._last_time = time.monotonic()
        if self.on_write is not None:
            self.on_write(self.path)
        return self.path

    def after_step(self, where: str) -> None:
        """Write a checkpoint if one is due, and stop the training if a signal asked for it.

        :param where: the step just finished, for the message (``"CQL step 1200"``)
        :raises TrainingInterrupted: after writing the checkpoint, when Ctrl-C or SIGTERM was received
        """
        self._steps += 1
        due = (self.every_steps is not None and self._steps >= self.every_steps) or (
            self.every_minutes is not None and time.monotonic() - self._last_time >= 60.0 * self.every_minutes
        )
        if self.signal_name is not None:
            path = self.write()
            raise TrainingInterrupted(
                f"{self.signal_name} after {where}: checkpoint written to {path}; "
                f"{self.resume_hint.replace('{path}', str(path))}",
                path,
            )
        if due:
            self.write()


def load_latest(path: str | os.PathLike, load: Callable[[Path], Model]) -> tuple[Model | None, list[str]]:
    """The most recent checkpoint that loads: ``NAME.zip``, else ``NAME.prev.zip``, else none.

    :param path: the checkpoint file
    :param load: loads a model from a path (``DORA.load``)
    :return: the model (None when there is no usable checkpoint) and what was found, one line per file tried
    """
    notes = []
    for candidate in (Path(path), previous_path(Path(path))):
        if not candidate.is_file():
            continue
        try:
            model = load(candidate)
        except UntrustedFileError as error:  # not damaged: a file that names code; never replaced by a new one
            raise UntrustedFileError(
                f"{error} The checkpoint is left as it is: delete {candidate} to start from the beginning."
            ) from None
        except Exception as error:  # a truncated or corrupt zip fails in zipfile, torch or pickle: any of them
            notes.append(f"checkpoint {candidate} is damaged and was skipped ({type(error).__name__}: {error})")
            continue
        notes.append(f"resuming from checkpoint {candidate}")
        return model, notes
    if notes:
        notes.append("no usable checkpoint: training starts from the beginning")
    return None, notes


def report(notes: list[str]) -> None:
    """Print what :func:`load_latest` found, on stderr."""
    for note in notes:
        print(note, file=sys.stderr)


class ResumedCSVOutputFormat(CSVOutputFormat):
    """SB3's CSV log, continued: an existing ``progress.csv`` keeps its header and rows, new rows are appended.

    :param filename: the CSV file
    """

    def __init__(self, filename: str | os.PathLike) -> None:
        path = Path(filename)
        if not path.is_file() or path.stat().st_size == 0:
            super().__init__(str(path))
            return
        self.file = open(path, "r+")  # noqa: SIM115  (SB3's writer keeps the file open until close())
        header = self.file.readline().rstrip("\n")
        self.keys = header.split(",") if header else []
        self.separator = ","
        self.quotechar = '"'
        self.file.seek(0, os.SEEK_END)


#: The stages whose logs TensorBoard keeps apart, each in its own subfolder of the log folder, on its own step axis.
LOG_STAGES = ("encoder", "train")


def log_stage(key: str) -> str:
    """The stage a logged key belongs to: DORA's encoder stage dumps its keys (``encoder/...``) at encoder steps, 1
    to ``encoder_steps``; everything else (``train/...``, COMBO's ``dynamics/...``, Prompt-DT's) is dumped at the
    gradient steps of the stage after it, which count from 1 again.

    :param key: an SB3 logger key
    :return: ``"encoder"`` or ``"train"``
    """
    return "encoder" if key.startswith("encoder/") else "train"


def relogged_steps(model: Any) -> dict[str, int]:
    """The first step of each stage whose logs a model will write again when it trains on: the steps after the
    last dump it had made when it was saved (a fresh model: 1, every step).

    :param model: a DORA or Prompt-DT (an :class:`~sb3_dora.offline.OfflineAlgorithm`), fresh or loaded from a
        checkpoint
    :return: stage (:data:`LOG_STAGES`) -> step
    """
    steps = {"encoder": getattr(model, "encoder_steps_done", 0) + 1, "train": model.num_timesteps + 1}
    if model._log_count:
        # Sums not dumped yet: the saved step itself was not logged, and will be when its stage dumps next (the
        # CQL stage's last dump comes after its last checkpoint, at the same step).
        steps["encoder" if not getattr(model, "encoder_trained", True) else "train"] -= 1
    return steps


_EVENT_FILE = re.compile(r"events\.out\.tfevents\.(\d+)\.")


class PurgingTensorBoardOutputFormat(TensorBoardOutputFormat):
    """SB3's TensorBoard output in ``folder`` whose writer first hides, in TensorBoard, the events of earlier
    writers of the folder at ``purge_step`` and above (``SummaryWriter(purge_step=...)``): the steps a resumed
    training logs again appear once.

    TensorBoard reads a folder's event files in the order of their names, which begin with the second they were
    opened in, and applies a purge to the files read before it: this writer's file is opened in a later second
    than any file already there (it waits for the next second if need be: in practice only when a training is
    resumed within the second it stopped in), so that it is read after them.

    :param folder: the folder of the event files
    :param purge_step: the first step to hide, or None to hide nothing
    """

    def __init__(self, folder: str | os.PathLike, purge_step: int | None = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        folder = Path(folder)
        if purge_step is not None and folder.is_dir():
            newest = max((int(m.group(1)) for p in folder.iterdir() if (m := _EVENT_FILE.match(p.name))), default=-1)
            now = time.time()
            if 0 <= newest - int(now) <= 1:  # a file from further ahead comes from another clock: no wait helps
                time.sleep(newest + 1 - now)
        # As SB3's __init__, with the purge step (SB3 opens its SummaryWriter without one).
        self.writer = SummaryWriter(log_dir=str(folder), purge_step=purge_step)
        self._is_closed = False


class StagedTensorBoardOutputFormat(KVWriter):
    """TensorBoard events of a training, one subfolder per stage (:func:`log_stage`): ``FOLDER/encoder/`` and
    ``FOLDER/train/``, which TensorBoard shows as two runs.

    DORA's stages share one SB3 step axis that starts again at 1 in the CQL stage, so one TensorBoard file's purge
    at a CQL step would also hide the encoder's events above that step. Apart, each stage is purged on its own
    axis: a stage's writer opens at its first dump, hiding the events of earlier writers of that stage from its
    ``purge_steps`` entry on; a stage that logs nothing more (the encoder's, once trained) is left as it is.

    :param folder: the training's log folder
    :param purge_steps: stage -> the first step it will log again (:func:`relogged_steps`); a stage without an
        entry hides nothing
    """

    def __init__(self, folder: str | os.PathLike, purge_steps: Mapping[str, int] | None = None) -> None:
        self.folder = Path(folder)
        self.purge_steps = dict(purge_steps or {})
        self.writers: dict[str, PurgingTensorBoardOutputFormat] = {}

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        stages: dict[str, list[str]] = {}
        for key in key_values:
            stages.setdefault(log_stage(key), []).append(key)
        for stage, keys in stages.items():
            if stage not in self.writers:
                self.writers[stage] = PurgingTensorBoardOutputFormat(self.folder / stage, self.purge_steps.get(stage))
            self.writers[stage].write(
                {k: key_values[k] for k in keys}, {k: key_excluded.get(k, ()) for k in keys}, step
            )

    def close(self) -> None:
        for writer in self.writers.values():
            writer.close()


def resumed_logger(
    folder: str | os.PathLike, rows: int, formats: list[str], purge_steps: Mapping[str, int] | None = None
) -> Logger:
    """An SB3 logger that goes on with a training's logs from a checkpoint: ``progress.csv`` is cut back to the
    ``rows`` rows the checkpoint had written (later ones belong to the steps that will run again), then appended;
    TensorBoard's events go to one subfolder per stage (:class:`StagedTensorBoardOutputFormat`), where the
    events of the steps that will run again are purged. With ``rows`` 0 and the purge steps of a fresh model it is
    a fresh training's logger (earlier logs in the folder are replaced).

    :param folder: the log folder
    :param rows: rows of ``progress.csv`` to keep (the model's count of dumps)
    :param formats: SB3 output formats (``"csv"``, ``"tensorboard"``, ...)
    :param purge_steps: the first step of each stage that the training will log again (the model's
        :func:`relogged_steps`); None hides no TensorBoard event
    :return: the logger
    """
    folder = Path(folder)
    csv = folder / "progress.csv"
    if csv.is_file():
        lines = csv.read_text().splitlines(keepends=True)
        with written_atomically(csv) as tmp:
            tmp.write_text("".join(lines[: 1 + rows]) if rows > 0 else "")
    logger = configure(str(folder), [f for f in formats if f not in ("csv", "tensorboard")])
    if "csv" in formats:
        logger.output_formats.append(ResumedCSVOutputFormat(csv))
    if "tensorboard" in formats:
        logger.output_formats.append(StagedTensorBoardOutputFormat(folder, purge_steps))
    return logger
