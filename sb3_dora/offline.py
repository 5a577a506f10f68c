"""What DORA and Prompt-DT share as offline SB3 algorithms: the learn set-up without an env, the logged sums,
the NaN check, checkpoints and the random states a save carries.

Training state is part of every save (``save`` is a checkpoint): the numpy and torch random states, the logged
partial sums and the number of dumps, so that a loaded model trains on as the saved one would have.
"""

from __future__ import annotations

import io
import math
import os
import time
import warnings
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import configure_logger
from tqdm.auto import tqdm

from sb3_dora.checkpoint import Checkpointer
from sb3_dora.kernels.allocator import retain_freed_memory
from sb3_dora.trust import sb3_custom_objects

SelfOffline = TypeVar("SelfOffline", bound="OfflineAlgorithm")


def upload(array: Any, device: th.device, dtype: th.dtype | None = None) -> th.Tensor:
    """A training step's host data (a numpy array) as a tensor on ``device``, without waiting for the device.

    A plain copy from pageable host memory to a GPU synchronises the stream, so every step would wait for the
    previous step's kernels before queueing its own. On a GPU the copy goes through pinned memory and does not
    block; PyTorch keeps the pinned buffer until the copy is done. On a CPU the tensor shares the array's memory,
    as ``torch.as_tensor`` does.

    :param array: the host data
    :param device: where it goes
    :param dtype: its dtype there (default: the array's)
    """
    tensor = th.as_tensor(array, dtype=dtype)
    if device.type != "cuda":
        return tensor.to(device)
    return tensor.pin_memory().to(device, non_blocking=True)


#: Training precisions (``precision=...`` of DORA and Prompt-DT).
PRECISIONS = ("float32", "bfloat16")


def check_observations(obs: np.ndarray, episode_start: np.ndarray | None) -> np.ndarray | None:
    """Refuse what ``predict`` must not take into an episode's history: a non-finite observation (it would stay in
    the window and make every later action of the episode NaN) and an ``episode_start`` of another batch size.

    :param obs: the batch of observations, ``(n_envs, obs_dim)``
    :param episode_start: one flag per env, or None
    :return: ``episode_start`` as a ``(n_envs,)`` bool array, or None
    :raises ValueError: naming the envs and entries that are not finite, or the sizes that differ; nothing of the
        call has entered the state, so a caller that catches it can go on with the state it passed
    """
    finite = np.isfinite(obs)
    if not finite.all():
        envs, entries = np.nonzero(~finite)
        where = ", ".join(f"env {e} entry {k} = {obs[e, k]}" for e, k in zip(envs[:8], entries[:8], strict=True))
        more = f" and {len(envs) - 8} more" if len(envs) > 8 else ""
        raise ValueError(
            f"The observation is not finite ({where}{more}): predict refuses it before it enters the history, so "
            "the state you passed is still clean: go on with it and a finite observation (SB3's VecCheckNan "
            "finds the env step that made this one)."
        )
    if episode_start is None:
        return None
    starts = np.asarray(episode_start, dtype=bool).reshape(-1)
    if starts.size != len(obs):
        raise ValueError(
            f"episode_start has {starts.size} flag(s) for {len(obs)} observation(s): pass one per env, e.g. "
            f"episode_start=np.ones({len(obs)}, dtype=bool) at the start."
        )
    return starts


