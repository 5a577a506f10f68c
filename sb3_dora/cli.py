"""The ``sb3-dora`` command line: argparse, and one call into the package per command (no run logic here).

Why one module of this length: most of it is the argument definitions of the nine commands, which share their
options (backend, checkpoints, tracking) and so their helper functions.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from sb3_dora.data.storage import (
    BEHAVIOUR_DESIGNS,
    STORAGE_FORMATS,
    DatasetError,
    checksum,
    minari_root,
    resolve_data_folder,
)
from sb3_dora.encoders.base import import_encoder

if TYPE_CHECKING:
    from sb3_dora.tracking import Tracking

#: ``--device``'s help: where the trainings run.
DEVICE_HELP = (
    "the trainings' device: auto (default: the config's; SB3's, a GPU when there is one), cpu, cuda, cuda:N; with "
    "--backend ray a GPU device makes each training ask Ray for a GPU"
)


def _version() -> str:
    """:return: the installed sb3-dora's version and its main dependencies' (read without importing them)."""
    from importlib.metadata import PackageNotFoundError, version

    parts = []
    for name in ("sb3-dora", "nonstationary-envs", "stable-baselines3", "torch", "gymnasium"):
        try:
            parts.append(f"{name} {version(name)}")
        except PackageNotFoundError:
            parts.append(f"{name} (not installed)")
    return parts[0].split(" ", 1)[1] + " (" + ", ".join(parts[1:]) + ")"


class _PrintVersion(argparse.Action):
    """``--version``, printed on one line (argparse's own version action wraps it at the terminal's width)."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=kwargs.get("help"))

    def __call__(self, parser: argparse.ArgumentParser, *args: object) -> None:
        print(f"{parser.prog} {_version()}")
        parser.exit()


def _integer(minimum: int, what: str) -> Callable[[str], int]:
    """argparse's type of an integer of at least ``minimum``: refused when the command is read, before any work."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    return parse


_positive_int = _integer(1, "a positive integer")
_seed = _integer(0, "an integer >= 0")


def _positive_float(text: str) -> float:
    """argparse's type of a duration that must be positive (and finite)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def _int_list(text: str) -> list[int]:
    """Seeds or task indices: comma-separated integers, at least one, none negative."""
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        values = []
    if not values or min(values) < 0:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers >= 0 such as 0,1,2; got {text!r}")
    return values


def _backend(args: argparse.Namespace):
    from sb3_dora.backends import make_backend

    return make_backend(args.backend, args.n_jobs, getattr(args, "threads", 1), args.ray_address)


def _cmd_collect(args: argparse.Namespace) -> int:
    from sb3_dora.data.collect import collect

    backend = _backend(args)  # before any work: a missing Ray fails here
    folders = collect(
        args.env,
        args.out,
        tasks=args.tasks,
        transitions=args.transitions,
        n_jobs=args.n_jobs,
        seed=args.seed,
        storage=args.storage,
        config=args.config,
        progress_bar=not args.no_progress,
        backend=backend,
        checkpoint=_checkpoint(args),
        design=args.design,
        namespace=args.namespace,
        shared_runs=args.shared_runs,
    )
    family = folders[0].parent
    # Without --out, the namespace: every command takes it (and minari.load_dataset each task's id under it).
    where = args.out if args.out is not None else family.relative_to(minari_root()).as_posix()
    print(f"{len(folders)} task dataset(s) in {family.resolve()}: inspect them with `sb3-dora inspect {where}`")
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    from sb3_dora.data.dataset import MultiTaskDataset, load_task_datasets

    tasks = load_task_datasets(args.dir)
    MultiTaskDataset(tasks)  # the cross-task checks: one family, distinct indices, same spaces
    first = tasks[0]
    print(
        f"{resolve_data_folder(args.dir).resolve()}: {first.env_id}, {len(tasks)} task(s), storage "
        f"{first.meta['storage']}, collected by {first.meta['collection'].get('algorithm', '?')}"
    )
    header = (
        f"{'task':>4} {'log_scale':>9} {'multiplier':>10} {'transitions':>11} {'episodes':>8} "
        f"{'min return':>11} {'max return':>11}  checksum"
    )
    print(header)
    for task in tasks:
        returns = task.meta["episode_returns"]
        low, high = (f"{min(returns):11.1f}", f"{max(returns):11.1f}") if returns else (f"{'-':>11}", f"{'-':>11}")
        print(
            f"{task.task_index:>4} {task.meta['task']['log_scale']:>9.3f} {task.meta['task']['multiplier']:>10.3f} "
            f"{len(task):>11} {len(returns):>8} {low} {high}  {checksum(task.arrays)[:16]}"
        )
    return 0


