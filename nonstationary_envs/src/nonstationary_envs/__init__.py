"""Gymnasium MuJoCo environments with changing dynamics, the six settings of DORA (ICML 2024).

Importing the package registers the ids below; ``gymnasium.make("nonstationary_envs:DoraCheetahGravity-v0")``
imports it on the fly.

==========================  ==========================  ===========================
id                          base env                    parameter scaled by m
==========================  ==========================  ===========================
DoraCheetahGravity-v0       HalfCheetah-v5              gravity
DoraCheetahDof-v0           HalfCheetah-v5              dof damping (all dofs)
DoraCheetahTorso-v0         HalfCheetah-v5              torso mass
DoraHopperGravity-v0        Hopper-v5                   gravity
DoraWalkerGravity-v0        Walker2d-v5                 gravity
DoraPendulumGravity-v0      InvertedDoublePendulum-v5   gravity
DoraPendulumActuator-v0     InvertedDoublePendulum-v5   actuator gain, reversed for u < 0
==========================  ==========================  ===========================

``DoraPendulumActuator-v0`` is not one of the paper's settings: its actuator's direction is reversed in the tasks
with ``u < 0`` (:class:`~nonstationary_envs.dynamics.ActuatorGear`), so that the right action depends on the task
and a policy that does not know the task cannot balance in all of them.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from nonstationary_envs.dynamics import (
    PARAMETER_KINDS,
    ActuatorGear,
    BodyMass,
    DofDamping,
    DynamicsParameter,
    Gravity,
)
from nonstationary_envs.tasks import LOG_SCALE_LIMIT, N_TASKS, SPLITS, Task, check_split, make_task, split_tasks
from nonstationary_envs.wrapper import (
    DEFAULT_CHANGE_EVERY,
    NonStationaryDynamics,
    ObserveTask,
    make_nonstationary_env,
    task_observation_space,
)

__version__ = "0.1.0"

#: Episode length of every family (paper: 1000-step episodes).
MAX_EPISODE_STEPS = 1000

#: Registered families: id -> keyword arguments of :func:`make_nonstationary_env` that define it.
FAMILIES: dict[str, dict[str, Any]] = {}


def register_family(
    env_id: str,
    base_env_id: str,
    parameter: str,
    parameter_kwargs: dict[str, Any] | None = None,
    max_episode_steps: int = MAX_EPISODE_STEPS,
) -> None:
    """Register a family of tasks: one parameter of one MuJoCo env, scaled by the tasks' multipliers.

    Example, Walker with joint damping::

        import gymnasium, nonstationary_envs
        nonstationary_envs.register_family("MyWalkerDof-v0", "Walker2d-v5", "dof_damping")
        env = gymnasium.make("MyWalkerDof-v0", split="ood")

    :param env_id: the new Gymnasium id
    :param base_env_id: the MuJoCo env whose dynamics change, e.g. ``"Hopper-v5"``
    :param parameter: one of ``"gravity"``, ``"dof_damping"``, ``"body_mass"``, ``"actuator_gear"``
    :param parameter_kwargs: options of the parameter (``{"body": "torso"}`` for ``"body_mass"``,
        ``{"reverse_below": 1.0}`` for ``"actuator_gear"``)
    :param max_episode_steps: the episode length
    :raises ValueError: for an unknown parameter kind
    """
    if parameter not in PARAMETER_KINDS:
        raise ValueError(
            f"Unknown dynamics parameter {parameter!r}: the allowed parameters are "
            f"{', '.join(map(repr, PARAMETER_KINDS))}."
        )
    kwargs = {"base_env_id": base_env_id, "parameter": parameter, "parameter_kwargs": dict(parameter_kwargs or {})}
    FAMILIES[env_id] = kwargs
    gym.register(
        id=env_id,
        entry_point="nonstationary_envs.wrapper:make_nonstationary_env",
        kwargs=kwargs,
        max_episode_steps=max_episode_steps,
    )


def _family_id(env_id: str) -> str:
    name = env_id.split(":", 1)[-1]
    if name not in FAMILIES:
        raise ValueError(f"Unknown environment {env_id!r}: the registered families are {', '.join(FAMILIES)}.")
    return name


def task_set(env_id: str, split: str) -> tuple[Task, ...]:
    """The fixed, seeded tasks of one split of a family.

    :param env_id: a registered family id, e.g. ``"DoraCheetahGravity-v0"``
    :param split: ``"train"``, ``"iid"``, ``"ood"`` or ``"nonstationary"``
    :return: the split's 10 tasks; ``task["log_scale"]`` is u, ``task["multiplier"]`` is m = 1.5 ** u
    :raises ValueError: for an unknown id or split
    """
    _family_id(env_id)
    return split_tasks(split)


def parameter_name(env_id: str) -> str:
    """
    :return: the name of the parameter a family scales (``"gravity"``, ``"dof_damping"``, ``"body_mass:torso"``,
        ``"actuator_gear:reversed_below_1"``).
    """
    family = FAMILIES[_family_id(env_id)]
    kwargs = family["parameter_kwargs"]
    if "body" in kwargs:
        return f"{family['parameter']}:{kwargs['body']}"
    if kwargs.get("reverse_below") is not None:
        return f"{family['parameter']}:reversed_below_{float(kwargs['reverse_below']):g}"
    return family["parameter"]


register_family("DoraCheetahGravity-v0", "HalfCheetah-v5", "gravity")
register_family("DoraCheetahDof-v0", "HalfCheetah-v5", "dof_damping")
register_family("DoraCheetahTorso-v0", "HalfCheetah-v5", "body_mass", {"body": "torso"})
register_family("DoraHopperGravity-v0", "Hopper-v5", "gravity")
register_family("DoraWalkerGravity-v0", "Walker2d-v5", "gravity")
register_family("DoraPendulumGravity-v0", "InvertedDoublePendulum-v5", "gravity")
register_family("DoraPendulumActuator-v0", "InvertedDoublePendulum-v5", "actuator_gear", {"reverse_below": 1.0})

__all__ = [
    "DEFAULT_CHANGE_EVERY",
    "FAMILIES",
    "LOG_SCALE_LIMIT",
    "MAX_EPISODE_STEPS",
    "N_TASKS",
    "PARAMETER_KINDS",
    "SPLITS",
    "ActuatorGear",
    "BodyMass",
    "DofDamping",
    "DynamicsParameter",
    "Gravity",
    "NonStationaryDynamics",
    "ObserveTask",
    "Task",
    "check_split",
    "make_nonstationary_env",
    "make_task",
    "parameter_name",
    "register_family",
    "split_tasks",
    "task_observation_space",
    "task_set",
]
