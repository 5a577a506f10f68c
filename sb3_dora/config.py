"""rl-zoo-style YAML configs (``zoo_configs/*.yml``): hyperparameters keyed by env id.

The configs ship inside the package (``sb3_dora.zoo_configs``, built from the repository's top-level
``zoo_configs/``), so an installed sb3-dora finds them without a checkout; any other file can be passed instead.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path
from typing import Any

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


def load_hyperparams(env_id: str, config: str | os.PathLike) -> dict[str, Any]:
    """Read one env id's entry of an rl-zoo-style YAML file.

    :param env_id: the key, e.g. ``"DoraCheetahGravity-v0"`` (a ``module:`` prefix is ignored)
    :param config: the YAML file
    :return: a fresh dict of that entry's hyperparameters
    :raises ValueError: if the file is missing, is not a mapping of env ids, or lacks ``env_id``
    """
    path = Path(config)
    if not path.is_file():
        raise ValueError(f"Config file {path} does not exist.")
    with open(path) as f:
        content = yaml.safe_load(f)
    if not isinstance(content, dict):
        raise ValueError(f"{path} is not an rl-zoo config: expected a mapping of env ids to hyperparameters.")
    key = env_id.split(":", 1)[-1]
    if key not in content:
        known = ", ".join(k for k in content if not str(k).startswith("."))
        raise ValueError(f"{path} has no entry for {key!r}; it configures: {known}.")
    return dict(content[key])
