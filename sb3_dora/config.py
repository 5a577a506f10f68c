"""rl-zoo-style YAML configs (``zoo_configs/*.yml``): hyperparameters keyed by env id.

The configs ship inside the package (``sb3_dora.zoo_configs``, built from the repository's top-level
``zoo_configs/``), so an installed sb3-dora finds them without a checkout; any other file can be passed instead.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml


def default_config_path(name: str) -> Path:
    """The packaged config file ``zoo_configs/<name>.yml``.

    :param name: the file's stem, e.g. ``"sac"``
    :return: its path
    """
    try:
        return Path(str(resources.files("sb3_dora.zoo_configs").joinpath(f"{name}.yml")))
    except ModuleNotFoundError:
        # Running from a checkout (the repository's sb3_dora/ shadows the installed package): use its copy.
        return Path(__file__).resolve().parents[1] / "zoo_configs" / f"{name}.yml"


#: What a name from a config may be (a method, a variant, an experiment): it becomes a folder or file name in a run
#: folder, so it may not hold a path separator or start with a dot.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]*")


def check_name(name: object, what: str, where: str | os.PathLike) -> str:
    """Refuse a config's name that would not stay inside the run folder as a file or folder name.

    :param name: the name
    :param what: what it names (``"method"``, ``"variant"``, ``"experiment"``)
    :param where: the file it comes from, for the message
    :return: the name
    :raises ValueError: for a name with a path separator, a leading dot or other characters
    """
    if not isinstance(name, str) or _NAME.fullmatch(name) is None:
        raise ValueError(
            f"{where}: the {what} name {name!r} cannot be a folder name of a run (it becomes models/NAME/, "
            "eval/NAME/, ...): use letters, digits, '.', '_', '+' and '-', starting with a letter or digit."
        )
    return name


def path_inside(out: str | os.PathLike, *parts: str) -> Path:
    """``out / parts``, refused unless it lies inside ``out`` once resolved: every path a run writes is made here,
    so that no name from a config (``..``, an absolute path) and no symbolic link in the run folder takes a write
    outside it.

    :param out: the run folder
    :param parts: the path's parts below it
    :return: the path (as given, not resolved)
    :raises ValueError: naming the path and where it leads, if that is outside ``out``
    """
    path = Path(out).joinpath(*parts)
    base, resolved = Path(out).resolve(), path.resolve()
    if not resolved.is_relative_to(base):
        raise ValueError(
            f"{path} leads to {resolved}, outside the run folder {base} (through '..', an absolute name or a "
            "symbolic link): a run writes only inside its folder; rename the entry or remove the link."
        )
    return path


def read_yaml_mapping(path: str | os.PathLike, what: str = "config") -> dict[str, Any]:
    """Read a YAML file that must hold a mapping (an empty file is an empty one).

    :param path: the file
    :param what: what the file is, for the messages (``"config"``, ``"experiments file"``)
    :return: its content
    :raises ValueError: naming the file when it is missing, is not valid YAML (with the line and the problem), or
        holds something else than a mapping
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"The {what} {path} does not exist: check the path (--config / --experiments).")
    try:
        with open(path) as f:
            content = yaml.safe_load(f)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(error, "problem", None) or str(error).splitlines()[0]
        raise ValueError(
            f"The {what} {path} is not valid YAML{where}: {problem}. Fix the file and run again."
        ) from None
    except UnicodeDecodeError:
        raise ValueError(f"The {what} {path} is not a text file: pass a YAML file.") from None
    if content is None:
        return {}
    if not isinstance(content, dict):
        raise ValueError(
            f"The {what} {path} holds a {type(content).__name__}, not a mapping: its top level must be keys "
            "such as env ids, presets:, methods:, experiments:."
        )
    return content


def load_hyperparams(env_id: str, config: str | os.PathLike) -> dict[str, Any]:
    """Read one env id's entry of an rl-zoo-style YAML file.

    :param env_id: the key, e.g. ``"DoraCheetahGravity-v0"`` (a ``module:`` prefix is ignored)
    :param config: the YAML file
    :return: a fresh dict of that entry's hyperparameters
    :raises ValueError: if the file is missing, is not a mapping of env ids, or lacks ``env_id``
    """
    path = Path(config)
    content = read_yaml_mapping(path)
    key = env_id.split(":", 1)[-1]
    if key not in content:
        known = ", ".join(k for k in content if not str(k).startswith("."))
        raise ValueError(f"{path} has no entry for {key!r}; it configures: {known}.")
    if not isinstance(content[key], dict):
        raise ValueError(f"{path}: the entry of {key!r} must be a mapping of hyperparameters, got {content[key]!r}.")
    return dict(content[key])


def check_number(
    label: str, name: str, value: Any, low: float, closed: bool, high: float = math.inf, integer: bool = False
) -> None:
    """Refuse a hyperparameter outside its range, before anything is built.

    :param label: how the message names the argument and its value (``"DORA(batch_size=0)"``)
    :param name: the argument's name
    :param value: its value: a finite number (no bool), an integer when ``integer``
    :param low: the lower bound, included when ``closed``
    :param high: the upper bound (included)
    :raises ValueError: naming the argument, its value and the range it must lie in
    """
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    ok = ok and math.isfinite(float(value)) and (float(value).is_integer() or not integer)
    ok = ok and (value >= low if closed else value > low) and value <= high
    if not ok:
        kind = "an integer" if integer else "a number"
        bounds = f"{'>=' if closed else '>'} {low:g}" + ("" if high == math.inf else f" and <= {high:g}")
        raise ValueError(f"{label}: {name} must be {kind} {bounds}.")


def move_arguments(moved: Mapping[str, Any], into: dict[str, Any], clash: Callable[[str, Any, Any], str]) -> None:
    """Put arguments of an earlier form in their place of today (the upgrades of old configs, run folders and
    saved models), refusing one that today's place holds with another value: which of the two was meant cannot
    be told.

    :param moved: today's name -> the value the earlier form gave
    :param into: today's place, changed in place
    :param clash: the refusal's message for (name, the earlier form's value, today's value)
    :raises ValueError: with that message, at the first clash
    """
    for key, value in moved.items():
        if key in into and into[key] != value:
            raise ValueError(clash(key, value, into[key]))
        into[key] = value
