"""The settings of a run as one typed, frozen value (:class:`RunSettings`), and its JSON form (``run.json``).

Frozen all the way down: its mappings are :class:`FrozenMapping` and its lists tuples, so that no stage can change
what another stage reads; a command that goes on with a run with other seeds or fewer methods makes a new value
(:meth:`RunSettings.replace`). :func:`thaw` gives plain, fresh dicts and lists back, for the constructors of the
algorithms and for JSON.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Iterator, Mapping
from typing import Any

from sb3_dora.checkpoint import CHECKPOINT_EVERY_MINUTES, CHECKPOINT_EVERY_STEPS

#: Checkpoint frequency of the trainings (a preset's ``checkpoint:`` and the command line replace it; not part
#: of a run's identity: changing it never refuses a run folder).
DEFAULT_CHECKPOINT = {"every_steps": CHECKPOINT_EVERY_STEPS, "every_minutes": CHECKPOINT_EVERY_MINUTES}


class FrozenMapping(Mapping):
    """A read-only mapping (hashable as long as its values are; it pickles, for the backends' jobs)."""

    __slots__ = ("_data",)

    def __init__(self, data: Mapping[str, Any] = ()) -> None:
        object.__setattr__(self, "_data", dict(data))

    def __getitem__(self, key: str) -> Any:
        return self._data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"{type(self).__name__} is read-only: use thaw() for a dict to change")

    def __hash__(self) -> int:
        return hash(frozenset(self._data.items()))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._data!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        return type(self), (self._data,)


def freeze(value: Any) -> Any:
    """:return: ``value`` with every mapping made a :class:`FrozenMapping` and every list a tuple, recursively."""
    if isinstance(value, Mapping):
        return FrozenMapping({key: freeze(item) for key, item in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(freeze(item) for item in value)
    return value


def thaw(value: Any) -> Any:
    """
    :return: a fresh copy of ``value`` with every mapping a dict and every tuple or list a list, recursively
        (what YAML and JSON give, and what the algorithms' constructors take)
    """
    if isinstance(value, Mapping):
        return {key: thaw(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [thaw(item) for item in value]
    return copy.deepcopy(value)


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """The settings of a run, resolved once (:func:`~sb3_dora.pipeline.settings.resolve_settings`) or read from
    a run folder's ``run.json`` (:meth:`from_dict`).

    :param env_id: the family id
    :param preset: the preset it was resolved from
    :param seeds: the training seeds
    :param methods: method name -> its registry entries (with the preset's replacements)
    :param collect: the behaviour data: ``tasks``, ``transitions``, ``sac``, ``design``
    :param dora: the constructor arguments the methods share
    :param n_timesteps: the gradient steps of each training (a method may name its own)
    :param evaluate: ``protocols``, ``n_episodes``, ``max_episode_steps``
    :param checkpoint: ``every_steps`` and ``every_minutes`` of the trainings' checkpoints (not part of a run's
        identity; a run folder of before they were settings has the defaults)
    :param curve: the learning curves' ``eval_every_steps``, ``protocols`` and ``n_episodes``, or None for none
    """

    env_id: str
    preset: str
    seeds: tuple[int, ...]
    methods: Mapping[str, Mapping[str, Any]]
    collect: Mapping[str, Any]
    dora: Mapping[str, Any]
    n_timesteps: int
    evaluate: Mapping[str, Any]
    checkpoint: Mapping[str, Any] = dataclasses.field(default_factory=lambda: dict(DEFAULT_CHECKPOINT))
    curve: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            object.__setattr__(self, field.name, freeze(getattr(self, field.name)))

    def replace(self, **changes: Any) -> RunSettings:
        """:return: a copy with some fields changed (the changes are frozen too)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """
        :return: the JSON form, as ``run.json`` holds it (without ``curve`` when there is none, so that the run
            folders of settings without curves keep their identity)
        """
        data = {field.name: thaw(getattr(self, field.name)) for field in dataclasses.fields(self)}
        if data["curve"] is None:
            del data["curve"]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "the settings") -> RunSettings:
        """The settings of a JSON form (:meth:`to_dict`).

        :param data: the mapping
        :param where: what holds it, for the error message (a ``run.json``'s path)
        :raises ValueError: naming the keys that are missing or unknown
        """
        names = [field.name for field in dataclasses.fields(cls)]
        required = [
            field.name
            for field in dataclasses.fields(cls)
            if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING
        ]
        missing = [name for name in required if name not in data]
        unknown = sorted(set(data) - set(names))
        if missing or unknown:
            problems = ([f"it lacks {', '.join(missing)}"] if missing else []) + (
                [f"it has unknown keys {', '.join(unknown)}"] if unknown else []
            )
            raise ValueError(
                f"{where} are not a run's settings ({'; '.join(problems)}): restore them, or start the run again "
                "in another folder."
            )
        return cls(**{name: data[name] for name in names if name in data})
