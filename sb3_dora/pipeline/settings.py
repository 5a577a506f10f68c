"""A run's settings, resolved once from the config: the env's entry, a preset's replacements, the method
registry (with ``per_env`` and a preset's ``method_overrides``) and the command line's choices; every key is
checked here, before any work. The studies' config (``experiments.yml``) is read here too.

Why one module of this length: every key a preset, a method or a study may hold is checked here, before any
work, with a message that names the fix; split by section, the checks would be spread over the stages.
"""

from __future__ import annotations

import copy
import importlib.util
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sb3_dora.config import check_name, default_config_path, load_hyperparams, read_yaml_mapping
from sb3_dora.data.storage import BEHAVIOUR_DESIGNS
from sb3_dora.pipeline.run_settings import DEFAULT_CHECKPOINT, RunSettings, thaw


def load_presets(config: str | os.PathLike | None = None) -> dict[str, dict[str, Any]]:
    """The named presets of a DORA config.

    :param config: a dora.yml, default the packaged ``zoo_configs/dora.yml``
    :return: preset name -> its settings
    """
    path = Path(config) if config is not None else default_config_path("dora")
    return _section(path, "presets", {})


def load_methods(config: str | os.PathLike | None = None) -> dict[str, dict[str, Any]]:
    """The method registry of a DORA config (its ``methods:`` section).

    :param config: a dora.yml, default the packaged ``zoo_configs/dora.yml``
    :return: method name -> the DORA constructor entries that define it
    """
    path = Path(config) if config is not None else default_config_path("dora")
    methods = _section(path, "methods", {"dora": {}})
    for name, entries in methods.items():
        check_name(name, "method", path)
        if entries is not None and not isinstance(entries, dict):
            raise ValueError(f"{path}: method {name!r} must be a mapping of DORA's arguments, got {entries!r}.")
    return {name: dict(entries or {}) for name, entries in methods.items()}


def _section(path: Path, key: str, default: dict[str, Any]) -> dict[str, Any]:
    """:return: a top-level mapping of a DORA config (``default`` when it has none). :raises ValueError: when the
    file is not a YAML mapping or the section is not one."""
    section = read_yaml_mapping(path).get(key) or default
    if not isinstance(section, dict):
        raise ValueError(f"{path}: {key}: must be a mapping of names to entries, got a {type(section).__name__}.")
    return dict(section)


