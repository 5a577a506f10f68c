"""How a task is applied to a MuJoCo model: one class per kind of dynamics parameter.

Each parameter keeps a private copy of the model's default values when it is bound to a model and always writes
``default * multiplier``. MuJoCo's model arrays are views into the compiled model, so multiplying them in place
would compound the changes: the authors' code does that for the torso mass, which drifts further from the default
at every task change. Here, any number of changes leaves the model at exactly ``default * m`` for the current ``m``.

To add a kind, subclass :class:`DynamicsParameter`, implement :meth:`~DynamicsParameter._read` and
:meth:`~DynamicsParameter._write`, and add it to :data:`PARAMETER_KINDS`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any

import mujoco
import numpy as np


def check_multiplier(multiplier: float) -> float:
    """Validate a multiplier of a dynamics parameter.

    :param multiplier: the factor to check
    :return: ``multiplier`` as a float
    :raises ValueError: if it is not a finite positive number
    """
    try:
        value = float(multiplier)
    except (TypeError, ValueError):
        raise ValueError(f"The multiplier must be a number, got {multiplier!r}.") from None
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"The multiplier must be finite and positive, got {multiplier!r}.")
    return value


class DynamicsParameter(ABC):
    """A scalable part of a MuJoCo model, bound to one model with a saved copy of its defaults.

    :param model: the compiled model whose parameter is changed (``env.unwrapped.model``)
    """

    #: Name reported in ``info["task"]["parameter"]``.
    name: str = ""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.default = np.array(self._read(), dtype=np.float64, copy=True)

    @abstractmethod
    def _read(self) -> np.ndarray:
        """:return: the parameter's current value in the model (may be a view)."""

    @abstractmethod
    def _write(self, value: np.ndarray) -> None:
        """Write ``value`` into the model, and recompute whatever MuJoCo derives from it."""

    def apply(self, multiplier: float) -> None:
        """Set the parameter to ``default * multiplier``.

        :param multiplier: a finite positive factor
        """
        self._write(self.default * check_multiplier(multiplier))

    @property
    def value(self) -> np.ndarray:
        """A copy of the parameter's current value in the model."""
        return np.array(self._read(), dtype=np.float64, copy=True)


class Gravity(DynamicsParameter):
    """The whole gravity vector ``model.opt.gravity`` (paper: "Gravity")."""

    name = "gravity"

    def _read(self) -> np.ndarray:
        return self.model.opt.gravity

    def _write(self, value: np.ndarray) -> None:
        self.model.opt.gravity[:] = value


class DofDamping(DynamicsParameter):
    """The damping of every degree of freedom, ``model.dof_damping`` (paper: "Dof-Damping")."""

    name = "dof_damping"

    def _read(self) -> np.ndarray:
        return self.model.dof_damping

    def _write(self, value: np.ndarray) -> None:
        self.model.dof_damping[:] = value


class BodyMass(DynamicsParameter):
    """The mass of one named body, ``model.body_mass[body]`` (paper: "Torso-mass" with ``body="torso"``).

    The inertia is left unchanged, as in the paper. After each change ``mujoco.mj_setConst`` recomputes the
    quantities the compiler derives from the masses (subtree masses, inverse weights, ...), which the simulation
    would otherwise keep at their default-mass values. ``mj_setConst`` uses its ``MjData`` as scratch space (it
    runs the model at ``qpos0``), so it gets a private one and the simulation's state is left untouched.

    :param model: the compiled model
    :param body: name of the body whose mass is scaled
    """

    name = "body_mass"

    def __init__(self, model: mujoco.MjModel, body: str = "torso") -> None:
        body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if body_id < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, k) for k in range(1, model.nbody)]
            raise ValueError(f"Unknown body {body!r}: this model's bodies are {', '.join(map(repr, names))}.")
        self.body = body
        self.body_id = body_id
        self._scratch = mujoco.MjData(model)
        self.name = f"body_mass:{body}"
        super().__init__(model)

    def _read(self) -> np.ndarray:
        return self.model.body_mass[self.body_id : self.body_id + 1]

    def _write(self, value: np.ndarray) -> None:
        self.model.body_mass[self.body_id] = value[0]
        mujoco.mj_setConst(self.model, self._scratch)


class ActuatorGear(DynamicsParameter):
    """The gain of every actuator, ``model.actuator_gear[:, 0]`` (not in the paper): the same action gives
    ``m`` times the force.

    With ``reverse_below=r``, tasks whose multiplier is below ``r`` also reverse every actuator's direction (the
    gear becomes ``-default * m``): there the right action depends on the task, so a policy that does not know the
    task cannot act well in all of them, and a context has to pay. With the families' multipliers ``1.5^u``,
    ``reverse_below=1`` reverses the tasks with ``u < 0``.

    :param model: the compiled model
    :param reverse_below: multipliers below it reverse the actuators, or None (default) for gains only
    """

    name = "actuator_gear"

    def __init__(self, model: mujoco.MjModel, reverse_below: float | None = None) -> None:
        if reverse_below is not None and not (isinstance(reverse_below, (int, float)) and reverse_below > 0):
            raise ValueError(f"reverse_below must be a positive number or None, got {reverse_below!r}.")
        self.reverse_below = None if reverse_below is None else float(reverse_below)
        if self.reverse_below is not None:
            self.name = f"actuator_gear:reversed_below_{self.reverse_below:g}"
        super().__init__(model)

    def _read(self) -> np.ndarray:
        return self.model.actuator_gear[:, 0]

    def _write(self, value: np.ndarray) -> None:
        self.model.actuator_gear[:, 0] = value

    def apply(self, multiplier: float) -> None:
        """Set the gains to ``default * multiplier``, reversed when ``multiplier < reverse_below``.

        :param multiplier: a finite positive factor
        """
        m = check_multiplier(multiplier)
        sign = -1.0 if self.reverse_below is not None and m < self.reverse_below else 1.0
        self._write(self.default * (sign * m))


#: The parameter kinds a family can scale, by the name used in ``register_family(parameter=...)``.
PARAMETER_KINDS: dict[str, type[DynamicsParameter]] = {
    "gravity": Gravity,
    "dof_damping": DofDamping,
    "body_mass": BodyMass,
    "actuator_gear": ActuatorGear,
}


def make_parameter(kind: str, model: mujoco.MjModel, **kwargs: Any) -> DynamicsParameter:
    """Bind a parameter kind to a model.

    :param kind: one of :data:`PARAMETER_KINDS`
    :param model: the compiled model
    :param kwargs: options of the kind (``body=`` for ``"body_mass"``)
    :return: the bound parameter, its defaults saved
    :raises ValueError: for an unknown kind or option
    """
    if kind not in PARAMETER_KINDS:
        raise ValueError(
            f"Unknown dynamics parameter {kind!r}: the allowed parameters are {', '.join(map(repr, PARAMETER_KINDS))}."
        )
    try:
        return PARAMETER_KINDS[kind](model, **kwargs)
    except TypeError as error:
        raise ValueError(f"Bad options {sorted(kwargs)} for parameter {kind!r}: {error}") from None
