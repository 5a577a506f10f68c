"""The one-command pipeline (``sb3-dora run``): collect, train, evaluate and report, each stage cached.

A run lives in one folder::

    DIR/run.json                          the resolved settings (a second run with other settings is refused)
    DIR/data/task_XX/                     the offline datasets (``sb3-dora collect``)
    DIR/models/METHOD/seed_S.zip          one trained model per method and seed (SB3 zip: ``DORA.load``, or
                                          ``PromptDT.load`` for promptdt)
    DIR/models/METHOD/seed_S.checkpoint.zip  an unfinished training's checkpoint (and ``.checkpoint.prev.zip``)
    DIR/logs/METHOD/seed_S/               training losses: progress.csv, and TensorBoard events if installed
    DIR/eval/METHOD/seed_S_episodes.csv   one row per evaluation episode
    DIR/eval/METHOD/seed_S_trace.csv      z at every evaluation step (the figures' and diagnostics' input)
    DIR/curves/METHOD/seed_S.csv          the learning curve, when the preset asks for one (``curve:``)
    DIR/results.csv                       every method's and seed's episodes, with normalised returns
    DIR/report.md                         the paper's table (a row per method), the diagnostics, the figures
    DIR/diagnostics.json                  the encoder diagnostics as numbers, per method and seed
    DIR/figures/*.png, *.csv              Fig. 3, 4 and 5 and the points they show

Every file is written under a temporary name and renamed when complete, so an interrupted run leaves only
finished stages, and the same command again goes on from there: finished datasets, models and evaluations are
reused, the report is rebuilt from them.

Settings come from ``zoo_configs/dora.yml``: the env's entry (the paper's hyperparameters) with a named preset's
replacements (``quickstart``, ``cpu``, ``paper``, ...), and, for each method the run compares, that method's
entries of the config's ``methods:`` registry (``dora``, ``dora-nodebias``, ``escp``, ``focal``, ``corro``,
``cql``, ``oracle``, ``dora-edac``, ``dora-combo``, ``promptdt``). Methods and seeds may be added to a run
folder; its other settings may not change. Where the jobs run is the backend's business (:mod:`sb3_dora.backends`).
The paper's studies (:mod:`sb3_dora.experiments`) are runs whose methods are variants of the registry's; a
method's ``data:`` entry makes it train on part of the run's data (:func:`training_data`).
"""

from __future__ import annotations

import copy
import importlib.util
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml
from stable_baselines3.common.logger import configure
from tqdm.auto import tqdm

from sb3_dora.atomic import written_atomically
from sb3_dora.backends import DEFAULT_THREADS, Backend, Job, Notify, SerialBackend, make_backend
from sb3_dora.checkpoint import CHECKPOINT_EVERY_MINUTES, CHECKPOINT_EVERY_STEPS
from sb3_dora.config import check_name, default_config_path, load_hyperparams, path_inside, read_yaml_mapping
from sb3_dora.data.storage import BEHAVIOUR_DESIGNS

RUN_FILE = "run.json"
#: Checkpoint frequency of the trainings (a preset's ``checkpoint:`` and the command line replace it; not part
#: of a run's identity: changing it never refuses a run folder).
DEFAULT_CHECKPOINT = {"every_steps": CHECKPOINT_EVERY_STEPS, "every_minutes": CHECKPOINT_EVERY_MINUTES}
#: SB3 logger outputs of the training stage: TensorBoard's only where it is installed (it is not a dependency).
LOG_FORMATS = ["csv", "tensorboard"] if importlib.util.find_spec("tensorboard") else ["csv"]


def _write_atomic(path: Path, text: str) -> Path:
    with written_atomically(path) as tmp:
        tmp.write_text(text)
    return path


def _write_csv(frame: pd.DataFrame, path: Path) -> Path:
    with written_atomically(path) as tmp:
        frame.to_csv(tmp, index=False)
    return path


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


