"""DORA's offline learners: the RL stage on z-labelled transitions (``DORA(learner=..., learner_kwargs=...)``).

- ``cql``: contextual CQL(H), the paper's learner (:mod:`sb3_dora.learners.cql`);
- ``edac``: SAC-N with the ensemble-gradient diversity penalty (:mod:`sb3_dora.learners.edac`);
- ``combo``: CQL on real and z-conditioned model rollouts (:mod:`sb3_dora.learners.combo`).

Each learner's hyperparameters are its ``learner_kwargs`` (CQL's too: ``cql_weight``, ``cql_temperature``,
``cql_n_actions``, ``authors_cql_logsumexp``, which DORA took as its own arguments before; configs, run folders
and saved models of that time are translated by :func:`upgrade_learner_arguments`). A learner uses of the
algorithm that hosts it only what :class:`~sb3_dora.learners.base.LearnerHost` names.
"""

from __future__ import annotations

import inspect
import warnings
from collections.abc import Mapping
from typing import Any

from sb3_dora.config import move_arguments
from sb3_dora.learners.base import (
    Batch,
    LearnerActor,
    LearnerHost,
    LearnerPolicy,
    OfflineLearner,
    actor_and_entropy_step,
)
from sb3_dora.learners.combo import COMBO
from sb3_dora.learners.cql import CQL, CQL_DEFAULTS
from sb3_dora.learners.edac import EDAC

#: learner name -> class
LEARNERS: dict[str, type[OfflineLearner]] = {CQL.name: CQL, EDAC.name: EDAC, COMBO.name: COMBO}
#: The learner DORA trains with when ``learner`` is not given.
DEFAULT_LEARNER = CQL.name
#: DORA's former own arguments that are CQL's hyperparameters now (in ``learner_kwargs`` of ``cql`` and ``combo``).
MOVED_LEARNER_ARGUMENTS: tuple[str, ...] = tuple(CQL_DEFAULTS)


def learner_parameters(name: str) -> list[str]:
    """:return: the hyperparameters that learner ``name`` takes: the keys its ``learner_kwargs`` may hold.

    :raises ValueError: for an unknown learner, naming the known ones
    """
    if name not in LEARNERS:
        raise ValueError(f"Unknown learner {name!r}: use one of {', '.join(LEARNERS)}.")
    parameters = inspect.signature(LEARNERS[name].__init__).parameters
    return [p for p in parameters if p not in ("self", "args", "kwargs")]


def make_learner(name: str, kwargs: dict[str, Any] | None = None) -> OfflineLearner:
    """The learner ``DORA(learner=name, learner_kwargs=kwargs)`` trains with.

    :raises ValueError: for an unknown learner or hyperparameters it does not take, naming the allowed ones
    """
    allowed, kwargs = learner_parameters(name), dict(kwargs or {})
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        takes = f"it takes {', '.join(allowed)}" if allowed else "it takes none"
        raise ValueError(f"Learner {name!r} got unknown learner_kwargs {unknown}: {takes}.")
    return LEARNERS[name](**kwargs)


def upgrade_learner_arguments(
    kwargs: Mapping[str, Any], *, learner: str | None = None, warn: bool = True, stacklevel: int = 1
) -> dict[str, Any]:
    """DORA keyword arguments of before CQL's hyperparameters moved into ``learner_kwargs``, in today's form.

    A config entry, a run folder's ``run.json`` settings or a saved model of that time holds ``cql_weight``,
    ``cql_temperature``, ``cql_n_actions`` and ``authors_cql_logsumexp`` among DORA's own arguments. Each moves
    into ``learner_kwargs`` where the learner takes it (``cql``, ``combo``); for a learner that does not (``edac``)
    it had no effect, and it is dropped. Arguments of today's form come back unchanged (as a new dict).

    :param kwargs: DORA's keyword arguments (or a part of them: one layer of a config)
    :param learner: the learner they are for, when ``kwargs`` does not name it (a method's entries over the run's
        shared ones); default ``kwargs["learner"]``, else ``cql``
    :param warn: emit a ``DeprecationWarning`` naming what moved (off for a saved model, translated silently)
    :param stacklevel: the warning's, counted from the caller of this function (1: the line that calls it)
    :return: the arguments with no former key at the top level
    :raises ValueError: when a former key and ``learner_kwargs`` both hold it with different values (which one
        was meant cannot be told), or for an unknown learner
    """
    upgraded = dict(kwargs)
    moved = {key: upgraded.pop(key) for key in MOVED_LEARNER_ARGUMENTS if key in upgraded}
    if not moved:
        return upgraded
    name = learner or upgraded.get("learner") or DEFAULT_LEARNER
    takes = set(learner_parameters(name))
    learner_kwargs = dict(upgraded.get("learner_kwargs") or {})
    kept = {key: value for key, value in moved.items() if key in takes}
    move_arguments(
        kept,
        learner_kwargs,
        lambda key, value, today: (
            f"DORA got {key}={value!r} and learner_kwargs {key}={today!r}: {key} is a "
            f"hyperparameter of learner {name!r} now, set in learner_kwargs only; remove the top-level {key}."
        ),
    )
    if kept:
        upgraded["learner_kwargs"] = learner_kwargs
    if warn:
        dropped = sorted(set(moved) - set(kept))
        notes = []
        if kept:
            notes.append(f"moved into learner_kwargs: {', '.join(f'{k}={v!r}' for k, v in kept.items())}")
        if dropped:
            notes.append(f"dropped, as learner {name!r} does not take (and never used) them: {', '.join(dropped)}")
        warnings.warn(
            f"DORA({', '.join(f'{k}=...' for k in moved)}) is deprecated: CQL's hyperparameters are learner_kwargs "
            f"now ({'; '.join(notes)}); give them as learner_kwargs=dict(...) (in a YAML config: under "
            "learner_kwargs:).",
            DeprecationWarning,
            stacklevel=stacklevel + 1,
        )
    return upgraded


def inherited_learner_kwargs(shared: Mapping[str, Any], learner: str) -> dict[str, Any]:
    """The part of a run's shared ``learner_kwargs`` that a method naming ``learner`` takes over.

    A config's shared settings (an env's entry, a preset's ``dora:``) write ``learner_kwargs`` for the shared
    ``learner`` (default ``cql``: ``cql_n_actions``, say). A method that names the same learner takes them all; a
    method that names another takes those its learner also has (COMBO: CQL's four), and not those that only the
    shared learner has (EDAC takes none of CQL's), which are not an error of the method's. A key that neither
    learner takes stays, so that the method's learner refuses it by name (a typo is never dropped).

    :param shared: the run's shared DORA arguments (their ``learner`` and ``learner_kwargs``)
    :param learner: the learner of the method
    :return: a new dict
    :raises ValueError: for an unknown learner
    """
    own = dict(shared.get("learner_kwargs") or {})
    shared_learner = shared.get("learner") or DEFAULT_LEARNER
    if learner == shared_learner:
        return own
    others, mine = set(learner_parameters(shared_learner)), set(learner_parameters(learner))
    return {key: value for key, value in own.items() if key in mine or key not in others}


__all__ = [
    "COMBO",
    "CQL",
    "DEFAULT_LEARNER",
    "EDAC",
    "LEARNERS",
    "MOVED_LEARNER_ARGUMENTS",
    "Batch",
    "LearnerActor",
    "LearnerHost",
    "LearnerPolicy",
    "OfflineLearner",
    "actor_and_entropy_step",
    "inherited_learner_kwargs",
    "learner_parameters",
    "make_learner",
    "upgrade_learner_arguments",
]