def merge(base: Mapping[str, Any], replacements: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``replacements``, nested mappings merged key by key (``policy_kwargs`` keeps its ``net_arch``
    when a method sets its encoder class), anything else replaced.

    :return: a new dict of fresh dicts and lists (:func:`~sb3_dora.pipeline.run_settings.thaw`), whatever the
        inputs (frozen settings among them)
    """
    merged = thaw(base)
    for key, value in replacements.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), dict):
            merged[key] = merge(merged[key], value)
        else:
            merged[key] = thaw(value)
    return merged


def resolve_methods(
    chosen: Sequence[str] | Mapping[str, Any], registry: Mapping[str, Mapping[str, Any]], where: str
) -> dict[str, dict[str, Any]]:
    """The registry entries of the chosen methods, with a preset's own replacements for each.

    :param chosen: method names, or a mapping of method name to replacements of its entries
    :param registry: from :func:`load_methods`
    :param where: what chose them, for the error message
    :return: method name -> its entries, in the chosen order
    :raises ValueError: for a method the registry does not define, or no method at all
    """
    chosen = dict(chosen) if isinstance(chosen, Mapping) else {name: {} for name in chosen}
    if not chosen:
        raise ValueError(f"{where} names no method: give at least one of {', '.join(registry)}.")
    unknown = [name for name in chosen if name not in registry]
    if unknown:
        raise ValueError(
            f"{where}: unknown method(s) {', '.join(unknown)}; the registry defines {', '.join(registry)}."
        )
    return {name: merge(registry[name], replacements or {}) for name, replacements in chosen.items()}


#: The algorithms a method of the registry may name (``algorithm:``, default ``dora``).
ALGORITHMS = ("dora", "promptdt")


#: The run's ``dora`` settings that an algorithm other than DORA takes too (the others are DORA's own).
SHARED_SETTINGS = ("device", "precision", "verbose")


def method_settings(settings: RunSettings, method: str) -> dict[str, Any]:
    """The constructor arguments of one method of a run: for DORA's methods, the run's ``dora`` with the method's
    entries, and the method's ``per_env`` entries for the run's env (EDAC's ensemble size differs between
    families); a method of another ``algorithm`` (Prompt-DT) gets its own entries and the run's
    :data:`SHARED_SETTINGS` only.

    :return: the keyword arguments (fresh dicts and lists, the caller's to change), without ``algorithm`` (see
        :func:`method_algorithm`); an ``n_timesteps`` among them is the method's own training budget
        (Prompt-DT's), replacing the run's
    :raises ValueError: if the run has no such method
    """
    if method not in settings.methods:
        raise ValueError(f"The run has no method {method!r}; its methods are {', '.join(settings.methods)}.")
    entries = thaw(settings.methods[method])
    entries.pop("data", None)  # which data it trains on: method_data
    per_env = entries.pop("per_env", None) or {}
    algorithm = entries.pop("algorithm", "dora")
    if algorithm != "dora":
        base = {k: settings.dora[k] for k in SHARED_SETTINGS if k in settings.dora}
        return merge(merge(base, entries), per_env.get(settings.env_id) or {})
    from sb3_dora.dora.dora import upgrade_dora_arguments
    from sb3_dora.learners import DEFAULT_LEARNER, inherited_learner_kwargs

    base, own = thaw(settings.dora), merge(entries, per_env.get(settings.env_id) or {})
    kwargs = merge(base, own)
    # The run's learner_kwargs are written for its own learner (CQL's): a method that names another learner takes
    # of them those its learner has (COMBO CQL's, EDAC none), then its own entries.
    learner_kwargs = merge(
        inherited_learner_kwargs(base, kwargs.get("learner", DEFAULT_LEARNER)), own.get("learner_kwargs") or {}
    )
    if learner_kwargs or "learner_kwargs" in kwargs:
        kwargs["learner_kwargs"] = learner_kwargs
    # A run folder or config of an earlier form (CQL's hyperparameters among DORA's own): today's arguments.
    return upgrade_dora_arguments(kwargs, warn=False)


#: The keys of a method's ``data:`` entry (a study's part of the collected data, :func:`training_data`).
DATA_KEYS = ("fraction", "mode", "seed", "tasks")


def method_data(settings: RunSettings, method: str) -> dict[str, Any] | None:
    """
    :return: the ``data:`` entry of one method of a run (``fraction``, ``mode``, ``seed``, ``tasks``: see
        :meth:`~sb3_dora.data.MultiTaskDataset.subset`), or None when it trains on all the run's data
    """
    return thaw(settings.methods[method].get("data")) or None


def method_algorithm(settings: RunSettings, method: str) -> type:
    """:return: the algorithm class of one method of a run (:class:`~sb3_dora.DORA` unless it names another).

    :raises ValueError: for an unknown algorithm
    """
    from sb3_dora import DORA, PromptDT

    name = settings.methods.get(method, {}).get("algorithm", "dora")
    if name not in ALGORITHMS:
        raise ValueError(f"Method {method!r} names unknown algorithm {name!r}: use one of {', '.join(ALGORITHMS)}.")
    return {"dora": DORA, "promptdt": PromptDT}[name]


def check_device(device: str) -> str:
    """A training device as a run's settings hold it: ``auto`` (SB3's: a GPU when there is one) or a torch device
    (``cpu``, ``cuda``, ``cuda:1``).

    :return: ``device``
    :raises ValueError: for anything else
    """
    import torch

    if device != "auto":
        try:
            torch.device(device)
        except RuntimeError as error:
            raise ValueError(f"Unknown device {device!r}: use auto, cpu, cuda or cuda:N.") from error
    return device


def check_device_here(device: str | None) -> None:
    """Refuse, before any work, a GPU device on a machine that has none (or fewer): the run's trainings would
    fail only after the collection.

    :param device: a device of :func:`check_device`, or None
    :raises ValueError: naming the device and the GPUs there are
    """
    import torch

    if device is None or not device.startswith("cuda"):
        return
    index, count = torch.device(device).index or 0, torch.cuda.device_count() if torch.cuda.is_available() else 0
    if index >= count:
        raise ValueError(
            f"--device {device}: this machine has {count} CUDA GPU(s); use --device cpu or auto here, or "
            "--backend ray with a cluster that has GPUs."
        )


def resolve_settings(
    *,
    env_id: str | None = None,
    preset: str,
    seeds: Sequence[int] | None = None,
    config: str | os.PathLike | None = None,
    methods: Sequence[str] | None = None,
    precision: str | None = None,
    device: str | None = None,
) -> RunSettings:
    """The settings of a run, resolved once: the env's DORA entry with the preset's replacements, and the methods
    it runs (the registry's entries with ``per_env``, the preset's ``methods`` and ``method_overrides``).

    :param env_id: the family id, or None for the preset's ``env``
    :param preset: a preset name of the config (``quickstart``, ``cpu``, ``paper``, ...)
    :param seeds: training seeds, default the preset's
    :param config: a dora.yml, default the packaged one
    :param methods: names of the config's method registry, default the preset's ``methods`` (or ``dora``)
    :param precision: ``"float32"`` or ``"bfloat16"`` for every training (default the config's)
    :param device: the trainings' device (:func:`check_device`; default the config's, ``auto``); a method whose
        device is a GPU asks a Ray backend for one
    :return: the settings, frozen
    :raises ValueError: for an unknown preset or method, a preset without env and no env given, or unknown keys
    """
    config_path = Path(config) if config is not None else default_config_path("dora")
    presets = load_presets(config_path)
    if preset not in presets:
        raise ValueError(f"Unknown preset {preset!r}: {config_path} defines {', '.join(presets) or 'none'}.")
    chosen = copy.deepcopy(presets[preset])
    keys = {"env", "seeds", "methods", "method_overrides", "collect", "dora", "evaluate", "checkpoint", "curve"}
    unknown = sorted(set(chosen) - keys)
    if unknown:
        raise ValueError(f"Preset {preset!r} has unknown keys {unknown}: use {', '.join(sorted(keys))}.")
    checkpoint = {**DEFAULT_CHECKPOINT, **(chosen.get("checkpoint") or {})}
    unknown = sorted(set(checkpoint) - set(DEFAULT_CHECKPOINT))
    if unknown:
        raise ValueError(f"Preset {preset!r}: unknown checkpoint keys {unknown}; use every_steps, every_minutes.")
    for key, value in checkpoint.items():
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0):
            raise ValueError(f"Preset {preset!r}: checkpoint {key} must be a positive number or null, got {value!r}.")
    env_id = env_id or chosen.get("env")
    if env_id is None:
        raise ValueError(f"Preset {preset!r} names no env: pass --env, e.g. --env DoraCheetahGravity-v0.")
    dora = merge(load_hyperparams(env_id, config_path), chosen.get("dora") or {})
    if precision is not None:
        dora["precision"] = precision
    if device is not None:
        dora["device"] = check_device(device)
    n_timesteps = int(float(dora.pop("n_timesteps")))
    dora.pop("dataset", None)  # the run's own data folder replaces it
    collect = dict(chosen.get("collect") or {})
    unknown = sorted(set(collect) - {"tasks", "transitions", "sac", "design", "shared_runs"})
    if unknown:
        raise ValueError(
            f"Preset {preset!r}: unknown collect keys {unknown}; use tasks, transitions, sac, design, shared_runs."
        )
    runs = collect.get("shared_runs", 1)
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ValueError(f"Preset {preset!r}: collect shared_runs must be an integer >= 1, got {runs!r}.")
    if runs != 1 and collect.get("design") != "shared":
        raise ValueError(f"Preset {preset!r}: collect shared_runs {runs} needs design: shared.")
    if collect.get("transitions") is not None and runs > int(collect["transitions"]):
        raise ValueError(
            f"Preset {preset!r}: collect shared_runs {runs} is more than its {collect['transitions']} "
            "transitions per task: use fewer."
        )
    if collect.get("sac") is not None:  # SAC's keys, checked before the run folder is made
        from sb3_dora.data.collect import sac_hyperparams

        try:
            sac_hyperparams(merge(load_hyperparams(env_id, default_config_path("sac")), collect["sac"]))
        except ValueError as error:
            raise ValueError(f"Preset {preset!r}: collect: sac: {error}") from None
    if collect.get("design", BEHAVIOUR_DESIGNS[0]) not in BEHAVIOUR_DESIGNS:
        raise ValueError(
            f"Preset {preset!r}: unknown behaviour design {collect['design']!r}; use one of "
            f"{', '.join(BEHAVIOUR_DESIGNS)}."
        )
    curve = _curve_settings(preset, chosen.get("curve"))
    evaluate = _evaluate_settings(preset, chosen.get("evaluate"))
    seeds = list(seeds if seeds is not None else chosen.get("seeds", [0]))
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds):
        raise ValueError(f"Preset {preset!r}: seeds must be a non-empty list of integers >= 0, got {seeds!r}.")
    registry = load_methods(config_path)
    if methods is not None:
        preset_methods = chosen.get("methods")
        own = preset_methods if isinstance(preset_methods, dict) else {}
        resolved = resolve_methods({m: own.get(m) or {} for m in methods}, registry, "--methods")
    else:
        resolved = resolve_methods(chosen.get("methods") or ["dora"], registry, f"Preset {preset!r}")
    overrides = chosen.get("method_overrides") or {}
    unknown = sorted(set(overrides) - set(registry))
    if unknown:
        raise ValueError(f"Preset {preset!r}: method_overrides names unknown method(s) {', '.join(unknown)}.")
    resolved = {name: merge(entries, overrides.get(name) or {}) for name, entries in resolved.items()}
    settings = RunSettings(
        env_id=env_id,
        preset=preset,
        seeds=tuple(seeds),
        methods=resolved,
        checkpoint=checkpoint,
        collect=collect,
        dora=dora,
        n_timesteps=n_timesteps,
        evaluate=evaluate,
        curve=curve,
    )
    for method in resolved:
        check_method_arguments(settings, method, f"Preset {preset!r}, method {method!r}")
    return settings


def _evaluate_settings(preset: str, evaluate: dict[str, Any] | None) -> dict[str, Any]:
    """A preset's ``evaluate:`` with its defaults, its keys and protocols checked."""
    from sb3_dora.evaluation import PROTOCOLS

    evaluate = {"protocols": ["iid", "ood", "ns50"], "n_episodes": 1, **(evaluate or {})}
    unknown = sorted(set(evaluate) - {"protocols", "n_episodes", "max_episode_steps"})
    if unknown:
        raise ValueError(
            f"Preset {preset!r}: unknown evaluate keys {unknown}; use protocols, n_episodes, max_episode_steps."
        )
    protocols = evaluate["protocols"]
    if not isinstance(protocols, list) or not protocols or any(p not in PROTOCOLS for p in protocols):
        raise ValueError(
            f"Preset {preset!r}: evaluate protocols must be a list of {', '.join(PROTOCOLS)}, got {protocols!r}."
        )
    for key in ("n_episodes", "max_episode_steps"):
        n = evaluate.get(key)
        if key == "max_episode_steps" and n is None:  # left out or null: the env's own limit
            continue
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"Preset {preset!r}: evaluate {key} must be a positive integer, got {n!r}.")
    return evaluate