def merge(base: dict[str, Any], replacements: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``replacements``, nested mappings merged key by key (``policy_kwargs`` keeps its ``net_arch``
    when a method sets its encoder class), anything else replaced.

    :return: a new dict
    """
    merged = copy.deepcopy(base)
    for key, value in replacements.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def resolve_methods(
    chosen: Sequence[str] | dict[str, Any], registry: dict[str, dict[str, Any]], where: str
) -> dict[str, dict[str, Any]]:
    """The registry entries of the chosen methods, with a preset's own replacements for each.

    :param chosen: method names, or a mapping of method name to replacements of its entries
    :param registry: from :func:`load_methods`
    :param where: what chose them, for the error message
    :return: method name -> its entries, in the chosen order
    :raises ValueError: for a method the registry does not define, or no method at all
    """
    chosen = dict(chosen) if isinstance(chosen, dict) else {name: {} for name in chosen}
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


def method_settings(settings: dict[str, Any], method: str) -> dict[str, Any]:
    """The constructor arguments of one method of a run: for DORA's methods, the run's ``dora`` with the method's
    entries, and the method's ``per_env`` entries for the run's env (EDAC's ensemble size differs between
    families); a method of another ``algorithm`` (Prompt-DT) gets its own entries and the run's
    :data:`SHARED_SETTINGS` only.

    :return: the keyword arguments, without ``algorithm`` (see :func:`method_algorithm`); an ``n_timesteps``
        among them is the method's own training budget (Prompt-DT's), replacing the run's
    :raises ValueError: if the run has no such method
    """
    if method not in settings["methods"]:
        raise ValueError(f"The run has no method {method!r}; its methods are {', '.join(settings['methods'])}.")
    entries = dict(settings["methods"][method])
    entries.pop("data", None)  # which data it trains on: method_data
    per_env = entries.pop("per_env", None) or {}
    algorithm = entries.pop("algorithm", "dora")
    base = (
        settings["dora"]
        if algorithm == "dora"
        else {k: settings["dora"][k] for k in SHARED_SETTINGS if k in settings["dora"]}
    )
    return merge(merge(base, entries), per_env.get(settings["env_id"]) or {})


#: The keys of a method's ``data:`` entry (a study's part of the collected data, :func:`training_data`).
DATA_KEYS = ("fraction", "mode", "seed", "tasks")


def method_data(settings: dict[str, Any], method: str) -> dict[str, Any] | None:
    """:return: the ``data:`` entry of one method of a run (``fraction``, ``mode``, ``seed``, ``tasks``: see
    :meth:`~sb3_dora.data.MultiTaskDataset.subset`), or None when it trains on all the run's data
    """
    return settings["methods"][method].get("data") or None


def training_data(out: Path, settings: dict[str, Any], method: str) -> Path | Any:
    """What one method of a run trains on: the run's data folder, or the part of it that the method's ``data:``
    entry names (:meth:`~sb3_dora.data.MultiTaskDataset.subset`, taken again at each training and resume from the
    same collected data, so a study never collects anything twice).

    :return: ``out/data``, or a :class:`~sb3_dora.data.MultiTaskDataset`
    """
    from sb3_dora.data.dataset import MultiTaskDataset

    spec = method_data(settings, method)
    if spec is None:
        return out / "data"
    unknown = sorted(set(spec) - set(DATA_KEYS))
    if unknown:
        raise ValueError(f"Method {method!r}: unknown data keys {unknown}; use {', '.join(DATA_KEYS)}.")
    return MultiTaskDataset.load(out / "data").subset(
        spec.get("tasks"), float(spec.get("fraction", 1.0)), spec.get("mode", "first"), int(spec.get("seed", 0))
    )


def method_algorithm(settings: dict[str, Any], method: str) -> type:
    """:return: the algorithm class of one method of a run (:class:`~sb3_dora.DORA` unless it names another).

    :raises ValueError: for an unknown algorithm
    """
    from sb3_dora import DORA, PromptDT

    name = settings["methods"].get(method, {}).get("algorithm", "dora")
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
    env_id: str | None,
    preset: str,
    seeds: Sequence[int] | None = None,
    config: str | os.PathLike | None = None,
    methods: Sequence[str] | None = None,
    precision: str | None = None,
    device: str | None = None,
) -> dict[str, Any]:
    """The settings of a run: the env's DORA entry with the preset's replacements, and the methods it runs.

    :param env_id: the family id, or None for the preset's ``env``
    :param preset: a preset name of the config (``quickstart``, ``cpu``, ``paper``, ...)
    :param seeds: training seeds, default the preset's
    :param config: a dora.yml, default the packaged one
    :param methods: names of the config's method registry, default the preset's ``methods`` (or ``dora``)
    :param precision: ``"float32"`` or ``"bfloat16"`` for every training (default the config's)
    :param device: the trainings' device (:func:`check_device`; default the config's, ``auto``); a method whose
        device is a GPU asks a Ray backend for one
    :return: ``env_id``, ``preset``, ``seeds``, ``methods`` (name -> registry entries), ``checkpoint``
        (``every_steps``, ``every_minutes`` of the trainings' checkpoints), ``collect`` (tasks,
        transitions, sac), ``dora`` (constructor arguments shared by the methods), ``n_timesteps`` (CQL steps),
        ``evaluate`` (protocols, n_episodes)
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
    unknown = sorted(set(collect) - {"tasks", "transitions", "sac", "design"})
    if unknown:
        raise ValueError(f"Preset {preset!r}: unknown collect keys {unknown}; use tasks, transitions, sac, design.")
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
    settings = {
        "env_id": env_id,
        "preset": preset,
        "seeds": seeds,
        "methods": resolved,
        "checkpoint": checkpoint,
        "collect": collect,
        "dora": dora,
        "n_timesteps": n_timesteps,
        "evaluate": evaluate,
    }
    if curve is not None:  # only then: the run folders of presets without curves keep their identity
        settings["curve"] = curve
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


def check_method_arguments(settings: dict[str, Any], method: str, where: str) -> None:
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


def check_report_requirements(settings: dict[str, Any]) -> None:
    """Fail before any work when the report stage would fail for a missing optional package.

    :param settings: the run's settings (scikit-learn is needed only when a method's z has more than 2 dimensions)
    :raises ValueError: naming the missing packages, what needs them and the pip command that installs them
    """
    wide = any(method_settings(settings, m).get("latent_dim", 2) > 2 for m in settings["methods"])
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


def prepare_run(out: str | os.PathLike, settings: dict[str, Any]) -> Path:
    """Create a run folder, or check that an existing one was made with the same settings (seeds may differ,
    methods may be added; a method already in the run must keep its entries).

    ``run.json`` keeps every method the folder has run, so that ``report`` can show them all.

    :param out: the run folder
    :param settings: from :func:`resolve_settings`
    :return: the folder
    :raises ValueError: if the folder holds a run with other settings
    """
    out = Path(out)
    run_file = out / RUN_FILE
    mine = json.loads(json.dumps(settings))
    methods = dict(mine["methods"])
    if run_file.is_file():
        previous = _read_run_file(run_file)
        previous.setdefault("methods", {})
        free = ("seeds", "methods", "checkpoint")  # may differ between runs of one folder
        shared = {k: v for k, v in mine.items() if k not in free}
        theirs = {k: v for k, v in previous.items() if k not in free}
        changed = sorted(k for k in set(shared) | set(theirs) if shared.get(k) != theirs.get(k))
        changed += [f"method {m}" for m in methods if m in previous["methods"] and previous["methods"][m] != methods[m]]
        if changed:
            raise ValueError(
                f"{out} holds a run with other settings (they differ in: {', '.join(changed)}); "
                "use another --out, or delete that folder to start over."
            )
        methods = {**previous["methods"], **methods}
    _write_atomic(run_file, json.dumps({**mine, "methods": methods}, indent=2))
    return out


