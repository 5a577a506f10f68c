"""Termination functions of the MuJoCo envs, computed from observations (for model rollouts: COMBO).

Each reproduces its Gymnasium v5 env's ``terminated`` with the default options, from the observation the env
returns after the step (positions first, without the x position; velocities clipped to [-10, 10] where v5 clips
them):

- ``HalfCheetah-v5`` never terminates; a model rollout ends all the same where any entry of the observation
  leaves ``(-100, 100)``, as OfflineRL-Kit's (a state so far out is the model diverging, not the env);
- ``Hopper-v5``: unhealthy when ``z = obs[0] <= 0.7``, ``|angle = obs[1]| >= 0.2``, or any of ``obs[1:]`` leaves
  ``(-100, 100)``;
- ``Walker2d-v5``: unhealthy when ``z = obs[0]`` leaves ``(0.8, 2.0)`` or ``angle = obs[1]`` leaves ``(-1, 1)``;
- ``InvertedDoublePendulum-v5``: the tip's height ``y = 0.6 cos t1 + 0.6 cos(t1 + t2) <= 1`` (both poles 0.6
  long, from the cart's hinge at height 0), with ``sin t1, sin t2 = obs[1:3]`` and ``cos t1, cos t2 = obs[3:5]``.

Every family of :mod:`nonstationary_envs` changes a physical parameter, never these conditions, so a family's
function is its base env's.
"""

from __future__ import annotations

from collections.abc import Callable

import torch as th

import nonstationary_envs

TerminationFn = Callable[[th.Tensor], th.Tensor]


def half_cheetah(next_obs: th.Tensor) -> th.Tensor:
    """HalfCheetah (the env never terminates): OfflineRL-Kit's guard of model rollouts, any ``|obs| >= 100``.

    :return: ``(B,)`` bool
    """
    return ~((next_obs > -100.0) & (next_obs < 100.0)).all(dim=-1)


def hopper(next_obs: th.Tensor) -> th.Tensor:
    """Hopper-v5's ``not is_healthy``. :return: ``(B,)`` bool."""
    z, angle = next_obs[:, 0], next_obs[:, 1]
    healthy_state = ((next_obs[:, 1:] > -100.0) & (next_obs[:, 1:] < 100.0)).all(dim=-1)
    healthy = healthy_state & (z > 0.7) & (angle > -0.2) & (angle < 0.2)
    return ~healthy


def walker(next_obs: th.Tensor) -> th.Tensor:
    """Walker2d-v5's ``not is_healthy``. :return: ``(B,)`` bool."""
    z, angle = next_obs[:, 0], next_obs[:, 1]
    return ~((z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0))


def inverted_double_pendulum(next_obs: th.Tensor) -> th.Tensor:
    """InvertedDoublePendulum-v5's ``y <= 1``. :return: ``(B,)`` bool."""
    sin1, sin2, cos1, cos2 = next_obs[:, 1], next_obs[:, 2], next_obs[:, 3], next_obs[:, 4]
    y = 0.6 * cos1 + 0.6 * (cos1 * cos2 - sin1 * sin2)
    return y <= 1.0


#: base env id -> its termination function
TERMINATION_FNS: dict[str, TerminationFn] = {
    "HalfCheetah-v5": half_cheetah,
    "Hopper-v5": hopper,
    "Walker2d-v5": walker,
    "InvertedDoublePendulum-v5": inverted_double_pendulum,
}


def termination_fn(env_id: str) -> TerminationFn:
    """:return: the termination function of a family of :mod:`nonstationary_envs` (or of a v5 env id).

    :raises ValueError: for an env without one, naming those that have one
    """
    base = nonstationary_envs.FAMILIES[env_id]["base_env_id"] if env_id in nonstationary_envs.FAMILIES else env_id
    if base not in TERMINATION_FNS:
        raise ValueError(
            f"No termination function for {env_id!r} (base env {base!r}): COMBO's model rollouts need one; the "
            f"known envs are {', '.join(TERMINATION_FNS)} (add yours to sb3_dora.learners.termination.TERMINATION_FNS)."
        )
    return TERMINATION_FNS[base]
