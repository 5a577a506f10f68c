"""The one-command pipeline (``sb3-dora run``): collect, train, evaluate and report, each stage cached.

A run lives in one folder::

    DIR/run.json                          the resolved settings (a second run with other settings is refused)
    DIR/data/task_XX/                     the offline datasets (``sb3-dora collect``)
    DIR/models/METHOD/seed_S.zip          one trained model per method and seed (SB3 zip: ``DORA.load``, or
                                          ``PromptDT.load`` for promptdt)
    DIR/models/METHOD/seed_S.checkpoint.zip  an unfinished training's checkpoint (and ``.checkpoint.prev.zip``)
    DIR/logs/METHOD/seed_S/               training losses: progress.csv, and TensorBoard events if installed
                                          (encoder/ and train/: one TensorBoard run per stage)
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
The paper's studies (:mod:`sb3_dora.pipeline.experiments`) are runs whose methods are variants of the registry's;
a method's ``data:`` entry makes it train on part of the run's data
(:func:`~sb3_dora.pipeline.stages.training_data`).

One concern a module: :mod:`~sb3_dora.pipeline.settings` (resolving and checking the settings into a frozen
:class:`~sb3_dora.pipeline.run_settings.RunSettings`),
:mod:`~sb3_dora.pipeline.run_folder` (the layout and the identity of a run folder),
:mod:`~sb3_dora.pipeline.stages` (the cached stages, their jobs, and :func:`~sb3_dora.pipeline.stages.execute`),
:mod:`~sb3_dora.pipeline.report` (results, figures and ``report.md``) and :mod:`~sb3_dora.pipeline.experiments`
(the studies). Their public names are importable from here.
"""

from sb3_dora.pipeline.report import comparison_section, curves_section, read_curves, report_stage, seed_diagnostics
from sb3_dora.pipeline.run_folder import (
    RUN_FILE,
    checkpoint_path,
    curve_path,
    eval_paths,
    log_path,
    model_path,
    open_run,
    prepare_run,
    read_settings,
    saved_settings,
    write_csv,
    write_text_atomic,
)
from sb3_dora.pipeline.run_settings import FrozenMapping, RunSettings, thaw
from sb3_dora.pipeline.settings import (
    DATA_KEYS,
    DEFAULT_CHECKPOINT,
    check_device,
    check_device_here,
    check_method_arguments,
    check_report_requirements,
    load_experiments,
    load_methods,
    load_presets,
    merge,
    method_algorithm,
    method_data,
    method_settings,
    resolve_settings,
)
from sb3_dora.pipeline.stages import (
    LOG_FORMATS,
    RUN_STAGES,
    STAGES,
    collect_stage,
    evaluate_stage,
    execute,
    run,
    run_everything,
    run_stages,
    stage_jobs,
    tracking_of,
    train_stage,
    training_data,
)

__all__ = [
    "DATA_KEYS",
    "DEFAULT_CHECKPOINT",
    "LOG_FORMATS",
    "RUN_FILE",
    "RUN_STAGES",
    "STAGES",
    "FrozenMapping",
    "RunSettings",
    "check_device",
    "check_device_here",
    "check_method_arguments",
    "check_report_requirements",
    "checkpoint_path",
    "collect_stage",
    "comparison_section",
    "curve_path",
    "curves_section",
    "eval_paths",
    "evaluate_stage",
    "execute",
    "load_experiments",
    "load_methods",
    "load_presets",
    "log_path",
    "merge",
    "method_algorithm",
    "method_data",
    "method_settings",
    "model_path",
    "open_run",
    "prepare_run",
    "read_curves",
    "read_settings",
    "report_stage",
    "resolve_settings",
    "run",
    "run_everything",
    "run_stages",
    "saved_settings",
    "seed_diagnostics",
    "stage_jobs",
    "thaw",
    "tracking_of",
    "train_stage",
    "training_data",
    "write_csv",
    "write_text_atomic",
]