def check_method_arguments(settings: RunSettings, method: str, where: str) -> None:
    """Refuse, before any work, an entry that is not an argument of the method's algorithm (a typo in a config
    would otherwise surface as a TypeError once its training starts, or never, for an entry popped on the way).

    :raises ValueError: naming the entries, the closest known names and the algorithm
    """
    import difflib
    import inspect

    algorithm = method_algorithm(settings, method)
    known = set(inspect.signature(algorithm.__init__).parameters) - {"self", "dataset", "env"} | {"n_timesteps"}
    unknown = sorted(set(method_settings(settings, method)) - known)
    if unknown:
        hints = []
        for key in unknown:
            close = difflib.get_close_matches(key, known, n=2)
            hints.append(f"{key} (did you mean {', '.join(close)}?)" if close else key)
        raise ValueError(
            f"{where}: {', '.join(hints)} "
            f"{'is not an argument' if len(unknown) == 1 else 'are not arguments'} of {algorithm.__name__}; see "
            f"help({algorithm.__name__}) for its arguments."
        )


#: Keys of a preset's ``curve:`` and their defaults (``eval_every_steps`` has none).
CURVE_DEFAULTS = {"protocols": ["iid"], "n_episodes": 1}


def _curve_settings(preset: str, curve: dict[str, Any] | None) -> dict[str, Any] | None:
    """A preset's learning-curve settings, checked, with their defaults (None when it asks for no curve)."""
    from sb3_dora.curves import check_curve_settings

    if curve is None:
        return None
    unknown = sorted(set(curve) - {"eval_every_steps", *CURVE_DEFAULTS})
    if unknown:
        raise ValueError(
            f"Preset {preset!r}: unknown curve keys {unknown}; use eval_every_steps, protocols, n_episodes."
        )
    curve = {**CURVE_DEFAULTS, **curve}
    try:
        check_curve_settings(curve.get("eval_every_steps"), curve["protocols"], curve["n_episodes"])
    except ValueError as error:
        raise ValueError(f"Preset {preset!r}: curve: {error}") from None
    return curve


