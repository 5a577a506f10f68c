"""rl-zoo3 with DORA: ``python -m sb3_dora.zoo train|enjoy [rl-zoo3's arguments] [--preset NAME]``,
``python -m sb3_dora.zoo export --run RUN --method M --seed S --out DIR`` and
``python -m sb3_dora.zoo push --folder DIR --repo-id USER/NAME`` (to the Hugging Face Hub; :mod:`sb3_dora.export`).

The module registers ``dora`` in rl-zoo3's algorithms and the env package in Gymnasium's registry, then runs
rl-zoo3's own ``train`` or ``enjoy`` with the remaining arguments::

    python -m sb3_dora.zoo train --algo dora --env DoraPendulumGravity-v0 --conf-file zoo_configs/dora.yml
    python -m sb3_dora.zoo enjoy --algo dora --env DoraPendulumGravity-v0 -f logs/ --no-render

DORA learns offline: the config's ``dataset`` (or ``--hyperparams dataset:"'DIR'"``) names the folder written by
``sb3-dora collect``; rl-zoo3's env gives only the spaces and the evaluation env, and ``n_timesteps`` counts CQL
gradient steps. ``--conf-file`` defaults to the packaged ``zoo_configs/dora.yml``; ``--preset NAME`` applies one
of its presets' ``dora`` entries (e.g. ``quickstart``) before rl-zoo3 reads it.

rl-zoo3's ``--save-freq N`` writes checkpoints (every DORA save carries its training state) and
``--trained-agent logs/dora/ENV_1/rl_model_N_steps.zip -n REMAINING`` goes on from one exactly (rl-zoo3 counts
the steps anew, so ``-n`` is the number of steps that remain).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from sb3_dora.config import default_config_path, load_hyperparams
from sb3_dora.data.storage import DatasetError, family_namespace, resolve_data_folder


def register() -> None:
    """Make ``--algo dora`` and the ``Dora*`` env ids known to rl-zoo3 (idempotent).

    :raises ImportError: without rl-zoo3 (``pip install "sb3-dora[zoo]"``)
    """
    try:
        from rl_zoo3 import ALGOS
    except ImportError as error:
        raise ImportError('The rl-zoo3 integration needs rl-zoo3: pip install "sb3-dora[zoo]"') from error
    import nonstationary_envs  # noqa: F401  (registers the env ids)
    from sb3_dora import DORA

    ALGOS["dora"] = DORA


def _option(argv: list[str], *names: str) -> str | None:
    """The value of the last ``--name value`` or ``--name=value`` among ``names`` in argv."""
    value = None
    for i, arg in enumerate(argv):
        for name in names:
            if arg == name and i + 1 < len(argv):
                value = argv[i + 1]
            elif arg.startswith(name + "="):
                value = arg.split("=", 1)[1]
    return value


def _custom_dataset(argv: list[str]) -> str | None:
    """A ``dataset`` given through rl-zoo3's ``--hyperparams`` / ``-params`` (values are Python literals)."""
    for i, arg in enumerate(argv):
        if arg in ("-params", "--hyperparams"):
            for item in argv[i + 1 :]:
                if item.startswith("-"):
                    break
                key, _, value = item.partition(":")
                if key == "dataset":
                    return str(yaml.safe_load(value))
    return None


def prepare_train_arguments(argv: Sequence[str], workdir: str) -> list[str]:
    """rl-zoo3 ``train`` arguments with the DORA config resolved: the packaged config by default, a preset
    applied (written to ``workdir``), and the dataset checked.

    :param argv: the command line after ``train``
    :param workdir: where a preset's merged config is written
    :return: the arguments to hand to rl-zoo3
    :raises SystemExit: with a message saying how to collect it, when the dataset is missing
    """
    argv = list(argv)
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--preset", default=None)
    known, argv = parser.parse_known_args(argv)
    if _option(argv, "--algo") is None:
        argv += ["--algo", "dora"]
    env_id = _option(argv, "--env")
    config = _option(argv, "--conf-file", "-conf")
    if config is None:
        config = str(default_config_path("dora"))
        argv += ["--conf-file", config]
    if env_id is None or _option(argv, "--algo") != "dora":
        return argv  # rl-zoo3 reports what is missing, or trains another algorithm as usual
    entry: dict[str, Any] = load_hyperparams(env_id, config)
    if known.preset is not None:
        from sb3_dora.pipeline import load_presets, merge

        presets = load_presets(config)
        if known.preset not in presets:
            raise SystemExit(f"Unknown preset {known.preset!r}: {config} defines {', '.join(presets)}.")
        # Merged key by key as `sb3-dora run` merges it: a preset's policy_kwargs keeps the env's other entries.
        entry = merge(entry, presets[known.preset].get("dora") or {})
        merged = Path(workdir) / f"dora_{known.preset}.yml"
        merged.write_text(yaml.safe_dump({env_id: entry}, sort_keys=False))
        argv[argv.index(config)] = str(merged)
    dataset = _custom_dataset(argv) or entry.get("dataset")
    try:
        if dataset is None:
            raise DatasetError("no dataset")
        resolve_data_folder(dataset)
    except DatasetError:
        raise SystemExit(
            f"No offline dataset for {env_id} at {dataset}: collect it with "
            f"`sb3-dora collect --env {env_id} --out {dataset or 'data/' + env_id}`, or point the config's "
            "`dataset:` (or --hyperparams dataset:\"'DIR'\") at a collected folder or a Minari namespace "
            f"(`sb3-dora collect --env {env_id}` writes {family_namespace(env_id)})."
        ) from None
    return argv