def _name_list(text: str) -> list[str]:
    names = [part.strip() for part in text.split(",") if part.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated method names such as dora,escp; got {text!r}")
    return names


def _checkpoint(args: argparse.Namespace) -> dict[str, float]:
    """:return: the checkpoint frequency the command line sets (``every_steps``, ``every_minutes``), if any."""
    given = (
        ("every_steps", getattr(args, "checkpoint_every_steps", None)),
        ("every_minutes", getattr(args, "checkpoint_every_minutes", None)),
    )
    return {key: value for key, value in given if value is not None}


def _tracking(args: argparse.Namespace) -> Tracking | None:
    """:return: the W&B settings ``--track`` asks for (group: the run folder's name), or None without it.
    :raises ValueError: when wandb is missing (before any work), or a W&B option is given without ``--track``"""
    from sb3_dora import pipeline
    from sb3_dora.tracking import Tracking

    named = {"project": getattr(args, "wandb_project_name", None), "entity": getattr(args, "wandb_entity", None)}
    named = {key: value for key, value in named.items() if value is not None}
    if not getattr(args, "track", False):
        if named:
            raise ValueError(
                "--wandb-project-name and --wandb-entity say where --track sends the metrics: add --track."
            )
        return None
    return pipeline.tracking_of(args.out, Tracking(**named))


#: The stages each pipeline command runs.
COMMAND_STAGES = {
    "run": ("collect", "train", "evaluate", "report"),
    "train": ("train",),
    "evaluate": ("evaluate",),
    "report": ("report",),
}


def _cmd_run(args: argparse.Namespace) -> int:
    from sb3_dora import pipeline

    stages = COMMAND_STAGES[args.command]
    track = _tracking(args)  # a missing wandb fails before any work
    backend = _backend(args) if stages != ("report",) else None  # a missing Ray fails before any work
    out, settings = pipeline.open_run(
        args.out,
        stages,
        env_id=args.env,
        preset=args.preset,
        seeds=args.seeds,
        config=args.config,
        methods=args.methods,
        precision=args.precision,
        device=args.device,
        local=getattr(args, "backend", "local") == "local",
    )
    report = pipeline.execute(
        out,
        settings,
        stages,
        backend=backend,
        n_jobs=getattr(args, "n_jobs", 1),
        progress_bar=not args.no_progress,
        checkpoint=_checkpoint(args),
        track=track,
    )
    for method in settings.methods:
        for seed in settings.seeds:
            if "train" in stages:
                print(f"model: {pipeline.model_path(out, method, seed).resolve()}")
            if "evaluate" in stages:
                print(f"evaluation: {pipeline.eval_paths(out, method, seed)[0].resolve()}")
    if report is not None:
        print(report.read_text().split("## Encoder diagnostics")[0].rstrip())
        print(f"\nreport: {report.resolve()}\nresults: {(out / 'results.csv').resolve()}")
        print(f"figures: {(out / 'figures').resolve()}\ntraining logs: {(out / 'logs').resolve()}")
    return 0


def _cmd_experiment(args: argparse.Namespace) -> int:
    from sb3_dora.pipeline import experiments

    if args.list:
        for name, spec in experiments.load_experiments(args.experiments).items():
            print(f"{name:14} {spec.get('title', '')} ({spec.get('source', '-')})")
        return 0
    if args.name is None or args.out is None:
        raise ValueError("name an experiment and a folder: sb3-dora experiment NAME --out DIR (--list shows them)")
    track = _tracking(args)  # a missing wandb fails before any work
    if args.backend == "local":
        from sb3_dora.pipeline import check_device_here

        check_device_here(args.device)
    report = experiments.run_experiment(
        args.name,
        args.out,
        env_id=args.env,
        preset=args.preset,
        seeds=args.seeds,
        n_jobs=args.n_jobs,
        config=args.config,
        experiments=args.experiments,
        progress_bar=not args.no_progress,
        backend=args.backend,
        threads=args.threads,
        ray_address=args.ray_address,
        precision=args.precision,
        checkpoint=_checkpoint(args),
        device=args.device,
        track=track,
    )
    print(report.read_text().split("The run's full report")[0].rstrip())
    print(f"\n{args.name}: {report.resolve()}\ntable: {report.with_suffix('.csv').resolve()}")
    return 0


def _add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="where the jobs run: this machine's processes (default), or Ray tasks (pip install sb3-dora[ray])",
    )
    parser.add_argument("--ray-address", default=None, help="an existing Ray cluster's address (default: a local Ray)")


def _add_encoder_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--encoder",
        action="append",
        default=None,
        metavar="MODULE:CLASS",
        help="import a context encoder class of your own, which configs then name by its class name (repeatable; "
        "configs and saved models never import a module themselves)",
    )