def read_settings(out: str | os.PathLike) -> dict[str, Any]:
    """:return: the settings of an existing run folder. :raises ValueError: if it is not one."""
    run_file = Path(out) / RUN_FILE
    if not run_file.is_file():
        raise ValueError(f"{out} is not a run folder (no {RUN_FILE}): start one with `sb3-dora run --out {out}`.")
    return _read_run_file(run_file)


def _read_run_file(run_file: Path) -> dict[str, Any]:
    """:return: a run folder's settings. :raises ValueError: naming the file when it is damaged."""
    try:
        settings = json.loads(run_file.read_text())
    except (ValueError, UnicodeDecodeError) as error:
        raise ValueError(
            f"{run_file} is damaged ({error}): it is the run's settings; restore it, or delete the run folder "
            f"{run_file.parent} to start over."
        ) from None
    if not isinstance(settings, dict):
        raise ValueError(f"{run_file} is damaged (not a JSON object): restore it, or delete {run_file.parent}.")
    return settings


# ------------------------------------------------------------------------------------------------------ stages


def collect_stage(
    out: Path, settings: dict[str, Any], n_jobs: int = 1, progress_bar: bool = True, backend: Backend | None = None
) -> Path:
    """Stage 1: the behaviour data in ``out/data`` (finished tasks are kept and skipped; an unfinished task goes
    on from its checkpoint, written every 10,000 SAC steps or 10 minutes and on Ctrl-C or SIGTERM).

    :param n_jobs: tasks collected at once (without ``backend``: in local processes)
    :param backend: where the tasks run, default ``n_jobs`` local processes
    :return: the data folder
    """
    from sb3_dora.data.collect import collect

    spec = settings["collect"]
    collect(
        settings["env_id"],
        out / "data",
        design=spec.get("design", BEHAVIOUR_DESIGNS[0]),
        tasks=spec.get("tasks"),
        transitions=spec.get("transitions"),
        n_jobs=n_jobs,
        seed=0,
        overrides=spec.get("sac"),
        progress_bar=progress_bar,
        backend=backend,
    )
    return out / "data"


def model_path(out: Path, method: str, seed: int) -> Path:
    """:return: where the run keeps the model of one method and seed."""
    return path_inside(out, "models", method, f"seed_{seed}.zip")


def log_path(out: Path, method: str, seed: int) -> Path:
    """:return: the folder of one training's logs (``progress.csv``, TensorBoard events when installed)."""
    return path_inside(out, "logs", method, f"seed_{seed}")


def curve_path(out: Path, method: str, seed: int) -> Path:
    """:return: where the run keeps the learning curve of one method and seed (when its settings ask for one)."""
    return path_inside(out, "curves", method, f"seed_{seed}.csv")


def checkpoint_path(out: Path, method: str, seed: int) -> Path:
    """:return: where an unfinished training of one method and seed keeps its checkpoint (and ``.prev``)."""
    return path_inside(out, "models", method, f"seed_{seed}.checkpoint.zip")


def train_stage(
    out: Path,
    settings: dict[str, Any],
    method: str,
    seed: int,
    progress_bar: bool = True,
    checkpoint: dict[str, Any] | None = None,
    on_checkpoint: Callable[[Path], None] | None = None,
) -> Path:
    """Stage 2: train one method with one seed on ``out/data`` (skipped when that model exists).

    The training writes a checkpoint every ``checkpoint["every_steps"]`` gradient steps or
    ``checkpoint["every_minutes"]`` (default the settings', else :mod:`sb3_dora.checkpoint`'s), at the end of the
    encoder stage and on Ctrl-C or SIGTERM; an unfinished training goes on from its last good checkpoint, and its
    logs from where that checkpoint had them. The finished model replaces the checkpoints.

    :param checkpoint: ``every_steps`` and ``every_minutes``, overriding the settings' (None for none)
    :param on_checkpoint: called with the checkpoint's path after each checkpoint is written
    :return: the model's path
    :raises ValueError: if the data has not been collected, or the run has no such method
    """
    from sb3_dora.checkpoint import load_latest, previous_path, report, resumed_logger

    path = model_path(out, method, seed)
    if path.is_file():
        return path
    kwargs, algorithm = method_settings(settings, method), method_algorithm(settings, method)
    n_timesteps = int(float(kwargs.pop("n_timesteps", settings["n_timesteps"])))  # a method's own budget
    if not (out / "data").is_dir():
        raise ValueError(f"No data in {out / 'data'}: run `sb3-dora run --out {out}` (or its collect stage) first.")
    every = {**DEFAULT_CHECKPOINT, **(settings.get("checkpoint") or {}), **(checkpoint or {})}
    ckpt = checkpoint_path(out, method, seed)
    device = kwargs.get("device", "auto")
    data = training_data(out, settings, method)
    model, notes = load_latest(ckpt, lambda p: algorithm.load(p, device=device, dataset=data))
    report(notes)
    if model is None:
        model = algorithm(dataset=data, seed=seed, **kwargs)
        model.set_logger(configure(str(log_path(out, method, seed)), LOG_FORMATS))
    else:
        model.set_logger(resumed_logger(log_path(out, method, seed), model._n_dumps, LOG_FORMATS))
    model.checkpoint_every_steps, model.checkpoint_every_minutes = every["every_steps"], every["every_minutes"]
    remaining = n_timesteps - model.num_timesteps
    model.learn(
        max(remaining, 0),
        callback=_curve_callback(out, settings, method, seed),
        reset_num_timesteps=False,
        progress_bar=progress_bar,
        checkpoint_path=ckpt,
        on_checkpoint=on_checkpoint,
    )
    with written_atomically(path) as tmp:
        model.save(tmp)
    ckpt.unlink(missing_ok=True)
    previous_path(ckpt).unlink(missing_ok=True)
    return path