def main(argv: Sequence[str] | None = None) -> None:
    """Run rl-zoo3's ``train`` or ``enjoy`` with DORA registered, or ``export`` / ``push`` a model.

    :param argv: ``["train" | "enjoy", *rl-zoo3 arguments]``, ``["export" | "push", *their arguments]``; default
        ``sys.argv[1:]``
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("train", "enjoy", "export", "push"):
        raise SystemExit(
            "usage: python -m sb3_dora.zoo train|enjoy [rl-zoo3 arguments] [--preset NAME]\n"
            "       python -m sb3_dora.zoo export --run RUN --method METHOD --seed SEED --out DIR\n"
            "       python -m sb3_dora.zoo push --folder DIR --repo-id USER/NAME [--private] [--token TOKEN]"
        )
    command, rest = argv[0], argv[1:]
    if command in ("export", "push"):
        (_export if command == "export" else _push)(rest)
        return
    register()
    with tempfile.TemporaryDirectory() as workdir:
        if command == "train":
            rest = prepare_train_arguments(rest, workdir)
            from rl_zoo3.train import train as zoo_command
        else:
            if _option(rest, "--algo") is None:
                rest += ["--algo", "dora"]
            from rl_zoo3.enjoy import enjoy as zoo_command
        saved_argv = sys.argv
        sys.argv = [f"sb3_dora.zoo {command}", *rest]  # rl-zoo3's commands read sys.argv
        try:
            zoo_command()
        finally:
            sys.argv = saved_argv


def _export(argv: list[str]) -> None:
    """``export``: one model of an ``sb3-dora run`` folder in rl-zoo3's layout (:mod:`sb3_dora.export`)."""
    from sb3_dora.export import export_model

    parser = argparse.ArgumentParser(prog="python -m sb3_dora.zoo export", description=export_model.__doc__)
    parser.add_argument("--run", required=True, help="an sb3-dora run folder")
    parser.add_argument("--method", default="dora", help="one of the run's methods (default dora)")
    parser.add_argument("--seed", type=int, default=0, help="one of the run's seeds (default 0)")
    parser.add_argument("--out", required=True, help="the folder to write (rl-zoo3's -f folder)")
    args = parser.parse_args(argv)
    try:
        folder = export_model(args.run, args.method, args.seed, args.out)
    except ValueError as error:
        raise SystemExit(f"python -m sb3_dora.zoo export: error: {error}") from None
    print(f"exported: {folder.resolve()}")
    print(f"replay: python -m sb3_dora.zoo enjoy --algo dora --env {folder.name[:-2]} -f {args.out} --exp-id 1")


def _push(argv: list[str]) -> None:
    """``push``: an exported model to a Hugging Face Hub model repo (:func:`sb3_dora.export.push_to_hub`)."""
    from sb3_dora.export import push_to_hub

    parser = argparse.ArgumentParser(prog="python -m sb3_dora.zoo push", description=push_to_hub.__doc__)
    parser.add_argument("--folder", required=True, help="an export's folder (export's --out) or its dora/ENV_1")
    parser.add_argument("--repo-id", required=True, help="the Hub model repo, USER/NAME (created if missing)")
    parser.add_argument("--private", action="store_true", help="create the repo private")
    parser.add_argument(
        "--token", default=None, help="a Hub token with write access (default: `hf auth login`'s, or HF_TOKEN)"
    )
    args = parser.parse_args(argv)
    prefix = "python -m sb3_dora.zoo push: error"
    try:
        url = push_to_hub(args.folder, args.repo_id, token=args.token, private=args.private)
    except (ValueError, ImportError) as error:
        raise SystemExit(f"{prefix}: {error}") from None
    except OSError as error:
        from huggingface_hub.utils import HfHubHTTPError, LocalTokenNotFoundError

        if not isinstance(error, (HfHubHTTPError, LocalTokenNotFoundError)):
            raise
        # The Hub's refusals (no token, no write access, a name taken): its own words, and how to authenticate.
        raise SystemExit(
            f"{prefix}: the Hub refused the upload to {args.repo_id} ({error}). Log in with `hf auth login` (or "
            "set HF_TOKEN, or pass --token) with a token that may write to that namespace."
        ) from None
    print(f"pushed: {url}")
    print(f'load: sb3_dora.export.load_exported("{args.repo_id}")')


if __name__ == "__main__":
    main()
