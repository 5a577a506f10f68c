"""A run folder: its layout (where each stage writes), its identity (``run.json``: a run with other settings
is refused), and the atomic writes every stage uses."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from sb3_dora.atomic import written_atomically
from sb3_dora.config import path_inside
from sb3_dora.pipeline.run_settings import RunSettings

RUN_FILE = "run.json"


def write_text_atomic(path: Path, text: str) -> Path:
    with written_atomically(path) as tmp:
        tmp.write_text(text)
    return path


def write_csv(frame: pd.DataFrame, path: Path) -> Path:
    with written_atomically(path) as tmp:
        frame.to_csv(tmp, index=False)
    return path


def prepare_run(out: str | os.PathLike, settings: RunSettings) -> Path:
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
    mine = upgraded_settings(json.loads(json.dumps(settings.to_dict())))  # as run.json gives it back
    methods = dict(mine["methods"])
    if run_file.is_file():
        previous = upgraded_settings(_read_run_file(run_file))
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
    write_text_atomic(run_file, json.dumps({**mine, "methods": methods}, indent=2))
    return out


def upgraded_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """A run's settings of an earlier form in today's, so that a run folder of before keeps its identity: the run's
    ``dora`` and each DORA method's entries through :func:`~sb3_dora.dora.dora.upgrade_dora_arguments` (CQL's
    hyperparameters from DORA's own arguments into ``learner_kwargs``).

    :return: a new dict (``methods`` always present)
    """
    from sb3_dora.dora.dora import upgrade_dora_arguments

    upgraded = dict(settings)
    dora = upgraded.get("dora")
    if isinstance(dora, dict):
        upgraded["dora"] = dora = upgrade_dora_arguments(dora, warn=False)
    learner = (dora or {}).get("learner")
    upgraded["methods"] = {
        name: entries
        if not isinstance(entries, dict) or entries.get("algorithm", "dora") != "dora"
        else upgrade_dora_arguments(entries, learner=entries.get("learner", learner), warn=False)
        for name, entries in (upgraded.get("methods") or {}).items()
    }
    return upgraded


def read_settings(out: str | os.PathLike) -> RunSettings:
    """:return: the settings of an existing run folder (of today's form, :func:`upgraded_settings`).

    :raises ValueError: if it is not one, or its ``run.json`` is damaged
    """
    run_file = Path(out) / RUN_FILE
    if not run_file.is_file():
        raise ValueError(f"{out} is not a run folder (no {RUN_FILE}): start one with `sb3-dora run --out {out}`.")
    return RunSettings.from_dict(upgraded_settings(_read_run_file(run_file)), where=f"{run_file}'s settings")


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


def model_path(out: Path, method: str, seed: int) -> Path:
    """:return: where the run keeps the model of one method and seed."""
    return path_inside(out, "models", method, f"seed_{seed}.zip")


def log_path(out: Path, method: str, seed: int) -> Path:
    """
    :return: the folder of one training's logs (``progress.csv``; TensorBoard events when installed, in
        ``encoder/`` and ``train/``; ``wandb.json`` when tracked)
    """
    return path_inside(out, "logs", method, f"seed_{seed}")


def curve_path(out: Path, method: str, seed: int) -> Path:
    """:return: where the run keeps the learning curve of one method and seed (when its settings ask for one)."""
    return path_inside(out, "curves", method, f"seed_{seed}.csv")


def checkpoint_path(out: Path, method: str, seed: int) -> Path:
    """:return: where an unfinished training of one method and seed keeps its checkpoint (and ``.prev``)."""
    return path_inside(out, "models", method, f"seed_{seed}.checkpoint.zip")


def eval_paths(out: Path, method: str, seed: int) -> tuple[Path, Path]:
    """:return: the episodes CSV and the trace CSV of one method's and seed's evaluation."""
    return path_inside(out, "eval", method, f"seed_{seed}_episodes.csv"), path_inside(
        out, "eval", method, f"seed_{seed}_trace.csv"
    )


def _checkpoint_files(method: str, seed: int) -> list[str]:
    """:return: a training's checkpoint files relative to the run folder, the previous one first."""
    from sb3_dora.checkpoint import previous_path

    ckpt = checkpoint_path(Path(), method, seed)
    return [str(previous_path(ckpt)), str(ckpt)]