def _curve_callback(out: Path, settings: dict[str, Any], method: str, seed: int) -> Any:
    """The training's learning-curve callback (:mod:`sb3_dora.curves`), or None when the settings ask for none.
    Its returns are normalised by the whole run's data, as the final evaluation's are."""
    from sb3_dora.curves import LearningCurveCallback
    from sb3_dora.data.dataset import MultiTaskDataset

    spec = settings.get("curve")
    if spec is None:
        return None
    return LearningCurveCallback(
        settings["env_id"],
        spec["eval_every_steps"],
        MultiTaskDataset.load(out / "data").return_range(),
        protocols=spec["protocols"],
        n_episodes=int(spec["n_episodes"]),
        seed=seed,
        label=method,
        path=curve_path(out, method, seed),
        max_episode_steps=settings["evaluate"].get("max_episode_steps"),
    )


def eval_paths(out: Path, method: str, seed: int) -> tuple[Path, Path]:
    """:return: the episodes CSV and the trace CSV of one method's and seed's evaluation."""
    return path_inside(out, "eval", method, f"seed_{seed}_episodes.csv"), path_inside(
        out, "eval", method, f"seed_{seed}_trace.csv"
    )


def evaluate_stage(
    out: Path, settings: dict[str, Any], method: str, seed: int, progress_bar: bool = True
) -> tuple[Path, Path]:
    """Stage 3: evaluate one model under the preset's protocols (skipped when done).

    The evaluation seed is the training seed, so each seed meets other initial states and task changes, and
    every method meets the same ones.

    :return: the episodes CSV and the trace CSV
    :raises ValueError: if that model has not been trained
    """
    from sb3_dora.data.dataset import MultiTaskDataset
    from sb3_dora.evaluation import evaluate

    episodes_path, trace_path = eval_paths(out, method, seed)
    if episodes_path.is_file() and trace_path.is_file():
        return episodes_path, trace_path
    path = model_path(out, method, seed)
    if not path.is_file():
        raise ValueError(
            f"No model {path}: train it first (`sb3-dora train --out {out} --methods {method} --seeds {seed}`)."
        )
    model = method_algorithm(settings, method).load(path, device="cpu")
    return_range = MultiTaskDataset.load(out / "data", history_len=model.history_len).return_range()
    spec = settings["evaluate"]
    episodes, trace = evaluate(
        model,
        settings["env_id"],
        protocols=spec["protocols"],
        return_range=return_range,
        n_episodes=int(spec.get("n_episodes", 1)),
        seed=seed,
        max_episode_steps=spec.get("max_episode_steps"),
        label=method,
        record_latents=True,
        progress_bar=progress_bar,
    )
    _write_csv(trace, trace_path)  # the episodes file last: its presence marks the stage as finished
    _write_csv(episodes, episodes_path)
    return episodes_path, trace_path


#: The per-(method, seed) stages, in the order they run.
RUN_STAGES = ("train", "evaluate")


def _stages_job(
    root: Path,
    stages: tuple[str, ...],
    settings: dict[str, Any],
    method: str,
    seed: int,
    progress_bar: bool,
    checkpoint: dict[str, Any] | None,
    notify: Notify,
) -> None:
    """A backend's job: the stages of one method and seed (a training's checkpoints and logs are sent home as
    they are written, where the backend runs remotely)."""
    if "train" in stages:
        logs, curve = str(log_path(Path(), method, seed)), str(curve_path(Path(), method, seed))
        sent = [logs, curve, *_checkpoint_files(method, seed)]
        train_stage(root, settings, method, seed, progress_bar, checkpoint, on_checkpoint=lambda _: notify.files(sent))
    if "evaluate" in stages:
        evaluate_stage(root, settings, method, seed, progress_bar)


def _checkpoint_files(method: str, seed: int) -> list[str]:
    """:return: a training's checkpoint files relative to the run folder, the previous one first."""
    from sb3_dora.checkpoint import previous_path

    ckpt = checkpoint_path(Path(), method, seed)
    return [str(previous_path(ckpt)), str(ckpt)]


