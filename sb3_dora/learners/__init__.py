"""DORA's offline learners: the RL stage on z-labelled transitions (``DORA(learner=..., learner_kwargs=...)``).

- ``cql``: contextual CQL(H), the paper's learner (:mod:`sb3_dora.learners.cql`);
- ``edac``: SAC-N with the ensemble-gradient diversity penalty (:mod:`sb3_dora.learners.edac`);
- ``combo``: CQL on real and z-conditioned model rollouts (:mod:`sb3_dora.learners.combo`).
"""

from __future__ import annotations

import inspect
from typing import Any

from sb3_dora.learners.base import Batch, OfflineLearner, actor_and_entropy_step
from sb3_dora.learners.combo import COMBO
from sb3_dora.learners.cql import CQL
from sb3_dora.learners.edac import EDAC

#: learner name -> class
LEARNERS: dict[str, type[OfflineLearner]] = {CQL.name: CQL, EDAC.name: EDAC, COMBO.name: COMBO}


def make_learner(name: str, kwargs: dict[str, Any] | None = None) -> OfflineLearner:
    """The learner ``DORA(learner=name, learner_kwargs=kwargs)`` trains with.

    :raises ValueError: for an unknown learner or hyperparameters it does not take, naming the allowed ones
    """
    if name not in LEARNERS:
        raise ValueError(f"Unknown learner {name!r}: use one of {', '.join(LEARNERS)}.")
    cls, kwargs = LEARNERS[name], dict(kwargs or {})
    allowed = [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "args", "kwargs")]
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        takes = f"it takes {', '.join(allowed)}" if allowed else "it takes none"
        own = " (CQL's hyperparameters are DORA's own cql_* arguments)" if name == "cql" else ""
        raise ValueError(f"Learner {name!r} got unknown learner_kwargs {unknown}: {takes}{own}.")
    return cls(**kwargs)


__all__ = ["COMBO", "CQL", "EDAC", "LEARNERS", "Batch", "OfflineLearner", "actor_and_entropy_step", "make_learner"]
