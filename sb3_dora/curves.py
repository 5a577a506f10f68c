"""Learning curves: a training that evaluates itself every N gradient steps, and what the curves show.

``LearningCurveCallback`` is an SB3 callback for ``DORA.learn`` (and ``PromptDT.learn``): every
``eval_every_steps`` gradient steps it runs the chosen test protocols (:func:`sb3_dora.evaluation.evaluate`, a few
episodes) and appends one row per episode to the curve, which it writes atomically after each point. The
evaluation leaves the training as it was: every random generator the training draws from is saved before and put
back after, and so are the networks' training modes, so a model trained with a curve is bit-identical to one
trained without (tested). A training resumed from a checkpoint keeps the curve's points up to the checkpoint's
step and computes the later ones again.

From a run's curves, :func:`curve_intervals` gives the interquartile mean over seeds x tasks with its 95%
stratified-bootstrap interval at every evaluated step (rliable), and :func:`crossing_points` the first step at
which each method's interval lies above a reference method's (``cql``, no context).
"""

from __future__ import annotations

import os
import random
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_dora.atomic import written_atomically

#: The columns of a curve file, one row per evaluation episode.
CURVE_COLUMNS = (
    "env_id",
    "method",
    "seed",
    "step",
    "protocol",
    "task",
    "episode",
    "return",
    "length",
    "normalized_return",
)


@contextmanager
def untouched_training_state(model: Any) -> Iterator[None]:
    """Within the block, anything may draw random numbers or switch the networks' modes: afterwards the global
    torch (and CUDA), numpy and Python generators, the model's own numpy generator and every module's training
    flag are as they were.

    :param model: an SB3 algorithm (its ``policy``, and ``_rng`` where it has one)
    """
    torch_state = th.get_rng_state()
    cuda_state = th.cuda.get_rng_state_all() if th.cuda.is_initialized() else None
    numpy_state, python_state = np.random.get_state(), random.getstate()
    own = getattr(model, "_rng", None)
    own_state = own.bit_generator.state if own is not None else None
    modes = [(module, module.training) for module in model.policy.modules()]
    try:
        yield
    finally:
        th.set_rng_state(torch_state)
        if cuda_state is not None:
            th.cuda.set_rng_state_all(cuda_state)
        np.random.set_state(numpy_state)
        random.setstate(python_state)
        if own is not None:
            own.bit_generator.state = own_state
        for module, mode in modes:
            module.training = mode


def check_curve_settings(eval_every_steps: Any, protocols: Sequence[str], n_episodes: Any) -> None:
    """Refuse curve settings that cannot run (the pipeline checks a preset's with this before any work).

    :raises ValueError: naming the setting, its value and what it must be
    """
    from sb3_dora.evaluation import PROTOCOLS

    if (
        isinstance(eval_every_steps, bool)
        or not isinstance(eval_every_steps, (int, np.integer))
        or eval_every_steps < 1
    ):
        raise ValueError(f"eval_every_steps must be a positive integer, got {eval_every_steps!r}.")
    unknown = [p for p in protocols if p not in PROTOCOLS]
    if unknown or not protocols:
        raise ValueError(f"Unknown curve protocols {unknown or list(protocols)}: use some of {', '.join(PROTOCOLS)}.")
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, (int, np.integer)) or n_episodes < 1:
        raise ValueError(f"n_episodes must be a positive integer, got {n_episodes!r}.")