def stage_jobs(
    out: Path,
    settings: dict[str, Any],
    stages: Sequence[str],
    progress_bar: bool = False,
    checkpoint: dict[str, Any] | None = None,
) -> list[Job]:
    """The jobs of the per-(method, seed) stages that are not finished yet, one job per method and seed.

    :param stages: ``"train"``, ``"evaluate"`` or both
    :param progress_bar: each job draws its stages' progress bars
    :param checkpoint: the trainings' checkpoint frequency (see :func:`train_stage`)
    :return: the jobs, methods in the settings' order, then seeds
    """
    unknown = sorted(set(stages) - set(RUN_STAGES))
    if unknown:
        raise ValueError(f"Unknown stages {unknown}: use {', '.join(RUN_STAGES)}.")
    jobs = []
    device = settings["dora"].get("device", "auto")
    for method in settings["methods"]:
        for seed in settings["seeds"]:
            model = str(model_path(Path(), method, seed))
            episodes, trace = (str(p) for p in eval_paths(Path(), method, seed))
            finished = {"train": out / model, "evaluate": out / episodes}
            todo = tuple(stage for stage in RUN_STAGES if stage in stages and not finished[stage].is_file())
            if not todo:
                continue
            logs, curve = str(log_path(Path(), method, seed)), str(curve_path(Path(), method, seed))
            training = (logs, curve, *_checkpoint_files(method, seed), model) if "train" in todo else ()
            evaluation = (trace, episodes) if "evaluate" in todo else ()
            gpus = 1.0 if str(method_settings(settings, method).get("device", device)).startswith("cuda") else 0.0
            jobs.append(
                Job(
                    f"{'+'.join(todo)} {method} seed {seed}",
                    _stages_job,
                    args=(todo, settings, method, seed, progress_bar, checkpoint),
                    reads=("data", logs, curve, *_checkpoint_files(method, seed), model),
                    writes=training + evaluation,
                    gpus=gpus,
                )
            )
    return jobs


def run_stages(
    out: Path,
    settings: dict[str, Any],
    stages: Sequence[str],
    backend: Backend | None = None,
    progress_bar: bool = True,
    checkpoint: dict[str, Any] | None = None,
) -> list[tuple[str, int]]:
    """Train and / or evaluate every method and seed of a run that is not done yet, on a backend.

    :param stages: ``"train"``, ``"evaluate"`` or both (then each job trains, then evaluates)
    :param backend: where the jobs run (:mod:`sb3_dora.backends`), default serially in this process
    :param progress_bar: progress bars (per stage serially, one over the jobs in parallel)
    :param checkpoint: the trainings' checkpoint frequency (see :func:`train_stage`)
    :return: the (method, seed) pairs that ran
    """
    backend = backend or SerialBackend()
    n_jobs = len(stage_jobs(out, settings, stages))
    parallel = backend.in_parallel(n_jobs)
    jobs = stage_jobs(out, settings, stages, progress_bar and not parallel, checkpoint)
    overall = progress_bar and parallel and n_jobs > 0  # serially, each stage draws its own bars
    bar = tqdm(total=len(jobs), desc="+".join(stages), unit="run", disable=not overall)
    with bar:
        backend.run(out, jobs, bar)
    return [(job.args[2], job.args[3]) for job in jobs]


def _behaviour_policies(data: Path) -> dict[str, Any] | None:
    """The saved SAC models of the first and the last training task: two behaviour policies of the data
    (None when the data holds fewer than two, e.g. data collected elsewhere)."""
    from stable_baselines3 import SAC

    from sb3_dora.trust import load_sb3

    folders = sorted(p for p in data.glob("task_*") if (p / "sac_model.zip").is_file())
    if len(folders) < 2:
        return None
    policies = {}
    for folder in (folders[0], folders[-1]):
        sac = load_sb3(SAC, folder / "sac_model.zip", device="cpu")
        policies[f"SAC {folder.name}"] = lambda obs, sac=sac: sac.predict(obs, deterministic=True)[0]
    return policies


def seed_diagnostics(model: Any, trace: pd.DataFrame, points: pd.DataFrame | None) -> dict[str, Any]:
    """The encoder diagnostics of one seed (none for a model without context: its trace holds no z).

    :param model: the trained model
    :param trace: its evaluation trace
    :param points: its debias-study points (:func:`sb3_dora.diagnostics.behaviour_latents`), or None
    :return: probe R2 per stationary protocol, the policy-bias ratio, adaptation latencies per non-stationary one
        (None where the tasks change more often than the history length, so that no window lies in one task)
    """
    from sb3_dora import diagnostics

    result: dict[str, Any] = {}
    if not any(column.startswith("z_") for column in trace.columns):
        return result
    z_cols = diagnostics.latent_columns(trace)
    if points is not None:
        result["policy_bias_ratio"] = diagnostics.policy_bias_ratio(points)
    for protocol, rows in trace.groupby("protocol", sort=False):
        if rows["task_changed"].any():
            if not diagnostics.settled(rows, model.history_len).any():
                # Tasks change more often than a window is long (ns10 with H = 16): no window ever lies in one
                # task, so there are no task means to be nearer to, and no latency.
                result[f"latency_{protocol}"] = None
                continue
            latency = diagnostics.adaptation_latency(rows, model.history_len)["latency"]
            result[f"latency_{protocol}"] = {
                "changes": len(latency),
                "followed": int(latency.notna().sum()),
                "median": float(latency.median()) if latency.notna().any() else None,
            }
        elif len(rows) >= 8:
            result[f"probe_r2_{protocol}"] = diagnostics.linear_probe_r2(
                rows[z_cols].to_numpy(), rows["log_scale"].to_numpy()
            )
    return result


def _most_changes(trace: pd.DataFrame) -> str | None:
    """The protocol of the trace with the most task changes (Fig. 4 needs an episode with changes), or None."""
    changes = trace.groupby("protocol", sort=False)["task_changed"].sum()
    return str(changes.idxmax()) if len(changes) and changes.max() > 0 else None


#: Fig. 4 compares these two methods in the same episode when a run has both (as the paper's figure does).
TRACKING_PAIR = ("dora", "escp")


