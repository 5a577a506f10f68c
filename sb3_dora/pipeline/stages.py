"""The cached stages of a run (collect, train, evaluate, report) and the jobs that run them on a backend;
:func:`execute` runs the stages a command asks for, in order (``sb3-dora run`` and its stage commands,
:func:`run` and the studies all call it).

Why one module of this length: the train stage's checkpoints, logs, curves and tracking, and the jobs that carry
them to a backend and back, share the run folder's paths and must change together; split, each half would need
the other's internals.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm.auto import tqdm

from sb3_dora.atomic import written_atomically
from sb3_dora.backends import DEFAULT_THREADS, Backend, Job, Notify, SerialBackend, make_backend
from sb3_dora.data.storage import BEHAVIOUR_DESIGNS
from sb3_dora.pipeline.report import report_stage
from sb3_dora.pipeline.run_folder import (
    _checkpoint_files,
    checkpoint_path,
    curve_path,
    eval_paths,
    log_path,
    model_path,
    prepare_run,
    write_csv,
)
from sb3_dora.pipeline.run_settings import thaw
from sb3_dora.pipeline.settings import (
    DATA_KEYS,
    DEFAULT_CHECKPOINT,
    check_report_requirements,
    method_algorithm,
    method_data,
    method_settings,
    resolve_settings,
)

if TYPE_CHECKING:
    from sb3_dora.pipeline.run_settings import RunSettings
    from sb3_dora.tracking import Tracking


#: SB3 logger outputs of the training stage: TensorBoard's only where it is installed (it is not a dependency).
LOG_FORMATS = ["csv", "tensorboard"] if importlib.util.find_spec("tensorboard") else ["csv"]


def collect_stage(
    out: Path, settings: RunSettings, n_jobs: int = 1, progress_bar: bool = True, backend: Backend | None = None
) -> Path:
    """Stage 1: the behaviour data in ``out/data`` (finished tasks are kept and skipped; an unfinished task goes
    on from its checkpoint, written every 10,000 SAC steps or 10 minutes and on Ctrl-C or SIGTERM).

    :param n_jobs: tasks collected at once (without ``backend``: in local processes)
    :param backend: where the tasks run, default ``n_jobs`` local processes
    :return: the data folder
    """
    from sb3_dora.data.collect import collect

    spec = thaw(settings.collect)  # plain dicts and lists: they become the data's identity (meta.json)
    collect(
        settings.env_id,
        out / "data",
        design=spec.get("design", BEHAVIOUR_DESIGNS[0]),
        shared_runs=spec.get("shared_runs", 1),
        tasks=spec.get("tasks"),
        transitions=spec.get("transitions"),
        n_jobs=n_jobs,
        seed=0,
        overrides=spec.get("sac"),
        progress_bar=progress_bar,
        backend=backend,
    )
    return out / "data"


def training_data(out: Path, settings: RunSettings, method: str) -> Path | Any:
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


def train_stage(
    out: Path,
    settings: RunSettings,
    method: str,
    seed: int,
    progress_bar: bool = True,
    checkpoint: dict[str, Any] | None = None,
    on_checkpoint: Callable[[Path], None] | None = None,
    track: Tracking | None = None,
) -> Path:
    """Stage 2: train one method with one seed on ``out/data`` (skipped when that model exists).

    The training writes a checkpoint every ``checkpoint["every_steps"]`` gradient steps or
    ``checkpoint["every_minutes"]`` (default the settings', else :mod:`sb3_dora.checkpoint`'s), at the end of the
    encoder stage and on Ctrl-C or SIGTERM; an unfinished training goes on from its last good checkpoint, and its
    logs from where that checkpoint had them. The finished model replaces the checkpoints.

    :param checkpoint: ``every_steps`` and ``every_minutes``, overriding the settings' (None for none)
    :param on_checkpoint: called with the checkpoint's path after each checkpoint is written
    :param track: send the training's metrics to a W&B run (:mod:`sb3_dora.tracking`), or None
    :return: the model's path
    :raises ValueError: if the data has not been collected, the run has no such method, or ``track`` is given and
        wandb is not installed
    """
    from sb3_dora.checkpoint import load_latest, previous_path, relogged_steps, report, resumed_logger

    path = model_path(out, method, seed)
    if path.is_file():
        return path
    kwargs, algorithm = method_settings(settings, method), method_algorithm(settings, method)
    n_timesteps = int(float(kwargs.pop("n_timesteps", settings.n_timesteps)))  # a method's own budget
    if not (out / "data").is_dir():
        raise ValueError(f"No data in {out / 'data'}: run `sb3-dora run --out {out}` (or its collect stage) first.")
    every = {**DEFAULT_CHECKPOINT, **(settings.checkpoint or {}), **(checkpoint or {})}
    ckpt = checkpoint_path(out, method, seed)
    device = kwargs.get("device", "auto")
    data = training_data(out, settings, method)
    model, notes = load_latest(ckpt, lambda p: algorithm.load(p, device=device, dataset=data))
    report(notes)
    resumed = model is not None
    if model is None:
        model = algorithm(dataset=data, seed=seed, **kwargs)
    # A fresh model is one with no dump and no step done: its logger replaces the folder's earlier logs.
    logs = log_path(out, method, seed)
    model.set_logger(resumed_logger(logs, model._n_dumps, LOG_FORMATS, relogged_steps(model)))
    model.checkpoint_every_steps, model.checkpoint_every_minutes = every["every_steps"], every["every_minutes"]
    remaining = n_timesteps - model.num_timesteps
    tracked = nullcontext()
    if track is not None:
        from sb3_dora.tracking import tracked_training

        config = {**kwargs, "env_id": settings.env_id, "preset": settings.preset, "method": method}
        config.update(seed=seed, n_timesteps=n_timesteps, algorithm=algorithm.__name__)
        config["data"] = method_data(settings, method)
        name = f"{settings.env_id}__{method}__{seed}"
        tracked = tracked_training(model.logger, logs, track, name, config, resume=resumed)
    try:
        with tracked:
            model.learn(
                max(remaining, 0),
                callback=_curve_callback(out, settings, method, seed),
                reset_num_timesteps=False,
                progress_bar=progress_bar,
                checkpoint_path=ckpt,
                on_checkpoint=on_checkpoint,
            )
    finally:
        model.logger.close()  # the files complete (TensorBoard's writers flush at close)
    with written_atomically(path) as tmp:
        model.save(tmp)
    ckpt.unlink(missing_ok=True)
    previous_path(ckpt).unlink(missing_ok=True)
    return path


def _curve_callback(out: Path, settings: RunSettings, method: str, seed: int) -> Any:
    """The training's learning-curve callback (:mod:`sb3_dora.curves`), or None when the settings ask for none.
    Its returns are normalised by the whole run's data, as the final evaluation's are."""
    from sb3_dora.curves import LearningCurveCallback
    from sb3_dora.data.dataset import MultiTaskDataset

    if settings.curve is None:
        return None
    spec = thaw(settings.curve)
    return LearningCurveCallback(
        settings.env_id,
        spec["eval_every_steps"],
        MultiTaskDataset.load(out / "data").return_range(),
        protocols=spec["protocols"],
        n_episodes=int(spec["n_episodes"]),
        seed=seed,
        label=method,
        path=curve_path(out, method, seed),
        max_episode_steps=settings.evaluate.get("max_episode_steps"),
    )


def evaluate_stage(
    out: Path, settings: RunSettings, method: str, seed: int, progress_bar: bool = True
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
    spec = thaw(settings.evaluate)
    episodes, trace = evaluate(
        model,
        settings.env_id,
        protocols=spec["protocols"],
        return_range=return_range,
        n_episodes=int(spec.get("n_episodes", 1)),
        seed=seed,
        max_episode_steps=spec.get("max_episode_steps"),
        label=method,
        record_latents=True,
        progress_bar=progress_bar,
    )
    write_csv(trace, trace_path)  # the episodes file last: its presence marks the stage as finished
    write_csv(episodes, episodes_path)
    return episodes_path, trace_path


#: The per-(method, seed) stages, in the order they run.
RUN_STAGES = ("train", "evaluate")


def _stages_job(
    root: Path,
    stages: tuple[str, ...],
    settings: RunSettings,
    method: str,
    seed: int,
    progress_bar: bool,
    checkpoint: dict[str, Any] | None,
    track: Tracking | None,
    notify: Notify,
) -> None:
    """A backend's job: the stages of one method and seed (a training's checkpoints and logs are sent home as
    they are written, where the backend runs remotely)."""
    if "train" in stages:
        logs, curve = str(log_path(Path(), method, seed)), str(curve_path(Path(), method, seed))
        sent = [logs, curve, *_checkpoint_files(method, seed)]
        train_stage(
            root,
            settings,
            method,
            seed,
            progress_bar,
            checkpoint,
            on_checkpoint=lambda _: notify.files(sent),
            track=track,
        )
    if "evaluate" in stages:
        evaluate_stage(root, settings, method, seed, progress_bar)


def stage_jobs(
    out: Path,
    settings: RunSettings,
    stages: Sequence[str],
    progress_bar: bool = False,
    checkpoint: dict[str, Any] | None = None,
    track: Tracking | None = None,
) -> list[Job]:
    """The jobs of the per-(method, seed) stages that are not finished yet, one job per method and seed.

    :param stages: ``"train"``, ``"evaluate"`` or both
    :param progress_bar: each job draws its stages' progress bars
    :param checkpoint: the trainings' checkpoint frequency (see :func:`train_stage`)
    :param track: where the trainings' W&B runs go (:mod:`sb3_dora.tracking`), or None
    :return: the jobs, methods in the settings' order, then seeds
    """
    unknown = sorted(set(stages) - set(RUN_STAGES))
    if unknown:
        raise ValueError(f"Unknown stages {unknown}: use {', '.join(RUN_STAGES)}.")
    jobs = []
    device = settings.dora.get("device", "auto")
    for method in settings.methods:
        for seed in settings.seeds:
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
                    args=(todo, settings, method, seed, progress_bar, checkpoint, track),
                    reads=("data", logs, curve, *_checkpoint_files(method, seed), model),
                    writes=training + evaluation,
                    gpus=gpus,
                )
            )
    return jobs


def run_stages(
    out: Path,
    settings: RunSettings,
    stages: Sequence[str],
    backend: Backend | None = None,
    progress_bar: bool = True,
    checkpoint: dict[str, Any] | None = None,
    track: Tracking | None = None,
) -> list[tuple[str, int]]:
    """Train and / or evaluate every method and seed of a run that is not done yet, on a backend.

    :param stages: ``"train"``, ``"evaluate"`` or both (then each job trains, then evaluates)
    :param backend: where the jobs run (:mod:`sb3_dora.backends`), default serially in this process
    :param progress_bar: progress bars (per stage serially, one over the jobs in parallel)
    :param checkpoint: the trainings' checkpoint frequency (see :func:`train_stage`)
    :param track: where the trainings' W&B runs go (:mod:`sb3_dora.tracking`; the group default the run folder's
        name), or None
    :return: the (method, seed) pairs that ran
    :raises ValueError: when ``track`` is given and wandb is not installed (before any job runs)
    """
    track = tracking_of(out, track)
    backend = backend or SerialBackend()
    n_jobs = len(stage_jobs(out, settings, stages))
    parallel = backend.in_parallel(n_jobs)
    jobs = stage_jobs(out, settings, stages, progress_bar and not parallel, checkpoint, track)
    overall = progress_bar and parallel and n_jobs > 0  # serially, each stage draws its own bars
    bar = tqdm(total=len(jobs), desc="+".join(stages), unit="run", disable=not overall)
    with bar:
        backend.run(out, jobs, bar)
    return [(job.args[2], job.args[3]) for job in jobs]


#: Every stage of a run, in the order :func:`execute` runs them.
STAGES = ("collect", *RUN_STAGES, "report")


def execute(
    out: Path,
    settings: RunSettings,
    stages: Sequence[str],
    *,
    backend: Backend | None = None,
    n_jobs: int = 1,
    progress_bar: bool = True,
    checkpoint: dict[str, Any] | None = None,
    track: Tracking | None = None,
) -> Path | None:
    """Run some stages of a prepared run folder (:func:`~sb3_dora.pipeline.run_folder.prepare_run`), in the
    order of :data:`STAGES`, each reusing what an earlier run finished: ``collect`` the data, ``train`` and
    ``evaluate`` every method and seed not done yet (one job each on the backend), ``report``. ``sb3-dora run``
    and its stage commands, :func:`run` and the studies all run through here.

    :param out: the run folder
    :param settings: its settings (:func:`~sb3_dora.pipeline.settings.resolve_settings`, or the folder's own)
    :param stages: names of :data:`STAGES`
    :param backend: where the collection tasks and the jobs run (:mod:`sb3_dora.backends`), default this process
        (the collection: ``n_jobs`` local processes)
    :param n_jobs: collection tasks at once without ``backend``
    :param progress_bar: progress bars
    :param checkpoint: the trainings' checkpoint frequency (:func:`train_stage`)
    :param track: the trainings' W&B runs (:func:`tracking_of`), or None
    :return: the report's path when ``report`` ran, else None
    :raises ValueError: for an unknown stage
    """
    unknown = sorted(set(stages) - set(STAGES))
    if unknown:
        raise ValueError(f"Unknown stages {unknown}: use {', '.join(STAGES)}.")
    if "collect" in stages:
        collect_stage(out, settings, n_jobs=n_jobs, progress_bar=progress_bar, backend=backend)
    per_run = tuple(stage for stage in RUN_STAGES if stage in stages)
    if per_run:
        run_stages(out, settings, per_run, backend, progress_bar, checkpoint, track)
    return report_stage(out, settings) if "report" in stages else None


def tracking_of(out: str | os.PathLike, track: Tracking | None) -> Tracking | None:
    """The W&B settings of a run's trainings, checked before any work: ``track`` in the group of the run folder's
    name unless it names one.

    :param out: the run folder
    :param track: the settings (None: no tracking)
    :return: the settings with their group, or None
    :raises ValueError: when ``track`` is given and wandb is not installed
    """
    if track is None:
        return None
    from dataclasses import replace

    from sb3_dora.tracking import require_wandb

    require_wandb()
    return track if track.group is not None else replace(track, group=Path(out).resolve().name)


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
    track: Tracking | None = None,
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
    :param track: send each training's metrics to a W&B run (:class:`~sb3_dora.tracking.Tracking`; its group
        default the run folder's name), or None
    :return: the report's path
    """
    settings = resolve_settings(
        env_id=env_id, preset=preset, seeds=seeds, config=config, methods=methods, precision=precision, device=device
    )
    runner = dict(backend=backend, threads=threads, ray_address=ray_address)
    return run_everything(
        out, settings, n_jobs=n_jobs, progress_bar=progress_bar, checkpoint=checkpoint, track=track, **runner
    )


def run_everything(
    out: str | os.PathLike,
    settings: RunSettings,
    *,
    n_jobs: int = 1,
    progress_bar: bool = True,
    checkpoint: dict[str, Any] | None = None,
    backend: str = "local",
    threads: int = DEFAULT_THREADS,
    ray_address: str | None = None,
    track: Tracking | None = None,
) -> Path:
    """Every stage of a run with resolved settings (:func:`run`, and the studies' runs): the checks that need no
    work first (the report's packages, wandb, Ray), then the folder made or checked, then :func:`execute`.

    :param out: the run folder
    :param settings: from :func:`~sb3_dora.pipeline.settings.resolve_settings`
    :return: the report's path
    """
    check_report_requirements(settings)
    track = tracking_of(out, track)  # fails here when wandb is missing
    runner = make_backend(backend, n_jobs, threads, ray_address)  # fails here when Ray is missing
    out = prepare_run(out, settings)
    options = dict(n_jobs=n_jobs, progress_bar=progress_bar, checkpoint=checkpoint, track=track)
    report = execute(out, settings, STAGES, backend=runner, **options)
    assert report is not None  # the report stage ran
    return report