def native_bfloat16(device: th.device) -> bool:
    """Whether ``device`` multiplies bfloat16 matrices in hardware: a CPU with AMX or AVX-512 BF16, a CUDA GPU
    of compute capability 8.0 or more. Elsewhere bfloat16 is emulated through float32, usually slower than
    float32 itself. True where torch cannot tell (another device type, or a torch without the CPU probes).

    :param device: the training device
    """
    if device.type == "cpu":
        probes = [getattr(th.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
        return any(probe is None or probe() for probe in probes)
    if device.type == "cuda":
        try:
            return th.cuda.is_bf16_supported(including_emulation=False)
        except TypeError:  # a torch before the argument, whose answer counts no emulation
            return th.cuda.is_bf16_supported()
    return True


def check_precision(precision: str, device: th.device) -> None:
    """Refuse an unknown training precision before any work, and warn where bfloat16 would be emulated.

    :param precision: ``"float32"`` or ``"bfloat16"``
    :param device: the training device
    :raises ValueError: for another precision, or bfloat16 on a device type that ``torch.autocast`` does not
        support
    """
    if precision not in PRECISIONS:
        raise ValueError(f"Unknown precision {precision!r}: use one of {', '.join(PRECISIONS)}.")
    if precision == "bfloat16" and not th.amp.is_autocast_available(device.type):
        raise ValueError(
            f"precision='bfloat16' needs torch.autocast, which has no {device.type!r} devices: use "
            "precision='float32' there, or train on a CPU or a GPU."
        )
    if precision == "bfloat16" and not native_bfloat16(device):
        warnings.warn(
            f"precision='bfloat16' on {device}, which has no bfloat16 matmul in hardware (a CPU needs AMX or "
            "AVX-512 BF16, a GPU compute capability 8.0): it is emulated and usually slower than float32; use "
            "precision='float32'.",
            UserWarning,
            stacklevel=3,
        )


class GradientStepProgressBar(BaseCallback):
    """A progress bar over gradient steps: SB3's counts env steps through the training env, which offline
    training lacks.

    :param desc: the bar's label, default the name of the model's stage when the bar opens (``CQL``)
    """

    def __init__(self, desc: str | None = None) -> None:
        super().__init__()
        self.desc = desc
        self.bar: tqdm | None = None

    def _on_step(self) -> bool:
        if self.bar is None:  # opened at the first CQL step, after the encoder stage's own bar
            self.bar = tqdm(
                total=self.locals["total_timesteps"] - self.model.num_timesteps + 1,
                desc=self.desc or self.model._stage()[0],
                unit="step",
            )
        self.bar.update(1)
        return True

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()


class OfflineAlgorithm(BaseAlgorithm):
    """An SB3 algorithm trained from offline data: subclasses set ``precision``, ``checkpoint_every_steps``,
    ``checkpoint_every_minutes`` and a numpy ``_rng``, have ``set_dataset(dataset)``, call
    :meth:`_init_training_state` in ``__init__``, and name their stages in :meth:`_stage`."""

    def _init_training_state(self) -> None:
        # Training state that a save carries (see save): the logged sums since the last dump, the dumps made,
        # and, in a loaded model only, the random states to restore.
        self._log_sums: dict[str, th.Tensor] = {}
        self._log_count = 0
        self._n_dumps = 0
        self._random_state: dict[str, Any] | None = None

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            callback = CallbackList([callback, GradientStepProgressBar()])
        callback.init_callback(self)
        return callback

    def _setup_offline_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback,
        reset_num_timesteps: bool,
        tb_log_name: str,
        progress_bar: bool,
    ) -> tuple[int, BaseCallback]:
        # BaseAlgorithm._setup_learn resets the env to start collecting; offline, nothing is collected.
        self._retain_freed_memory()
        self.start_time = time.time_ns()
        if reset_num_timesteps:
            self.num_timesteps = 0
        else:
            total_timesteps += self.num_timesteps
        self._total_timesteps = total_timesteps
        self._num_timesteps_at_start = self.num_timesteps
        if not self._custom_logger:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        return total_timesteps, self._init_callback(callback, progress_bar)

    def _retain_freed_memory(self) -> None:
        """On a CPU, keep the memory each step frees for the next one (:mod:`sb3_dora.kernels.allocator`; once per
        process)."""
        if self.device.type == "cpu":
            retain_freed_memory()

    def _autocast(self) -> AbstractContextManager:
        """Mixed precision of the forward passes: bfloat16 matmuls with ``precision="bfloat16"``, else float32 (an
        autocast region opened by the caller is switched off; a device type without autocast has nothing to
        switch off)."""
        if self.precision != "bfloat16" and not th.amp.is_autocast_available(self.device.type):
            return nullcontext()
        return th.autocast(self.device.type, dtype=th.bfloat16, enabled=self.precision == "bfloat16")

    def _checkpointer(
        self, path: str | os.PathLike | None, on_write: Callable[[Path], None] | None = None
    ) -> Checkpointer | None:
        if path is None:
            return None
        return Checkpointer(
            path, self._checked_save, self.checkpoint_every_steps, self.checkpoint_every_minutes, on_write
        )

    def _accumulate(self, logs: dict[str, th.Tensor]) -> None:
        """Add one step's logs to the sums of the next dump (kept in the model, so a checkpoint carries them).

        No value is read back here: a per-step check would wait for the device at every step. A non-finite
        loss makes its sum non-finite, and the sums are checked before anything is written from them (each
        dump, each checkpoint, the end of each stage).
        """
        for key, value in logs.items():
            self._log_sums[key] = self._log_sums.get(key, 0.0) + value
        self._log_count += 1

    def _check_finite(self, stage: str, step: int) -> None:
        """:raises FloatingPointError: naming the steps and values, when a loss since the last dump was NaN or
        infinite."""
        if not self._log_sums:
            return
        values = th.stack([th.as_tensor(v).reshape(()) for v in self._log_sums.values()])
        if bool(th.isfinite(values).all()):
            return
        bad = {k: float(v) for k, v in self._log_sums.items() if not math.isfinite(float(v))}
        first = step - self._log_count + 1
        steps = f"step {step}" if first == step else f"steps {first}-{step}"
        raise FloatingPointError(
            f"{stage} {steps}: the loss became non-finite ({', '.join(bad)}); lower the learning rate or check "
            "the data."
        )

    def _dump(self, prefix: str, step: int | None = None) -> None:
        self._check_finite(*self._stage())
        for key, total in self._log_sums.items():
            self.logger.record(f"{prefix}/{key}", float(total) / self._log_count)
        self.logger.record(f"{prefix}/n_updates", self._n_updates if prefix == "train" else step)
        self.logger.dump(step=self.num_timesteps if step is None else step)
        self._log_sums, self._log_count = {}, 0
        self._n_dumps += 1

    def _checked_save(self, path: Path) -> None:
        """A checkpoint: never one of a model whose losses went non-finite since the last dump."""
        self._check_finite(*self._stage())
        self.save(path)

    def _stage(self) -> tuple[str, int]:
        """:return: the name of the stage that is training and its step count (for messages)."""
        return type(self).__name__, self.num_timesteps

    def save(
        self,
        path: str | os.PathLike | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """Save the model as an SB3 zip, with the random states and logged sums that let a loaded copy train on
        exactly as this one would: every save is a checkpoint.

        :param path: the file (or buffer) to write
        :param exclude: attributes not to save
        :param include: attributes to save although excluded by default
        """
        pending = self._random_state  # a loaded model that has not trained yet saves the states it was loaded with
        if pending is None:
            # As JSON (numbers and lists), so that the zip's data holds them without pickling.
            self._random_state = {
                "numpy": self._rng.bit_generator.state,
                "torch": th.get_rng_state().tolist(),
                "cuda": [s.tolist() for s in th.cuda.get_rng_state_all()] if th.cuda.is_available() else None,
            }
        try:
            super().save(path, exclude, include)
        finally:  # the live model keeps its own state; only a loaded copy restores it
            self._random_state = pending

    def _restore_random_state(self) -> None:
        """Put back the random states a loaded model was saved with (once, when it starts training again)."""
        state, self._random_state = self._random_state, None
        if state is None:
            return
        self._rng.bit_generator.state = state["numpy"]
        th.set_rng_state(th.as_tensor(state["torch"], dtype=th.uint8))  # a list, or a tensor in older saves
        if state["cuda"] is not None and th.cuda.is_available():
            th.cuda.set_rng_state_all([th.as_tensor(s, dtype=th.uint8) for s in state["cuda"]])

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfOffline],
        path: str | os.PathLike | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        trusted: bool = False,
        **kwargs: Any,
    ) -> SelfOffline:
        """Load a saved model or checkpoint (no dataset needed to predict).

        SB3's zip pickles some fields (the policy class, the spaces, the random states, a checkpoint's training
        state), and unpickling can run code the file names. By default they are read by
        :class:`sb3_dora.trust.RestrictedUnpickler`, which builds only the types these files hold and refuses any
        other with :class:`~sb3_dora.trust.UntrustedFileError`; the models and checkpoints of this project, those
        of earlier versions included, load so. ``trusted=True`` unpickles as SB3 does: only for a file you trust
        whose fields hold other objects (a class defined inside a function, say). A zip that another algorithm
        saved is refused before anything is read.

        :param path: the SB3 zip
        :param env: optional env (its spaces must match)
        :param device: where to load it
        :param custom_objects: SB3's replacements of saved objects
        :param print_system_info: print the system the model was saved on
        :param force_reset: SB3's env reset flag
        :param trusted: unpickle the zip's fields as SB3 does, whatever they name (default: only the types
            this project's files hold)
        :param kwargs: attributes to replace; ``dataset=`` attaches the offline data (``set_dataset``; as rl-zoo3's
            ``--trained-agent`` passes its config)
        :return: the model
        """
        dataset = kwargs.pop("dataset", None)
        if isinstance(path, (str, os.PathLike)):
            _check_saved_algorithm(cls, Path(path))
        if not trusted:
            custom_objects = sb3_custom_objects(path, custom_objects)
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        if dataset is not None:
            model.set_dataset(dataset)
        return model