def saved_settings(
    out: str | os.PathLike,
    *,
    seeds: Sequence[int] | None = None,
    methods: Sequence[str] | None = None,
    precision: str | None = None,
    device: str | None = None,
) -> RunSettings:
    """The settings of an existing run folder for a command that goes on with it: the command's seeds and a part
    of the folder's methods may be chosen; its precision and device may not change.

    :param out: the run folder
    :param seeds: the seeds to run, default the folder's
    :param methods: some of the folder's methods, default all
    :param precision: the precision the command asks for (refused when it is not the folder's), or None
    :param device: the device the command asks for (refused when it is not the folder's), or None
    :return: the settings
    :raises ValueError: if ``out`` is not a run folder, a method is not the folder's, or the precision or device
        differ
    """
    settings = read_settings(out)
    if seeds is not None:
        settings = settings.replace(seeds=tuple(seeds))
    for key, given, default in (("precision", precision, "float32"), ("device", device, "auto")):
        ran = settings.dora.get(key, default)
        if given is not None and given != ran:
            raise ValueError(
                f"{out} was run with {key} {ran!r}, not {given!r}: leave --{key} out to go on with it, or use "
                "another --out."
            )
    if methods is not None:
        missing = [m for m in methods if m not in settings.methods]
        if missing:
            raise ValueError(
                f"{out} has not run {', '.join(missing)} (it has {', '.join(settings.methods)}): add them "
                f"with `sb3-dora run --out {out} --preset {settings.preset} --methods {','.join(methods)}`."
            )
        settings = settings.replace(methods={m: settings.methods[m] for m in methods})
    return settings


def open_run(
    out: str | os.PathLike,
    stages: Sequence[str],
    *,
    env_id: str | None = None,
    preset: str | None = None,
    seeds: Sequence[int] | None = None,
    config: str | os.PathLike | None = None,
    methods: Sequence[str] | None = None,
    precision: str | None = None,
    device: str | None = None,
    local: bool = True,
) -> tuple[Path, RunSettings]:
    """The run folder and the settings that some stages of it run with, every check made before any work.

    With ``collect`` among the stages (``sb3-dora run``), or a preset or env given, the settings are resolved
    (:func:`~sb3_dora.pipeline.settings.resolve_settings`, default preset ``quickstart``) and the folder is made
    or checked against them (:func:`prepare_run`); otherwise they are the folder's own (:func:`saved_settings`).

    :param out: the run folder
    :param stages: the stages that will run (:data:`~sb3_dora.pipeline.stages.STAGES`)
    :param env_id: the family id, or None
    :param preset: a preset of the config, or None
    :param seeds: the seeds, default the preset's or the folder's
    :param config: a dora.yml, default the packaged one
    :param methods: the methods, default the preset's or the folder's
    :param precision: ``"float32"`` or ``"bfloat16"``, or None
    :param device: the trainings' device, or None
    :param local: the jobs run on this machine (its GPUs are checked against ``device``)
    :return: the folder and its settings
    :raises ValueError: for bad settings, a folder with other settings, a GPU this machine lacks, a missing
        package the report needs, or a stage that needs collected data the folder does not have
    """
    from sb3_dora.pipeline.settings import check_device_here, check_report_requirements, resolve_settings

    out = Path(out)
    existing = "collect" not in stages and preset is None and env_id is None
    if existing:
        settings = saved_settings(out, seeds=seeds, methods=methods, precision=precision, device=device)
    else:
        settings = resolve_settings(
            env_id=env_id,
            preset=preset or "quickstart",
            seeds=seeds,
            config=config,
            methods=methods,
            precision=precision,
            device=device,
        )
    if stages != ("report",) and local:  # before the folder is made or anything runs
        check_device_here(settings.dora.get("device"))
    if "report" in stages:
        check_report_requirements(settings)  # before minutes of work, not after them
    if existing:
        return out, settings
    if "collect" not in stages and not (out / "data").is_dir():  # nothing to write run.json for
        raise ValueError(
            f"No data in {out / 'data'}: the {'+'.join(stages)} stage works on a run's collected data; start the "
            f"run with `sb3-dora run --out {out} --preset {settings.preset}` (it collects first)."
        )
    return prepare_run(out, settings), settings