#: The optional packages the report needs: import name -> (what needs it, the extra that installs it).
REPORT_PACKAGES = {
    "rliable": ("the interquartile means", "eval"),
    "matplotlib": ("the figures", "plots"),
    "sklearn": ("the t-SNE of Fig. 3 for a z of more than 2 dimensions", "plots"),
}


def check_report_requirements(settings: RunSettings) -> None:
    """Fail before any work when the report stage would fail for a missing optional package.

    :param settings: the run's settings (scikit-learn is needed only when a method's z has more than 2 dimensions)
    :raises ValueError: naming the missing packages, what needs them and the pip command that installs them
    """
    wide = any(method_settings(settings, m).get("latent_dim", 2) > 2 for m in settings.methods)
    missing = [
        (name, why, extra)
        for name, (why, extra) in REPORT_PACKAGES.items()
        if (name != "sklearn" or wide) and importlib.util.find_spec(name) is None
    ]
    if missing:
        extras = ",".join(sorted({extra for _, _, extra in missing}))
        needs = "; ".join(f"{name} for {why}" for name, why, _ in missing)
        raise ValueError(
            f'The report needs packages that are not installed ({needs}): pip install "sb3-dora[{extras}]"'
        )


#: Keys of an experiment in ``experiments.yml``.
EXPERIMENT_KEYS = {"title", "source", "claim", "protocols", "variants", "requires", "figure", "paper"}


