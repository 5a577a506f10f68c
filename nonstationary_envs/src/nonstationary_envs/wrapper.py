"""The env wrapper that switches tasks on reset or every K steps and reports the task in ``info``."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from nonstationary_envs.dynamics import make_parameter
from nonstationary_envs.tasks import LOG_SCALE_LIMIT, Task, check_split, check_task_index, make_task, split_tasks

#: ``change_every`` used by ``split="nonstationary"`` when none is given (paper: a change every 50 steps).
DEFAULT_CHANGE_EVERY = 50


def _check_change_every(change_every: int | None) -> int | None:
    if change_every is None:
        return None
    if isinstance(change_every, bool) or not isinstance(change_every, (int, np.integer)) or change_every <= 0:
        raise ValueError(
            f"change_every must be a positive integer (steps between task changes) or None, got {change_every!r}."
        )
    return int(change_every)


class NonStationaryDynamics(gym.Wrapper):
    """Scale one dynamics parameter of a MuJoCo env by the multiplier of the current task.

    Observations, actions and rewards are the base env's, unchanged: the agent is never told the task.

    - With ``task=k`` the env always runs task ``k`` of ``split`` (data collection on one training task).
    - Without it, every ``reset`` draws a task of ``split`` uniformly from the wrapper's RNG, seeded by
      ``reset(seed=...)``; ``reset(options={"task": k})`` picks task ``k`` and ``reset(options={"log_scale": u})``
      runs a task outside the fixed sets.
    - With ``change_every=K`` (default 50 for ``split="nonstationary"``) a new task, different from the current
      one, is drawn every ``K`` steps within the episode, before the step is simulated: steps ``0..K-1`` run the
      first task, steps ``K..2K-1`` the second, and so on.

    ``info["task"]`` (a fresh dict every step) holds ``index``, ``split``, ``log_scale``, ``multiplier`` and
    ``parameter`` (the name of the scaled parameter); ``info["task_changed"]`` is true on the step whose
    transition was the first simulated under a new task (false at reset).

    :param env: a MuJoCo env (its ``unwrapped`` has ``model`` and ``data``)
    :param parameter: the kind of parameter scaled, one of ``nonstationary_envs.dynamics.PARAMETER_KINDS``
    :param parameter_kwargs: options of that kind (``{"body": "torso"}`` for ``"body_mass"``)
    :param split: ``"train"``, ``"iid"``, ``"ood"`` or ``"nonstationary"``
    :param task: index of a fixed task in ``split``, or None to draw tasks
    :param change_every: steps between task changes within an episode, or None for none
    """

    def __init__(
        self,
        env: gym.Env,
        parameter: str,
        parameter_kwargs: dict[str, Any] | None = None,
        split: str = "iid",
        task: int | None = None,
        change_every: int | None = None,
    ) -> None:
        super().__init__(env)
        self.split = check_split(split)
        self.tasks: tuple[Task, ...] = split_tasks(split)
        self.fixed_task = None if task is None else check_task_index(task, split)
        change_every = _check_change_every(change_every)
        if self.fixed_task is not None and change_every is not None:
            raise ValueError(
                f"task={task} fixes the dynamics, so change_every={change_every} cannot apply: pass one of the two."
            )
        if change_every is None and self.fixed_task is None and split == "nonstationary":
            change_every = DEFAULT_CHANGE_EVERY
        self.change_every = change_every
        self.parameter = make_parameter(parameter, env.unwrapped.model, **(parameter_kwargs or {}))
        self._task_rng = np.random.default_rng()
        self._elapsed = 0
        self.task: Task = self.tasks[0 if self.fixed_task is None else self.fixed_task]
        self._set_task(self.task)

    def _set_task(self, task: Task) -> None:
        self.task = task
        self.parameter.apply(task.multiplier)
        self._task_info = {**task.to_dict(), "parameter": self.parameter.name}

    def _draw_task(self, exclude: int | None = None) -> Task:
        n = len(self.tasks)
        if exclude is None or not 0 <= exclude < n:
            return self.tasks[int(self._task_rng.integers(n))]
        # Uniform over the other tasks, so that every scheduled change really changes the dynamics.
        index = int(self._task_rng.integers(n - 1))
        return self.tasks[index + (index >= exclude)]

    def _task_for_reset(self, options: dict[str, Any] | None) -> Task:
        options = options or {}
        if "task" in options and "log_scale" in options:
            raise ValueError('reset options take "task" or "log_scale", not both.')
        if "task" in options:
            return self.tasks[check_task_index(options["task"], self.split)]
        if "log_scale" in options:
            return make_task(options["log_scale"])
        if self.fixed_task is not None:
            return self.tasks[self.fixed_task]
        return self._draw_task()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the base env under a task chosen as the class docstring says.

        :param seed: seeds both the base env and the task draws
        :param options: ``{"task": k}`` or ``{"log_scale": u}`` to choose the episode's (first) task
        :return: the first observation and the info dict
        """
        if seed is not None:
            # A stream of its own, so the task draws never shift the base env's noise and vice versa.
            self._task_rng = np.random.default_rng([seed, 0x7A5C])
        # The dynamics are set before the base reset, whose initial forward pass then already uses them.
        self._set_task(self._task_for_reset(options))
        self._elapsed = 0
        obs, info = self.env.reset(seed=seed)
        info["task"] = dict(self._task_info)
        info["task_changed"] = False
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the base env, first changing the task when ``change_every`` steps have passed.

        :param action: the base env's action
        :return: observation, reward, terminated, truncated and info (with ``task`` and ``task_changed``)
        """
        changed = False
        if self.change_every is not None and self._elapsed > 0 and self._elapsed % self.change_every == 0:
            self._set_task(self._draw_task(exclude=self.task.index))
            changed = True
        self._elapsed += 1
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["task"] = dict(self._task_info)
        info["task_changed"] = changed
        return obs, reward, terminated, truncated, info


def task_observation_space(space: gym.spaces.Box) -> gym.spaces.Box:
    """The observation space of ``observe_task=True``: the base space with the task's ``u`` appended.

    :param space: the base env's observation space (a flat Box)
    :return: the Box with one more entry, bounded by ``[-LOG_SCALE_LIMIT, LOG_SCALE_LIMIT]``
    """
    low = np.append(space.low, -LOG_SCALE_LIMIT).astype(space.dtype)
    high = np.append(space.high, LOG_SCALE_LIMIT).astype(space.dtype)
    return gym.spaces.Box(low=low, high=high, dtype=space.dtype)


class ObserveTask(gym.Wrapper):
    """Append the current task's log-parameter ``u`` to every observation (an oracle's input, never the agent's).

    ``u`` is that of the task that produced the observation: after a change, the first observation of the new
    dynamics carries the new ``u``. Used by the ``oracle`` reference row (``gymnasium.make(id, observe_task=True)``);
    the other methods never see it.

    :param env: a :class:`NonStationaryDynamics` env
    """

    def __init__(self, env: NonStationaryDynamics) -> None:
        super().__init__(env)
        self.observation_space = task_observation_space(env.observation_space)

    def _with_task(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return np.append(obs, info["task"]["log_scale"]).astype(self.observation_space.dtype)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        return self._with_task(obs, info), info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._with_task(obs, info), reward, terminated, truncated, info


def make_nonstationary_env(
    base_env_id: str,
    parameter: str,
    parameter_kwargs: dict[str, Any] | None = None,
    split: str = "iid",
    task: int | None = None,
    change_every: int | None = None,
    render_mode: str | None = None,
    observe_task: bool = False,
    **base_kwargs: Any,
) -> NonStationaryDynamics | ObserveTask:
    """Entry point of every registered family: the bare base env inside :class:`NonStationaryDynamics`.

    The base env is built without its own wrappers (time limit, checkers): ``gymnasium.make`` adds them around
    this wrapper from the family's registration, so that they see the changed dynamics.

    :param base_env_id: a Gymnasium MuJoCo id such as ``"HalfCheetah-v5"``
    :param parameter: the kind of parameter scaled
    :param parameter_kwargs: options of that kind
    :param split: the split the tasks come from
    :param task: a fixed task index, or None to draw tasks
    :param change_every: steps between task changes, or None
    :param render_mode: passed to the base env
    :param observe_task: append the task's ``u`` to the observations (:class:`ObserveTask`; the oracle's input)
    :param base_kwargs: other keyword arguments of the base env (``ctrl_cost_weight=...``)
    :return: the wrapped env
    """
    if not isinstance(observe_task, (bool, np.bool_)):
        raise ValueError(f"observe_task must be True or False, got {observe_task!r}.")
    base = gym.make(base_env_id, render_mode=render_mode, **base_kwargs).unwrapped
    env = NonStationaryDynamics(base, parameter, parameter_kwargs, split=split, task=task, change_every=change_every)
    return ObserveTask(env) if observe_task else env