def _tracking_figure(traces: dict[str, pd.DataFrame], figures: Path, env_id: str) -> None:
    """Fig. 4: z along the non-stationary episode with the most changes, for DORA and offline ESCP together when
    the run has both (the same seeded episode: same start, same task changes), else for its first method with z."""
    from sb3_dora import plotting

    with_z = [m for m, trace in traces.items() if any(c.startswith("z_") for c in trace.columns)]
    shown = [m for m in TRACKING_PAIR if m in with_z]
    shown = shown if len(shown) == 2 else with_z[:1]
    if not shown:
        return
    protocol = _most_changes(traces[shown[0]])
    if protocol is None:
        return
    first = plotting.tracking_points(traces[shown[0]], protocol)
    frames = [first.assign(method=shown[0])]
    for method in shown[1:]:
        frames.append(
            plotting.tracking_points(traces[method], protocol, episode=first.attrs["episode"]).assign(method=method)
        )
    points = pd.concat(frames, ignore_index=True)
    _write_csv(points, figures / "fig4_tracking.csv")
    plotting.plot_tracking(points, figures / "fig4_tracking.png", f"{env_id}: {protocol} episode")


def report_stage(
    out: Path, settings: dict[str, Any], seeds: Sequence[int] | None = None, methods: Sequence[str] | None = None
) -> Path:
    """Stage 4: results CSV, figures, diagnostics and the markdown report, rebuilt from the evaluations.

    :param seeds: the seeds to report, default the settings'
    :param methods: the methods to report, default the settings'
    :return: the report's path
    :raises ValueError: if a method's seed has not been evaluated
    """
    from sb3_dora import plotting
    from sb3_dora.diagnostics import behaviour_latents
    from sb3_dora.evaluation import interquartile_means, results_table

    seeds = list(settings["seeds"] if seeds is None else seeds)
    methods = list(settings["methods"] if methods is None else methods)
    frames, traces = [], {}
    for method in methods:
        for seed in seeds:
            episodes_path, trace_path = eval_paths(out, method, seed)
            if not episodes_path.is_file():
                raise ValueError(
                    f"Method {method}, seed {seed} has not been evaluated: run "
                    f"`sb3-dora evaluate --out {out} --methods {method} --seeds {seed}`."
                )
            frames.append(pd.read_csv(episodes_path))
            traces[method, seed] = pd.read_csv(trace_path)
    results = pd.concat(frames, ignore_index=True)
    _write_csv(results, out / "results.csv")
    iqm = interquartile_means(results)
    table = results_table(results, iqm)

    env_id, figures = settings["env_id"], out / "figures"
    policies = _behaviour_policies(out / "data")
    diagnostics: dict[str, dict[str, Any]] = {}
    for method in methods:
        diagnostics[method] = {}
        for seed in seeds:
            model = method_algorithm(settings, method).load(model_path(out, method, seed), device="cpu")
            trace = traces[method, seed]
            has_z = model.latent_dim > 0
            points = None
            if has_z and policies is not None:
                points = behaviour_latents(model.policy.context_encoder, env_id, policies, seed=seed)
            diagnostics[method][str(seed)] = seed_diagnostics(model, trace, points)
            if seed != seeds[0] or not has_z:  # the figures show the first seed, as the paper's show one run
                continue
            scatter = plotting.latent_scatter_points(trace, "iid", seed=seed)
            _write_csv(scatter, path_inside(figures, f"fig3_latent_scatter_{method}.csv"))
            title = f"{env_id}, {method}: IID test windows" + (" (t-SNE)" if model.latent_dim > 2 else "")
            plotting.plot_latent_scatter(scatter, path_inside(figures, f"fig3_latent_scatter_{method}.png"), title)
            if points is not None:
                _write_csv(points, path_inside(figures, f"fig5_debias_{method}.csv"))
                plotting.plot_debias(
                    points, path_inside(figures, f"fig5_debias_{method}.png"), f"{env_id}, {method}: debias check"
                )
    _tracking_figure({m: traces[m, seeds[0]] for m in methods}, figures, env_id)
    _write_atomic(out / "diagnostics.json", json.dumps(diagnostics, indent=2))
    markdown = _report_markdown(settings, seeds, methods, results, table, diagnostics, figures, policies is not None)
    sections = [*comparison_section(results, figures, env_id), *curves_section(out, settings, seeds, methods)]
    return _write_atomic(out / "report.md", markdown + "\n".join(sections))


def comparison_section(results: pd.DataFrame, figures: Path, env_id: str) -> list[str]:
    """The report's method comparison (rliable): probability of improvement of each method over ``cql`` and over
    ``dora``, the optimality gap, and the performance profiles (``figures/performance_profiles.png``; the numbers in
    ``figures/comparison_*.csv``). No lines for a run of one method.

    :return: the section's markdown lines
    """
    from sb3_dora import plotting
    from sb3_dora.comparison import optimality_gap, performance_profiles, probability_of_improvement

    if results["method"].nunique() < 2:
        return []
    improvement = probability_of_improvement(results, references=("cql", "dora"))
    gaps = optimality_gap(results)
    profiles = performance_profiles(results)
    _write_csv(improvement, figures / "comparison_improvement.csv")
    _write_csv(gaps, figures / "comparison_optimality_gap.csv")
    _write_csv(profiles, figures / "comparison_profiles.csv")
    plotting.plot_performance_profiles(
        profiles, figures / "performance_profiles.png", f"{env_id}: performance profiles"
    )
    lines = [
        "## Method comparison (rliable)",
        "",
        "95% stratified-bootstrap intervals over seeds (P(X > Y): 200 replications, the others 2,000). P(X > Y): the "
        "chance that a run of X beats a run of Y on a "
        "test task drawn at random (0.5: a tie). Optimality gap: the mean shortfall of the normalised return below "
        "100 (lower is better).",
        "",
    ]
    if not improvement.empty:
        lines += ["| protocol | X | Y | P(X > Y) |", "|---|---|---|---|"]
        lines += [
            f"| {r.protocol} | {r.method} | {r.reference} | {r.probability:.2f} [{r.low:.2f}, {r.high:.2f}] |"
            for r in improvement.itertuples()
        ]
        lines.append("")
    lines += ["| protocol | method | optimality gap |", "|---|---|---|"]
    lines += [f"| {r.protocol} | {r.method} | {r.gap:.1f} [{r.low:.1f}, {r.high:.1f}] |" for r in gaps.itertuples()]
    lines += ["", "![Performance profiles](figures/performance_profiles.png)", ""]
    return lines