#: Keys of a variant.
VARIANT_KEYS = {"method", "settings", "data"}


#: Keys of a variant's ``data:`` (``n_tasks`` becomes ``tasks`` when the experiment is resolved).
VARIANT_DATA_KEYS = {*DATA_KEYS, "n_tasks"}


#: The figures an experiment may draw.
FIGURE_KINDS = ("curve", "bars", "latent")


def _read(path: str | os.PathLike | None) -> tuple[Path, dict[str, Any]]:
    path = Path(path) if path is not None else default_config_path("experiments")
    content = read_yaml_mapping(path, "experiments file")
    for key, what in (("experiments", "experiment"), ("variants", "variant")):
        if not isinstance(content.get(key) or {}, dict):
            raise ValueError(f"{path}: {key}: must be a mapping of names to entries.")
        for name in content.get(key) or {}:
            check_name(name, what, path)  # each becomes a file or folder of the run (NAME.md, models/VARIANT/)
    return path, content


def load_experiments(path: str | os.PathLike | None = None) -> dict[str, dict[str, Any]]:
    """The experiments of an experiments file.

    :param path: an experiments.yml, default the packaged ``zoo_configs/experiments.yml``
    :return: experiment name -> its entry (``title``, ``protocols``, ``variants``, ``paper``, ...)
    """
    return dict(_read(path)[1].get("experiments") or {})


def load_variants(path: str | os.PathLike | None = None) -> dict[str, dict[str, Any]]:
    """The named variants of an experiments file (a registry method not listed there is a variant as it is).

    :return: variant name -> ``method``, ``settings``, ``data``
    """
    return dict(_read(path)[1].get("variants") or {})
