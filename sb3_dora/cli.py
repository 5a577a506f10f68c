"""The ``sb3-dora`` command line."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from sb3_dora.data.storage import BEHAVIOUR_DESIGNS, STORAGE_FORMATS, DatasetError, checksum
from sb3_dora.encoders.base import import_encoder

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
    )
    print(
        f"{len(folders)} task dataset(s) in {Path(args.out).resolve()}: inspect them with `sb3-dora inspect {args.out}`"
    )
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    from sb3_dora.data.dataset import MultiTaskDataset, load_task_datasets

    tasks = load_task_datasets(args.dir)
    MultiTaskDataset(tasks)  # the cross-task checks: one family, distinct indices, same spaces
    first = tasks[0]
    print(
        f"{Path(args.dir).resolve()}: {first.env_id}, {len(tasks)} task(s), storage {first.meta['storage']}, "
        f"collected by {first.meta['collection'].get('algorithm', '?')}"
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


def _run_settings(args: argparse.Namespace) -> tuple[Path, dict]:
    """The run folder's settings: the saved ones, or new ones from --preset / --env (``run`` always resolves)."""
    from sb3_dora import pipeline

    out = Path(args.out)
    existing = args.command != "run" and args.preset is None and args.env is None
    if existing:
        settings = _saved_settings(args, out)
    else:
        settings = pipeline.resolve_settings(
            args.env, args.preset or "quickstart", args.seeds, args.config, args.methods, args.precision, args.device
        )
    if args.command != "report" and args.backend == "local":  # before the folder is made or anything runs
        pipeline.check_device_here(settings["dora"].get("device"))
    if existing:
        return out, settings
    if args.command == "run":
        pipeline.check_report_requirements(settings)  # before minutes of work, not after them
    elif not (out / "data").is_dir():  # a stage of a run that has no data yet: nothing to write run.json for
        raise ValueError(
            f"No data in {out / 'data'}: `sb3-dora {args.command}` works on a run's collected data; start the run "
            f"with `sb3-dora run --out {out} --preset {settings['preset']}` (it collects first)."
        )
    return pipeline.prepare_run(out, settings), settings


def _saved_settings(args: argparse.Namespace, out: Path) -> dict:
    """The settings of an existing run folder, with the command line's seeds and methods; other precision or
    device refused."""
    from sb3_dora import pipeline

    settings = pipeline.read_settings(out)  # a stage of an existing run (raises if DIR is not one)
    if args.seeds is not None:
        settings["seeds"] = args.seeds
    for key, given, default in (("precision", args.precision, "float32"), ("device", args.device, "auto")):
        ran = settings["dora"].get(key, default)
        if given is not None and given != ran:
            raise ValueError(
                f"{out} was run with {key} {ran!r}, not {given!r}: leave --{key} out to go on with it, or use "
                "another --out."
            )
    if args.methods is not None:
        missing = [m for m in args.methods if m not in settings["methods"]]
        if missing:
            raise ValueError(
                f"{out} has not run {', '.join(missing)} (it has {', '.join(settings['methods'])}): add them "
                f"with `sb3-dora run --out {out} --preset {settings['preset']} --methods {','.join(args.methods)}`."
            )
        settings["methods"] = {m: settings["methods"][m] for m in args.methods}
    return settings


def _checkpoint(args: argparse.Namespace) -> dict[str, float]:
    """:return: the checkpoint frequency the command line sets (``every_steps``, ``every_minutes``), if any."""
    given = (
        ("every_steps", getattr(args, "checkpoint_every_steps", None)),
        ("every_minutes", getattr(args, "checkpoint_every_minutes", None)),
    )
    return {key: value for key, value in given if value is not None}


def _cmd_run(args: argparse.Namespace) -> int:
    from sb3_dora import pipeline

    backend = _backend(args) if args.command != "report" else None  # a missing Ray fails before any work
    out, settings = _run_settings(args)
    if args.command == "report":
        pipeline.check_report_requirements(settings)
    progress = not args.no_progress
    if args.command == "run":
        pipeline.collect_stage(out, settings, n_jobs=args.n_jobs, progress_bar=progress, backend=backend)
    runs = [(method, seed) for method in settings["methods"] for seed in settings["seeds"]]
    checkpoint = _checkpoint(args)
    stages = {"run": ("train", "evaluate"), "train": ("train",), "evaluate": ("evaluate",)}.get(args.command, ())
    if stages:
        pipeline.run_stages(out, settings, stages, backend, progress_bar=progress, checkpoint=checkpoint)
        for method, seed in runs:
            if "train" in stages:
                print(f"model: {pipeline.model_path(out, method, seed).resolve()}")
            if "evaluate" in stages:
                print(f"evaluation: {pipeline.eval_paths(out, method, seed)[0].resolve()}")
    if args.command in ("run", "report"):
        report = pipeline.report_stage(out, settings)
        print(report.read_text().split("## Encoder diagnostics")[0].rstrip())
        print(f"\nreport: {report.resolve()}\nresults: {(out / 'results.csv').resolve()}")
        print(f"figures: {(out / 'figures').resolve()}\ntraining logs: {(out / 'logs').resolve()}")
    return 0


def _cmd_experiment(args: argparse.Namespace) -> int:
    from sb3_dora import experiments

    if args.list:
        for name, spec in experiments.load_experiments(args.experiments).items():
            print(f"{name:14} {spec.get('title', '')} ({spec.get('source', '-')})")
        return 0
    if args.name is None or args.out is None:
        raise ValueError("name an experiment and a folder: sb3-dora experiment NAME --out DIR (--list shows them)")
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


def build_parser() -> argparse.ArgumentParser:
    """:return: the parser of the ``sb3-dora`` command."""
    parser = argparse.ArgumentParser(prog="sb3-dora", description="DORA offline meta-RL for non-stationary dynamics.")
    parser.add_argument("--version", action=_PrintVersion, help="print the version and those of the main dependencies")
    commands = parser.add_subparsers(dest="command", required=True)

    collect = commands.add_parser("collect", help="collect one offline dataset per training task with SAC")
    collect.add_argument("--env", required=True, help="env id, e.g. DoraPendulumGravity-v0")
    collect.add_argument("--out", required=True, help="dataset folder (created; finished tasks are kept)")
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
