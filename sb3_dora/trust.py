"""Reading this project's files without running code they name.

SB3's zip format pickles some fields of a model (the policy class, the spaces, the random states, a checkpoint's
training state), SB3 pickles a replay buffer whole, and a collection checkpoint pickles its env with the
simulator's state. Unpickling calls whatever functions a file names, so a crafted file runs code when loaded.

Here every such pickle is read by :class:`RestrictedUnpickler`, which builds only the types these files hold:
numpy arrays, dtypes and generators, torch tensors (their storage read with ``torch.load(weights_only=True)``),
Gymnasium spaces, envs and wrappers, SB3's policies, buffers, schedules and vectorised envs, MuJoCo's model and
data, this project's policies and env recorders, and the context encoders defined in the running process
(:func:`sb3_dora.encoders.base.registered_encoder`). A file that names anything else is refused with
:class:`UntrustedFileError` before that thing is called. Only installed packages of that list are imported while
reading; a class of any other module must already have been imported by the caller's own code.

``trusted=True`` (``DORA.load``, ``PromptDT.load``, :func:`load_sb3`) reads with SB3's own unpickling instead:
for a file you trust that holds other objects (a schedule written as a lambda, a class defined inside a
function).
"""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any, TypeVar

import torch as th

Model = TypeVar("Model")

#: Functions and classes a file may name, whatever they are (module, name).
SAFE_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    [
        (numpy, name)
        for numpy in ("numpy", "numpy.core.multiarray", "numpy._core.multiarray")
        for name in ("dtype", "ndarray", "scalar", "_reconstruct")
    ]
    + [(numeric, "_frombuffer") for numeric in ("numpy.core.numeric", "numpy._core.numeric")]
    + [("numpy.random._pickle", name) for name in ("__bit_generator_ctor", "__generator_ctor", "__randomstate_ctor")]
    + [("numpy.random.bit_generator", name) for name in ("SeedSequence", "__pyx_unpickle_SeedSequence")]
    + [(f"numpy.random._{name.lower()}", name) for name in ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")]
    + [("numpy.random._generator", "Generator"), ("numpy.random.mtrand", "RandomState")]
    + [("collections", "OrderedDict"), ("collections", "deque"), ("copyreg", "_reconstructor")]
    + [("builtins", name) for name in ("object", "set", "frozenset", "slice", "range", "complex", "bytearray")]
    + [("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_parameter"), ("torch", "device")]
    + [("torch", "Size"), ("mujoco._structs", "MjModel"), ("mujoco._structs", "MjData")]
    + [("sb3_dora.data.sac_checkpoint", "_rebuild")]  # a class's __new__ and its attributes: the class is checked
)

#: Packages whose modules may be imported while reading (all of them installed with this project).
_IMPORTABLE = ("gymnasium", "stable_baselines3", "sb3_dora", "nonstationary_envs", "torch", "numpy", "mujoco")


#: Wrappers, vectorised envs and renderers a file may hold, whatever else their package has (a video recorder
#: writes files, a subprocess env starts processes).
_ENV_WRAPPERS = frozenset(
    [("gymnasium.wrappers.common", name) for name in ("TimeLimit", "OrderEnforcing", "PassiveEnvChecker")]
    + [("rl_zoo3.gym_patches", "PatchedTimeLimit")]  # what TimeLimit is once rl_zoo3 is imported
    + [("stable_baselines3.common.monitor", "Monitor")]
    + [("stable_baselines3.common.vec_env.dummy_vec_env", "DummyVecEnv")]
    # created unopened (it holds the model and data only); named here so that reading needs no renderer import
    + [("gymnasium.envs.mujoco.mujoco_rendering", "MujocoRenderer")]
)


def _allowed_class(cls: type) -> bool:
    """:return: whether a file may hold ``cls`` (a class of one of the importable packages)."""
    import gymnasium as gym
    from stable_baselines3.common.buffers import BaseBuffer
    from stable_baselines3.common.policies import BasePolicy
    from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule
    from stable_baselines3.common.vec_env import VecEnv

    from sb3_dora.encoders.base import ContextEncoder

    module = cls.__module__
    if module.startswith("nonstationary_envs."):
        return True  # nonstationary_envs: its envs, wrappers, tasks and dynamics (values, no files, no processes)
    if issubclass(cls, gym.Wrapper):  # this project's own wrappers (the task switches, the recorders)
        return module.startswith("sb3_dora.")
    if issubclass(cls, gym.Env):  # an env itself
        return module.startswith("gymnasium.envs.")
    if issubclass(cls, VecEnv):
        return False
    return issubclass(
        cls,
        (
            gym.spaces.Space,
            gym.envs.registration.EnvSpec,
            gym.envs.registration.WrapperSpec,
            BasePolicy,
            BaseBuffer,
            ContextEncoder,
            TrainFreq,
            TrainFrequencyUnit,
            ConstantSchedule,
            FloatSchedule,
            LinearSchedule,
        ),
    )