class LearningCurveCallback(BaseCallback):
    """Evaluate the model every ``eval_every_steps`` gradient steps of ``learn``, keeping the curve.

    The points are the steps ``eval_every_steps, 2 * eval_every_steps, ...``, and the last step of the training
    when it is not one of them. Each point runs ``protocols`` with ``n_episodes`` per test task, as
    :func:`sb3_dora.evaluation.evaluate` does with the same ``seed`` (so the curve's last point is the final
    evaluation's result when its protocols and episodes are the same).

    :param env_id: the family the model is tested on
    :param eval_every_steps: gradient steps between two points
    :param return_range: ``(R_min, R_max)`` of the offline datasets, for the normalised return
    :param protocols: names of :data:`sb3_dora.evaluation.PROTOCOLS`
    :param n_episodes: episodes per test task at each point
    :param seed: the evaluation seed
    :param label: the method's name in the curve's ``method`` column
    :param path: a CSV file the curve is written to after each point (and read back on resume), or None
    :param max_episode_steps: shorter episodes (quick checks only)
    :param verbose: 1 prints each point's mean normalised return per protocol
    """

    def __init__(
        self,
        env_id: str,
        eval_every_steps: int,
        return_range: tuple[float, float],
        protocols: Sequence[str] = ("iid",),
        n_episodes: int = 1,
        seed: int = 0,
        label: str = "DORA",
        path: str | os.PathLike | None = None,
        max_episode_steps: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        check_curve_settings(eval_every_steps, protocols, n_episodes)
        self.env_id = env_id
        self.eval_every_steps = int(eval_every_steps)
        self.return_range = (float(return_range[0]), float(return_range[1]))
        self.protocols = list(protocols)
        self.n_episodes = int(n_episodes)
        self.seed = int(seed)
        self.label = label
        self.path = None if path is None else Path(path)
        self.max_episode_steps = max_episode_steps
        self._frames: list[pd.DataFrame] = []

    @property
    def curve(self) -> pd.DataFrame:
        """:return: the points so far, one row per evaluation episode (:data:`CURVE_COLUMNS`)."""
        if not self._frames:
            return pd.DataFrame(columns=list(CURVE_COLUMNS))
        return pd.concat(self._frames, ignore_index=True)

    def _steps_done(self) -> set[int]:
        return {int(frame["step"].iloc[0]) for frame in self._frames}

    def _on_training_start(self) -> None:
        self._frames = []
        if self.path is not None and self.path.is_file():  # a resumed training: its points up to the checkpoint
            before = read_curve(self.path)
            kept = before[before["step"] <= self.model.num_timesteps]
            self._frames = [frame for _, frame in kept.groupby("step", sort=True)]

    def _on_step(self) -> bool:
        step = self.model.num_timesteps
        if step % self.eval_every_steps == 0 and step not in self._steps_done():
            self.evaluate_now(step)
        return True

    def _on_training_end(self) -> None:
        step = self.model.num_timesteps
        if step > 0 and step not in self._steps_done():
            self.evaluate_now(step)

    def evaluate_now(self, step: int) -> pd.DataFrame:
        """Add the point at ``step``: the protocols' episodes, with the training's state left as it was.

        :param step: the gradient step the point is recorded at
        :return: the point's rows
        """
        from sb3_dora.evaluation import evaluate

        with untouched_training_state(self.model):
            episodes, _ = evaluate(
                self.model,
                self.env_id,
                protocols=self.protocols,
                return_range=self.return_range,
                n_episodes=self.n_episodes,
                seed=self.seed,
                max_episode_steps=self.max_episode_steps,
                label=self.label,
            )
        episodes["step"] = int(step)
        point = episodes[list(CURVE_COLUMNS)]
        self._frames.append(point)
        if self.path is not None:
            write_curve(self.curve, self.path)
        if self.verbose:
            means = point.groupby("protocol", sort=False)["normalized_return"].mean()
            print(f"{self.label} step {step}: " + ", ".join(f"{p} {v:.1f}" for p, v in means.items()))
        return point


def write_curve(curve: pd.DataFrame, path: str | os.PathLike) -> Path:
    """Write a curve CSV atomically (a reader never sees a partial file).

    :return: the path
    """
    path = Path(path)
    with written_atomically(path) as tmp:
        curve.to_csv(tmp, index=False)
    return path


def read_curve(path: str | os.PathLike) -> pd.DataFrame:
    """Read a curve written by :class:`LearningCurveCallback`.

    :raises ValueError: naming the file when it lacks the curve's columns
    """
    curve = pd.read_csv(path, float_precision="round_trip")  # the values as written, to the last bit
    missing = [c for c in CURVE_COLUMNS if c not in curve.columns]
    if missing:
        raise ValueError(f"{path} is not a learning curve (no columns {missing}): delete it to compute it again.")
    return curve


def curve_intervals(curves: pd.DataFrame, reps: int = 2000, seed: int = 0) -> pd.DataFrame:
    """The interquartile mean and its 95% stratified-bootstrap interval over seeds x tasks at every step.

    :param curves: rows of one or more curves (:data:`CURVE_COLUMNS`)
    :param reps: bootstrap replications
    :param seed: seed of the bootstrap
    :return: one row per env, method, protocol and step: ``iqm``, ``iqm_low``, ``iqm_high``, ``n_seeds``
    """
    from sb3_dora.evaluation import interquartile_means

    rows = []
    for step, at_step in curves.groupby("step", sort=True):
        iqm = interquartile_means(at_step, reps=reps, seed=seed)
        seeds = at_step.groupby(["env_id", "method", "protocol"], sort=False)["seed"].nunique()
        iqm["n_seeds"] = [int(seeds.loc[(e, m, p)]) for e, m, p in iqm[["env_id", "method", "protocol"]].to_numpy()]
        iqm.insert(3, "step", int(step))
        rows.append(iqm)
    columns = ["env_id", "method", "protocol", "step", "iqm", "iqm_low", "iqm_high", "n_seeds"]
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(columns=columns)


def crossing_points(intervals: pd.DataFrame, reference: str = "cql") -> pd.DataFrame:
    """Where each method's interval first lies wholly above the reference method's.

    At a step both were evaluated at, a method is *above* the reference when its interval's lower end exceeds the
    reference's upper end (separated 95% intervals).

    :param intervals: from :func:`curve_intervals`
    :param reference: the method the others are compared with
    :return: one row per env, protocol and other method: ``first_above`` (the first such step, NaN if none),
        ``above_at_end`` (at the last common step), ``last_step``, ``iqm`` and ``reference_iqm`` at that step
    :raises ValueError: when the reference has no curve
    """
    columns = ["env_id", "protocol", "method", "first_above", "above_at_end", "last_step", "iqm", "reference_iqm"]
    if reference not in set(intervals["method"]):
        raise ValueError(f"No curve of the reference method {reference!r}: train it with curves to compare with it.")
    rows = []
    for (env_id, protocol), group in intervals.groupby(["env_id", "protocol"], sort=False):
        ref = group[group["method"] == reference].set_index("step")
        for method, mine in group[group["method"] != reference].groupby("method", sort=False):
            both = mine.set_index("step").join(ref, rsuffix="_ref", how="inner").sort_index()
            if both.empty:
                continue
            above = both["iqm_low"] > both["iqm_high_ref"]
            last = both.iloc[-1]
            rows.append(
                {
                    "env_id": env_id,
                    "protocol": protocol,
                    "method": method,
                    "first_above": float(above.idxmax()) if above.any() else float("nan"),
                    "above_at_end": bool(above.iloc[-1]),
                    "last_step": int(both.index[-1]),
                    "iqm": float(last["iqm"]),
                    "reference_iqm": float(last["iqm_ref"]),
                }
            )
    return pd.DataFrame(rows, columns=columns)