#: Where a saved policy's class comes from -> the loader of its models (for the message of a wrong ``load``).
_LOADERS = {
    "sb3_dora.dora.policies": "sb3_dora.DORA.load",
    "sb3_dora.promptdt.policies": "sb3_dora.PromptDT.load",
}


def saved_policy_class(path: Path) -> tuple[str, str] | None:
    """:return: the module and name of the policy class an SB3 zip was saved with, read from its JSON ``data``
    (nothing is unpickled), or None when the file does not say (SB3's load then reports what is wrong)."""
    import json
    import re
    import zipfile

    path = path if path.suffix == ".zip" or path.is_file() else path.with_suffix(".zip")
    try:
        with zipfile.ZipFile(path) as archive:
            entry = json.loads(archive.read("data")).get("policy_class") or {}
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None
    match = re.match(r"<function (\w+)\.__init__", str(entry.get("__init__", "")))
    module = entry.get("__module__")
    return (module, match.group(1) if match else "?") if isinstance(module, str) else None


def _check_saved_algorithm(cls: type, path: Path) -> None:
    """Refuse, before anything is unpickled, a zip that another algorithm saved (an SB3 SAC, a PromptDT for
    ``DORA.load``), naming the loader that reads it.

    :raises ValueError: for a model of another algorithm
    """
    saved = saved_policy_class(path)
    if saved is None:
        return
    module, name = saved
    mine = {policy.__module__ for policy in getattr(cls, "policy_aliases", {}).values()}
    if module in mine:
        return
    loader = _LOADERS.get(module)
    if loader is None and module.split(".")[0] in ("stable_baselines3", "sb3_contrib"):
        algorithm = module.split(".")[-2].upper() if module.count(".") >= 2 else "the algorithm's"
        loader = f"{module.split('.')[0]}.{algorithm}.load"
    if loader is not None:
        raise ValueError(
            f"{path} holds a model of another algorithm (its policy is {module}.{name}), not a {cls.__name__}: "
            f"load it with {loader}."
        )