class UntrustedFileError(ValueError):
    """A file names a function or class that this project's files never hold: reading it would call that."""


def _storage_from_bytes(data: bytes) -> Any:
    # torch.storage._load_from_bytes calls torch.load with weights_only=False: a tensor's bytes could be a pickle
    # of anything. Read them as what they must be.
    return th.load(io.BytesIO(data), weights_only=True)


class RestrictedUnpickler(pickle.Unpickler):
    """A pickle reader that builds only the types this project's files hold (see the module's docstring).

    :param file: the pickle
    :param what: the file or field read, for the message of a refusal
    """

    def __init__(self, file: io.BufferedIOBase, what: str) -> None:
        super().__init__(file)
        self.what = what

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("torch.storage", "_load_from_bytes"):
            return _storage_from_bytes
        if (module, name) in SAFE_GLOBALS or (module, name) in _ENV_WRAPPERS:
            return super().find_class(module, name)
        found = None
        if module.split(".")[0] in _IMPORTABLE:
            try:
                found = super().find_class(module, name)
            except (ImportError, AttributeError):
                found = None
        if isinstance(found, th.dtype) or (isinstance(found, type) and _allowed_class(found)):
            return found
        from sb3_dora.encoders.base import registered_encoder

        encoder = registered_encoder(module, name)
        if encoder is not None:
            return encoder
        raise UntrustedFileError(
            f"{self.what} names {module}.{name}, which is not among the types this project's files hold: reading it "
            "would call that. If the file is yours and holds a class of your own, import that class first (a "
            "ContextEncoder subclass is then known); if you trust the file, load it with trusted=True."
        )


def restricted_loads(data: bytes, what: str) -> Any:
    """:return: the object pickled in ``data``, built by :class:`RestrictedUnpickler`.

    :param what: the file or field read, for messages
    :raises UntrustedFileError: if the pickle names anything outside the allowed types
    """
    return RestrictedUnpickler(io.BytesIO(data), what).load()


def _read_zip(path: str | os.PathLike | io.BufferedIOBase | bytes) -> bytes:
    if isinstance(path, bytes):
        return path
    if isinstance(path, io.BufferedIOBase):
        position = path.tell()
        data = path.read()
        path.seek(position)  # SB3's load reads it again
        return data
    path = Path(path)
    if not path.is_file() and path.with_suffix(".zip").is_file():  # SB3 adds the suffix
        path = path.with_suffix(".zip")
    return path.read_bytes()


def sb3_custom_objects(
    path: str | os.PathLike | io.BufferedIOBase | bytes, custom_objects: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The pickled fields of an SB3 zip, read by :class:`RestrictedUnpickler`: passed to SB3's ``load`` as
    ``custom_objects``, they stand in for the fields, so that SB3 unpickles nothing.

    :param path: the zip (a path, an open binary file or its bytes)
    :param custom_objects: the caller's own replacements (kept; those fields are not read)
    :return: every pickled field by name, the caller's replacements included
    :raises UntrustedFileError: naming the field and what it names, if one holds anything outside the allowed
        types; ValueError if the file is not an SB3 zip
    """
    given = dict(custom_objects or {})
    name = "the buffer" if not isinstance(path, (str, os.PathLike)) else str(path)
    try:
        with zipfile.ZipFile(io.BytesIO(_read_zip(path))) as archive:
            fields = json.loads(archive.read("data")) if "data" in archive.namelist() else {}
    except (zipfile.BadZipFile, ValueError) as error:
        raise ValueError(f"{name} is not an SB3 zip ({error}): give a file written by a model's save.") from None
    for key, value in fields.items():
        if key not in given and isinstance(value, dict) and ":serialized:" in value:
            given[key] = restricted_loads(base64.b64decode(value[":serialized:"]), f"{name} (field {key!r})")
    return given


def load_sb3(
    cls: type[Model], path: str | os.PathLike | io.BufferedIOBase, *, trusted: bool = False, **kwargs: Any
) -> Model:
    """Load an SB3 model (``SAC``, ...) as ``cls.load`` does, its pickled fields read by
    :class:`RestrictedUnpickler` unless ``trusted``.

    :param cls: the algorithm class
    :param path: the zip
    :param trusted: read with SB3's own unpickling (for a file you trust that holds other objects)
    :param kwargs: passed to ``cls.load``
    :raises UntrustedFileError: if the file holds anything outside the allowed types (and not ``trusted``)
    """
    if not trusted:
        kwargs["custom_objects"] = sb3_custom_objects(path, kwargs.get("custom_objects"))
    return cls.load(path, **kwargs)  # type: ignore[attr-defined]