def read_curves(out: Path, seeds: Sequence[int], methods: Sequence[str]) -> pd.DataFrame | None:
    """:return: the learning curves of these methods and seeds, one frame (None when the run has none)."""
    from sb3_dora.curves import read_curve

    frames = [read_curve(curve_path(out, m, s)) for m in methods for s in seeds if curve_path(out, m, s).is_file()]
    return pd.concat(frames, ignore_index=True) if frames else None


def curves_section(
    out: Path, settings: dict[str, Any], seeds: Sequence[int], methods: Sequence[str], name: str = "learning_curves"
) -> list[str]:
    """The report's learning-curve section: the figure (``figures/NAME.png``), the intervals behind it
    (``figures/NAME.csv``) and the crossing points against ``cql`` (no lines when the run has no curves).

    :return: the section's markdown lines
    """
    from sb3_dora import plotting
    from sb3_dora.curves import crossing_points, curve_intervals

    curves = read_curves(out, seeds, methods)
    if curves is None:
        return []
    intervals = curve_intervals(curves)
    figures = out / "figures"
    _write_csv(intervals, path_inside(figures, f"{name}.csv"))
    title = f"{settings['env_id']} ({settings['collect'].get('design', BEHAVIOUR_DESIGNS[0])} behaviour data)"
    plotting.plot_learning_curves(intervals, path_inside(figures, f"{name}.png"), title)
    spec = settings.get("curve") or {}
    lines = [
        "## Learning curves",
        "",
        f"Every {spec.get('eval_every_steps', '?')} gradient steps each training evaluated itself on "
        f"{', '.join(spec.get('protocols', []))} ({spec.get('n_episodes', 1)} episode(s) per test task, the final "
        "evaluation's seeds): the interquartile mean of the normalised return over seeds x tasks with its 95% "
        "stratified-bootstrap interval.",
        "",
        f"![Learning curves](figures/{name}.png)",
        "",
    ]
    if "cql" not in set(intervals["method"]):
        return [*lines, "No `cql` curve in this run: no crossing points.", ""]
    points = crossing_points(intervals, reference="cql")
    lines += [
        "Crossing points: the first evaluated step at which a method's interval lies wholly above `cql`'s (its "
        "lower end above `cql`'s upper end); `-` where it never does. `above at end`: at the last step.",
        "",
        "| protocol | method | first above cql | above at end | IQM at end | cql's IQM at end |",
        "|---|---|---|---|---|---|",
    ]
    for row in points.itertuples():
        first = "-" if np.isnan(row.first_above) else f"{int(row.first_above)}"
        lines.append(
            f"| {row.protocol} | {row.method} | {first} | {'yes' if row.above_at_end else 'no'} | {row.iqm:.1f} | "
            f"{row.reference_iqm:.1f} |"
        )
    return [*lines, ""]


#: The learners of the paper's Table 7, as methods of the registry.
TABLE7_METHODS = ("dora", "dora-edac", "dora-combo")


def _learner_table(results: pd.DataFrame, env_id: str) -> list[str]:
    """The report's Table 7 section: each learner's score in the study's protocol beside the paper's (no lines
    when the run has fewer than two of the learners or not that protocol)."""
    from sb3_dora.experiments import load_experiments

    study = load_experiments()["table7"]
    protocol = study["protocols"][0]
    paper = {m: cells[protocol] for m, cells in (study.get("paper") or {}).get(env_id, {}).items()}
    rows = results[(results["protocol"] == protocol) & results["method"].isin(TABLE7_METHODS)]
    present = [m for m in TABLE7_METHODS if m in set(rows["method"])]
    if len(present) < 2:
        return []
    per_seed = rows.groupby(["method", "seed"])["normalized_return"].mean()
    lines = [
        f"## Learners (paper Table 7, protocol `{protocol}`)",
        "",
        "Normalised return, mean +- std over seeds, DORA's encoder with each offline learner; the paper's value "
        "(5 seeds) beside ours, where the paper has this env.",
        "",
        "| method | ours | paper |",
        "|---|---|---|",
    ]
    for method in present:
        scores = per_seed.loc[method]
        std = float(scores.std()) if len(scores) > 1 else 0.0
        theirs = paper.get(method)
        cell = "-" if theirs is None else f"{theirs[0]:.1f} +- {theirs[1]:.1f}"
        lines.append(f"| {method} | {float(scores.mean()):.1f} +- {std:.1f} | {cell} |")
    return [*lines, ""]


def _diagnostic_cell(value: Any) -> str:
    if isinstance(value, dict):
        median = "-" if value["median"] is None else f"{value['median']:.0f}"
        return f"{median} ({value['followed']}/{value['changes']} followed)"
    return "-" if value is None else f"{value:.3f}"