def _add_track_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--track",
        action="store_true",
        help="send each training's metrics to Weights & Biases, one W&B run per method and seed in the group of the "
        "run folder's name (pip install \"sb3-dora[track]\"; W&B's variables apply, e.g. WANDB_MODE=offline)",
    )
    parser.add_argument(
        "--wandb-project-name", default=None, help="the W&B project (default: $WANDB_PROJECT, else sb3-dora)"
    )
    parser.add_argument(
        "--wandb-entity", default=None, help="the W&B entity, a user or team (default: $WANDB_ENTITY, else W&B's)"
    )


def build_parser() -> argparse.ArgumentParser:
    """:return: the parser of the ``sb3-dora`` command."""
    parser = argparse.ArgumentParser(prog="sb3-dora", description="DORA offline meta-RL for non-stationary dynamics.")
    parser.add_argument("--version", action=_PrintVersion, help="print the version and those of the main dependencies")
    commands = parser.add_subparsers(dest="command", required=True)

    collect = commands.add_parser("collect", help="collect one offline dataset per training task with SAC")
    collect.add_argument("--env", required=True, help="env id, e.g. DoraPendulumGravity-v0")
    collect.add_argument(
        "--out",
        default=None,
        help="dataset folder (created; finished tasks are kept); default: the family's Minari namespace in Minari's "
        "root (MINARI_DATASETS_PATH), e.g. sb3-dora/cheetah-gravity, each task found by minari.load_dataset",
    )
    collect.add_argument(
        "--namespace",
        default=None,
        help="the Minari namespace of the datasets' ids (and, without --out, their folder in Minari's root); "
        "default sb3-dora/<family>",
    )
    collect.add_argument("--tasks", type=_int_list, default=None, help="train task indices, e.g. 0,1,2 (default all)")
    collect.add_argument("--transitions", type=int, default=None, help="transitions per task (default: the config's)")
    collect.add_argument("--n-jobs", type=int, default=1, help="tasks collected at once (local processes or Ray)")
    collect.add_argument("--seed", type=_seed, default=0)
    collect.add_argument("--storage", choices=STORAGE_FORMATS, default="minari")
    collect.add_argument(
        "--design",
        choices=BEHAVIOUR_DESIGNS,
        default=BEHAVIOUR_DESIGNS[0],
        help="behaviour design: per-task (one SAC run per task, the paper's) or shared (one SAC run over all the "
        "tasks, the task redrawn every episode, so that the task does not identify the behaviour policy)",
    )
    collect.add_argument(
        "--shared-runs",
        type=int,
        default=1,
        help="the shared design's number of SAC runs, each recording 1/N of every task's transitions (N = the "
        "number of tasks: each run as long as a per-task run, the behaviour's quality matched)",
    )
    collect.add_argument("--config", default=None, help="rl-zoo SAC config (default: zoo_configs/sac.yml)")
    collect.add_argument("--no-progress", action="store_true", help="no progress bar")
    collect.add_argument(
        "--checkpoint-every-steps", type=_positive_int, default=None, help="SAC steps between two checkpoints of a task"
    )
    collect.add_argument(
        "--checkpoint-every-minutes",
        type=_positive_float,
        default=None,
        help="minutes between two checkpoints of a task",
    )
    _add_backend_arguments(collect)
    collect.set_defaults(func=_cmd_collect)

    inspect = commands.add_parser("inspect", help="validate a dataset folder and print a table per task")
    inspect.add_argument("dir")
    inspect.set_defaults(func=_cmd_inspect)

    stages = {
        "run": "collect, train, evaluate and report in one go (finished stages are reused)",
        "train": "train one DORA per seed on DIR/data",
        "evaluate": "evaluate each seed's model under the preset's protocols",
        "report": "rebuild DIR/report.md, results.csv, diagnostics and figures from the evaluations",
    }
    for name, help_text in stages.items():
        stage = commands.add_parser(name, help=help_text)
        stage.add_argument("--out", required=True, help="the run folder")
        stage.add_argument("--env", default=None, help="env id (default: the preset's, or the run folder's)")
        stage.add_argument(
            "--preset", default=None, help="a preset of zoo_configs/dora.yml: quickstart (default), cpu, paper"
        )
        stage.add_argument("--seeds", type=_int_list, default=None, help="training seeds, e.g. 0,1,2")
        stage.add_argument(
            "--methods",
            type=_name_list,
            default=None,
            help="methods of the config's registry, e.g. dora,escp,focal,corro,cql,oracle (default: the preset's)",
        )
        stage.add_argument("--config", default=None, help="a DORA config (default: zoo_configs/dora.yml)")
        stage.add_argument(
            "--precision",
            choices=("float32", "bfloat16"),
            default=None,
            help="training precision (default: the config's, float32); bfloat16 is mixed precision for CPUs with "
            "AMX / AVX-512 BF16 and for GPUs",
        )
        stage.add_argument("--device", default=None, help=DEVICE_HELP)
        stage.add_argument("--no-progress", action="store_true", help="no progress bars")
        _add_encoder_argument(stage)
        if name != "report":
            stage.add_argument(
                "--n-jobs",
                type=int,
                default=2,
                help="jobs at once: collection tasks, and the trainings and evaluations of the methods and seeds",
            )
            stage.add_argument(
                "--threads",
                type=int,
                default=1,
                help="torch threads of each training and evaluation (the same value gives the same numbers with "
                "any --n-jobs and --backend)",
            )
            _add_backend_arguments(stage)
        if name in ("run", "train"):
            stage.add_argument(
                "--checkpoint-every-steps",
                type=_positive_int,
                default=None,
                help="gradient steps between two checkpoints",
            )
            stage.add_argument(
                "--checkpoint-every-minutes", type=_positive_float, default=None, help="minutes between two checkpoints"
            )
            _add_track_arguments(stage)
        stage.set_defaults(func=_cmd_run)

    experiment = commands.add_parser(
        "experiment",
        help="run one of the paper's studies (zoo_configs/experiments.yml: table1 ... omrl-context) with the paper's "
        "values beside ours",
    )
    experiment.add_argument("name", nargs="?", default=None, help="the experiment, e.g. no-debias (--list shows all)")
    experiment.add_argument("--list", action="store_true", help="list the experiments and exit")
    experiment.add_argument("--out", default=None, help="the run folder (experiments may share one)")
    experiment.add_argument("--env", default=None, help="env id (default: the preset's)")
    experiment.add_argument("--preset", default="quickstart", help="the budget: a preset of zoo_configs/dora.yml")
    experiment.add_argument("--seeds", type=_int_list, default=None, help="training seeds, e.g. 0,1,2")
    experiment.add_argument("--config", default=None, help="a DORA config (default: zoo_configs/dora.yml)")
    experiment.add_argument(
        "--experiments", default=None, help="an experiments file (default: zoo_configs/experiments.yml)"
    )
    experiment.add_argument("--precision", choices=("float32", "bfloat16"), default=None, help="training precision")
    experiment.add_argument("--device", default=None, help=DEVICE_HELP)
    experiment.add_argument("--n-jobs", type=int, default=2, help="jobs at once")
    experiment.add_argument("--threads", type=int, default=1, help="torch threads of each job")
    experiment.add_argument(
        "--checkpoint-every-steps", type=_positive_int, default=None, help="steps between checkpoints"
    )
    experiment.add_argument(
        "--checkpoint-every-minutes", type=_positive_float, default=None, help="minutes between checkpoints"
    )
    experiment.add_argument("--no-progress", action="store_true", help="no progress bars")
    _add_encoder_argument(experiment)
    _add_backend_arguments(experiment)
    _add_track_arguments(experiment)
    experiment.set_defaults(func=_cmd_experiment)
    return parser