def _report_markdown(
    settings: dict[str, Any],
    seeds: list[int],
    methods: list[str],
    results: pd.DataFrame,
    table: str,
    diagnostics: dict[str, dict[str, Any]],
    figures: Path,
    has_policies: bool,
) -> str:
    r_min, r_max = float(results["r_min"].iloc[0]), float(results["r_max"].iloc[0])
    lines = [
        f"# {settings['env_id']}: {', '.join(methods)} (preset `{settings['preset']}`, seeds "
        f"{', '.join(map(str, seeds))})",
        "",
        "## Normalised return",
        "",
        "Mean +- std over seeds of each seed's mean normalised return over the 10 test tasks of each protocol "
        "(`iid`, `ood`: stationary; `nsK`: a new task every K steps), and the interquartile mean with its 95% "
        "stratified-bootstrap interval (rliable) over seeds x tasks (it resamples seeds: one seed gives a point). "
        "Every method meets the same initial states and task changes.",
        "",
        table,
        "",
        f"Normalised return: 100 (R - R_min) / (R_max - R_min), R_min = {r_min:.1f} and R_max = {r_max:.1f} "
        "being the lowest and highest finished-episode returns of the offline datasets.",
        "",
        *_learner_table(results, settings["env_id"]),
        "## Encoder diagnostics",
        "",
        "- probe R2: held-out R2 of a linear probe predicting the true log-parameter u from z on the windows the "
        "policy met in a stationary protocol (0 is chance);",
        "- policy-bias ratio: spread of z across two behaviour policies (the first and last training tasks' SAC "
        "models) within one of 5 unseen dynamics, over its spread across the dynamics (lower is better);",
        "- latency: transitions of the new dynamics seen before z is nearer the new task's mean than the old "
        "one's, median over the changes it followed.",
        "",
        "Methods without a context encoder (`cql`, `oracle`, `promptdt`) have no z and no diagnostics.",
        "",
    ]
    columns = sorted({key for method in diagnostics.values() for seed in method.values() for key in seed})
    lines += ["| method | seed | " + " | ".join(columns) + " |", "|" + "---|" * (len(columns) + 2)]
    for method, per_seed in diagnostics.items():
        for seed, values in per_seed.items():
            if values:
                lines.append(
                    f"| {method} | {seed} | " + " | ".join(_diagnostic_cell(values.get(k)) for k in columns) + " |"
                )
    lines += ["", "## Figures", ""]
    captions = [
        (f"fig3_latent_scatter_{m}.png", f"Fig. 3 ({m}): z of IID test windows, coloured by the true log-parameter")
        for m in methods
    ]
    captions.append(("fig4_tracking.png", "Fig. 4: z and the true parameter along one non-stationary episode"))
    captions += [
        (f"fig5_debias_{m}.png", f"Fig. 5 ({m}): two behaviour policies in 5 unseen dynamics (marker: policy)")
        for m in methods
    ]
    for name, caption in captions:
        if (figures / name).is_file():
            lines += [f"![{caption}](figures/{name})", ""]
    if not has_policies:
        lines += ["Fig. 5 and the policy-bias ratio need the SAC models of two tasks in the data (none here).", ""]
    lines += ["## Settings", "", "```yaml", yaml.safe_dump(settings, sort_keys=False).rstrip(), "```", ""]
    return "\n".join(lines)


def run(
    out: str | os.PathLike,
    preset: str = "quickstart",
    env_id: str | None = None,
    seeds: Sequence[int] | None = None,
    n_jobs: int = 1,
    config: str | os.PathLike | None = None,
    progress_bar: bool = True,
    methods: Sequence[str] | None = None,
    checkpoint: dict[str, Any] | None = None,
    backend: str = "local",
    threads: int = DEFAULT_THREADS,
    ray_address: str | None = None,
    precision: str | None = None,
    device: str | None = None,
) -> Path:
    """Collect, train, evaluate and report, reusing whatever stage an earlier run finished (an unfinished
    training goes on from its checkpoint).

    :param out: the run folder
    :param preset: a preset of the config
    :param env_id: the family id, default the preset's
    :param seeds: training seeds, default the preset's
    :param n_jobs: jobs at once (collection tasks; trainings and evaluations of the methods and seeds)
    :param config: a dora.yml, default the packaged one
    :param progress_bar: progress bars for the long stages
    :param methods: methods of the config's registry, default the preset's
    :param checkpoint: ``every_steps`` / ``every_minutes`` of the trainings' checkpoints, default the preset's
    :param backend: ``"local"`` (this machine's processes) or ``"ray"`` (:mod:`sb3_dora.backends`)
    :param threads: torch threads of each training and evaluation (the same value gives the same numbers,
        whatever the backend and ``n_jobs``)
    :param ray_address: an existing Ray cluster's address, default a local Ray
    :param precision: ``"float32"`` or ``"bfloat16"`` for every training (default the config's)
    :param device: the trainings' device, ``auto`` (default: the config's), ``cpu``, ``cuda`` or ``cuda:N``
    :return: the report's path
    """
    settings = resolve_settings(env_id, preset, seeds, config, methods, precision, device)
    check_report_requirements(settings)
    runner = make_backend(backend, n_jobs, threads, ray_address)  # fails here when Ray is missing
    out = prepare_run(out, settings)
    collect_stage(out, settings, n_jobs=n_jobs, progress_bar=progress_bar, backend=runner)
    run_stages(out, settings, RUN_STAGES, runner, progress_bar, checkpoint)
    return report_stage(out, settings)


__all__ = [
    "check_device",
    "collect_stage",
    "evaluate_stage",
    "load_methods",
    "load_presets",
    "method_settings",
    "prepare_run",
    "read_settings",
    "report_stage",
    "resolve_settings",
    "run",
    "run_stages",
    "stage_jobs",
    "train_stage",
]