def _stop_on_sigterm(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


@contextmanager
def _sigterm_as_ctrl_c() -> Iterator[None]:
    """SIGTERM (what ``kill``, schedulers and container runtimes send) stops a command as Ctrl-C does, so that its
    backend stops the jobs it runs elsewhere (worker processes are sent SIGTERM, and each training or collection
    task writes its checkpoint first; Ray tasks are cancelled) instead of the command dying at once and leaving
    them running. Inside a training or collection task of this process the checkpointer's own handler takes the
    signal."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _stop_on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line.

    :param argv: the arguments, default ``sys.argv[1:]``
    :return: the exit code: 0 on success, 1 for invalid data or arguments, 130 when interrupted (Ctrl-C, SIGTERM)
    """
    args = build_parser().parse_args(argv)
    try:
        for spec in getattr(args, "encoder", None) or ():
            import_encoder(spec)
        out = getattr(args, "out", None)
        if out is not None and Path(out).exists() and not Path(out).is_dir():
            raise ValueError(f"--out {out} is a file, not a folder: give a folder (it is made when missing).")
        with _sigterm_as_ctrl_c():
            return args.func(args)
    except (DatasetError, ValueError) as error:
        print(f"sb3-dora {args.command}: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as interrupt:
        if str(interrupt):  # a training's or a collection task's TrainingInterrupted: where its checkpoint is
            print(f"sb3-dora {args.command}: {interrupt}", file=sys.stderr)
        print(
            f"sb3-dora {args.command}: interrupted; finished tasks are kept (datasets, models, evaluations) and "
            "unfinished trainings and collection tasks go on from their checkpoints: run the same command to go on.",
            file=sys.stderr,
        )
        return 130


if __name__ == "__main__":
    sys.exit(main())
