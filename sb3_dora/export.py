"""Shareable models: one trained model of a run folder packaged in rl-zoo3's layout, with a model card.

``export_model`` writes, for the model of one method and seed of an ``sb3-dora run`` folder::

    OUT/dora/ENV_1/ENV.zip          the model (rl-zoo3's name for a final model)
    OUT/dora/ENV_1/ENV/config.yml   its constructor arguments and budgets, plain YAML
    OUT/dora/ENV_1/results.csv      the run's evaluation episodes of that method and seed
    OUT/dora/ENV_1/README.md        a model card (Hugging Face's metadata header, as huggingface_sb3 writes it)

so that rl-zoo3's ``enjoy`` replays it (``python -m sb3_dora.zoo enjoy --algo dora --env ENV -f OUT``), and
:func:`load_exported` reads it back.

:func:`push_to_hub` uploads the experiment folder's files to the top of a Hugging Face Hub model repo (as
huggingface_sb3 lays out a model: the zip and the card at the top, where the Hub shows the card), and
:func:`load_exported` also takes that repo's id (``USER/NAME``), read through huggingface_hub's cache (and so
offline with ``HF_HUB_OFFLINE=1`` once downloaded). Both need huggingface_hub (``pip install "sb3-dora[hub]"``).
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd
import yaml

from sb3_dora.atomic import written_atomically
from sb3_dora.config import path_inside

if TYPE_CHECKING:
    from sb3_dora.pipeline.run_settings import RunSettings

#: rl-zoo3's folder of an algorithm's runs: every exported model sits in the ``dora`` one (Prompt-DT included:
#: ``python -m sb3_dora.zoo`` registers DORA under that name; :func:`load_exported` picks the class itself).
ZOO_ALGO = "dora"


def exported_folder(out: str | os.PathLike, env_id: str) -> Path:
    """:return: the experiment folder of an exported model (rl-zoo3's ``logs/ALGO/ENV_1``)."""
    return Path(out) / ZOO_ALGO / f"{env_id}_1"


def export_model(run: str | os.PathLike, method: str, seed: int, out: str | os.PathLike) -> Path:
    """Package the model of one method and seed of a run folder in rl-zoo3's layout, with a model card.

    :param run: an ``sb3-dora run`` folder whose model has been trained (and, for the card's results, evaluated)
    :param method: one of the run's methods
    :param seed: one of its seeds
    :param out: the folder to write (created; an earlier export of the same env there is replaced)
    :return: the experiment folder (``OUT/dora/ENV_1``)
    :raises ValueError: if the run has no such method or trained model
    """
    from sb3_dora import pipeline
    from sb3_dora.pipeline.run_settings import thaw

    run = Path(run)
    settings = pipeline.read_settings(run)
    model = pipeline.model_path(run, method, seed)
    if method not in settings.methods or not model.is_file():
        raise ValueError(
            f"{run} has no trained model of method {method!r} and seed {seed} (it runs "
            f"{', '.join(settings.methods)}, seeds {list(settings.seeds)}): train it with "
            f"`sb3-dora train --out {run} --methods {method} --seeds {seed}`."
        )
    env_id = settings.env_id
    folder = exported_folder(out, env_id)
    config = {
        "algorithm": pipeline.method_algorithm(settings, method).__name__,
        "method": method,
        "seed": seed,
        "n_timesteps": settings.n_timesteps,
        "collect": thaw(settings.collect),
        "preset": settings.preset,
        **pipeline.method_settings(settings, method),
    }
    episodes = _episodes(run, method, seed)
    files = {
        path_inside(folder, f"{env_id}.zip"): lambda tmp: shutil.copyfile(model, tmp),
        path_inside(folder, env_id, "config.yml"): lambda tmp: tmp.write_text(yaml.safe_dump(config, sort_keys=True)),
        path_inside(folder, "README.md"): lambda tmp: tmp.write_text(model_card(settings, method, seed, episodes)),
    }
    if episodes is not None:
        files[path_inside(folder, "results.csv")] = lambda tmp: episodes.to_csv(tmp, index=False)
    for path, write in files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        with written_atomically(path) as tmp:
            write(tmp)
    return folder


def _episodes(run: Path, method: str, seed: int) -> pd.DataFrame | None:
    """:return: the run's evaluation episodes of one method and seed, or None before ``report`` made them."""
    results = run / "results.csv"
    if not results.is_file():
        return None
    frame = pd.read_csv(results)
    frame = frame[(frame["method"] == method) & (frame["seed"] == seed)]
    return frame if len(frame) else None


def model_card(settings: RunSettings, method: str, seed: int, episodes: pd.DataFrame | None) -> str:
    """The README.md of an exported model: Hugging Face's metadata header and what the model is and did.

    :param settings: the run's settings
    :param method: the exported method
    :param seed: its seed
    :param episodes: its evaluation episodes (``results.csv`` rows), or None
    :return: the markdown
    """
    env_id = settings.env_id
    rows = [] if episodes is None else sorted(episodes.groupby("protocol", sort=False))
    metrics = [
        {"type": f"normalized_return_{protocol}", "value": f"{frame['normalized_return'].mean():.1f}"}
        for protocol, frame in rows
    ]
    header = {
        "library_name": "stable-baselines3",
        "tags": [env_id, "offline-reinforcement-learning", "meta-reinforcement-learning", "sb3-dora", method],
        "model-index": [
            {
                "name": method,
                "results": [
                    {
                        "task": {"type": "reinforcement-learning", "name": "reinforcement-learning"},
                        "dataset": {"name": env_id, "type": env_id},
                        "metrics": metrics,
                    }
                ],
            }
        ],
    }
    collect = settings.collect
    transitions = collect.get("transitions", "the config's")
    lines = [
        "---",
        yaml.safe_dump(header, sort_keys=False).rstrip(),
        "---",
        "",
        f"# {method} on {env_id} (sb3-dora)",
        "",
        f"An offline meta-RL policy of [sb3-dora](https://pypi.org/project/sb3-dora/): method `{method}`, seed "
        f"{seed}, trained for {settings.n_timesteps} gradient steps on the {collect.get('design', 'per-task')} "
        f"behaviour data of {env_id}'s training tasks ({transitions} SAC "
        f"transitions per task, preset `{settings.preset}`). Its settings are in `{env_id}/config.yml`.",
        "",
        "## Use",
        "",
        "```python",
        "from sb3_dora.export import load_exported",
        "",
        'model = load_exported("THIS_FOLDER")  # or the Hub id USER/NAME; reads no pickled code: see sb3_dora.trust',
        "action, state = model.predict(obs, state=state, episode_start=episode_start, deterministic=True)",
        "```",
        "",
        f"or replay it with rl-zoo3: `python -m sb3_dora.zoo enjoy --algo {ZOO_ALGO} --env {env_id} -f THIS_FOLDER "
        "--exp-id 1 --no-render`.",
        "",
        "## Evaluation",
        "",
    ]
    if not rows:
        lines.append("Not evaluated when exported.")
    else:
        lines += [
            "Normalised return (0 = the data's worst finished episode, 100 = its best) and raw return, mean over "
            "the test episodes of each protocol of the run:",
            "",
            "| protocol | episodes | normalised return | return |",
            "|---|---|---|---|",
            *(
                f"| {protocol} | {len(frame)} | {frame['normalized_return'].mean():.1f} | "
                f"{frame['return'].mean():.1f} |"
                for protocol, frame in rows
            ),
        ]
    return "\n".join(lines) + "\n"


def _export_files(env_id: str) -> dict[str, str]:
    """:return: the files every exported model has in its experiment folder (and at the top of a Hub repo it was
    pushed to), each with what it is; ``results.csv`` (the run's evaluation episodes) joins them when the run had
    been evaluated."""
    return {f"{env_id}.zip": "the model", f"{env_id}/config.yml": "its settings", "README.md": "the model card"}


#: What :func:`load_exported` downloads of a Hub repo: an export's files, not the videos or logs a repo may hold.
HUB_FILES = ["*.zip", "*/config.yml", "README.md", "results.csv"]

#: A Hub repo id as :func:`push_to_hub` and :func:`load_exported` take it, ``USER/NAME``; huggingface_hub's own
#: check then refuses the rest of what the Hub does not allow (``--``, ``..``, a name ending in ``.git``).
_REPO_ID = re.compile(r"[\w.-]+/[\w.-]+")

_EXPORT_COMMAND = "python -m sb3_dora.zoo export --run RUN --method METHOD --seed SEED --out"


def _experiments(folder: Path) -> list[tuple[Path, str]]:
    """The exports a folder holds, each as its experiment folder and env id: an experiment folder
    (``OUT/dora/ENV_1``) holds its env's; an export's folder (``OUT``), those of its ``dora/ENV_1`` folders; a
    downloaded Hub repo (an experiment folder's files at its top, :func:`push_to_hub`), each ``ENV.zip`` that has
    an ``ENV/config.yml`` beside it (rl-zoo3's checkpoints and other zips have none)."""
    if folder.name.endswith("_1"):
        return [(folder, folder.name[: -len("_1")])]
    if (folder / ZOO_ALGO).is_dir():
        return [(experiment, experiment.name[: -len("_1")]) for experiment in sorted((folder / ZOO_ALGO).glob("*_1"))]
    return [
        (folder, zip_file.stem)
        for zip_file in sorted(folder.glob("*.zip"))
        if (folder / zip_file.stem / "config.yml").is_file()
    ]


def _hub() -> Any:
    """:return: the huggingface_hub module. :raises ImportError: without it, saying how to install it."""
    try:
        import huggingface_hub
    except ImportError as error:
        raise ImportError(
            'Sharing models through the Hugging Face Hub needs huggingface_hub: pip install "sb3-dora[hub]"'
        ) from error
    return huggingface_hub


def _repo_id_problem(repo_id: str) -> str | None:
    """:return: why ``repo_id`` is no Hub repo id ``USER/NAME`` (huggingface_hub's reason where it has one), or
    None when it is one."""
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    if not _REPO_ID.fullmatch(repo_id):
        return "not of the form USER/NAME"
    try:
        validate_repo_id(repo_id)
    except HFValidationError as error:
        return str(error)
    return None


def _complete_export(folder: Path) -> tuple[Path, str]:
    """The one exported model a folder holds, checked complete (model, settings and card).

    :return: its experiment folder and env id
    :raises ValueError: naming what is missing and the command that writes it
    """
    if not folder.is_dir():
        raise ValueError(f"{folder} is no folder: export a model there first with `{_EXPORT_COMMAND} {folder}`.")
    exports = _experiments(folder)
    if not exports:
        raise ValueError(f"{folder} holds no exported model: write one with `{_EXPORT_COMMAND} {folder}`.")
    if len(exports) > 1:
        raise ValueError(
            f"{folder} holds {len(exports)} exported models ({', '.join(env for _, env in exports)}): push one "
            f"experiment folder, such as {exports[0][0]}."
        )
    experiment, env_id = exports[0]
    missing = [f"{name} ({what})" for name, what in _export_files(env_id).items() if not (experiment / name).is_file()]
    if missing:
        out = experiment.parent.parent if experiment.parent.name == ZOO_ALGO else "OUT"
        raise ValueError(
            f"{experiment} is an incomplete export: it lacks {', '.join(missing)}. Export the model again with "
            f"`{_EXPORT_COMMAND} {out}`."
        )
    return experiment, env_id


def push_to_hub(
    folder: str | os.PathLike,
    repo_id: str,
    *,
    token: str | None = None,
    private: bool = False,
    commit_message: str = "Upload an sb3-dora model",
) -> str:
    """Upload a model exported by :func:`export_model` to a Hugging Face Hub model repo, created if missing
    (``HfApi.create_repo`` then ``upload_folder``, as huggingface_sb3's and rl-zoo3's ``push_to_hub`` do).

    The repo gets the files of the experiment folder at its top, as huggingface_sb3 lays out a model:
    ``ENV.zip``, ``ENV/config.yml``, ``README.md`` (the card, which the Hub shows and reads the metadata of) and
    ``results.csv`` when the run had been evaluated; nothing else of the folder goes. The same commit deletes the
    zips, ``*/config.yml`` and ``results.csv`` an earlier push left in the repo, so that it holds one model, the
    one :func:`load_exported` then reads from its id; its other files stay.

    :param folder: an export's folder (``OUT`` of ``python -m sb3_dora.zoo export``, holding one model) or its
        experiment folder (``OUT/dora/ENV_1``)
    :param repo_id: the model repo, ``USER/NAME`` (or ``ORG/NAME``)
    :param token: a Hub token with write access (default: huggingface_hub's own, from ``hf auth login`` or
        ``HF_TOKEN``)
    :param private: create the repo private (an existing repo keeps its visibility)
    :param commit_message: the upload's commit message
    :return: the repo's URL
    :raises ValueError: before any network call, if the folder holds no complete export (model, settings and card)
        or ``repo_id`` is no repo id
    :raises ImportError: without huggingface_hub
    """
    experiment, env_id = _complete_export(Path(folder))
    hub = _hub()
    problem = _repo_id_problem(repo_id)
    if problem is not None:
        raise ValueError(f"{repo_id!r} is no Hub repo id ({problem}): give USER/NAME (or ORG/NAME).")
    uploaded = [name for name in [*_export_files(env_id), "results.csv"] if (experiment / name).is_file()]
    api = hub.HfApi(token=token)
    url = api.create_repo(repo_id=repo_id, repo_type="model", private=private, exist_ok=True)
    api.upload_folder(
        repo_id=url.repo_id,
        repo_type="model",
        folder_path=experiment,
        allow_patterns=uploaded,
        delete_patterns=["*.zip", "*/config.yml", "results.csv"],
        commit_message=commit_message,
    )
    return str(url)


def _export_source(source: str | os.PathLike) -> tuple[Path, str]:
    """The local folder of what :func:`load_exported` was given, and how to name it in messages.

    :return: ``source`` itself when it exists, else the downloaded snapshot of the Hub repo it names
    :raises ValueError: if it is neither, or the Hub (or, offline, its cache) has no such repo
    """
    path = Path(source)
    if path.exists():
        return path, str(path)
    hint = (
        f"give the folder of an export (`{_EXPORT_COMMAND} DIR`) or the id of a Hub repo it was pushed to "
        "(`python -m sb3_dora.zoo push --folder DIR --repo-id USER/NAME`)"
    )
    if not isinstance(source, str):
        raise ValueError(f"{source} does not exist: {hint}.")
    if not _REPO_ID.fullmatch(source):
        raise ValueError(f"{source} is neither an existing folder nor a Hub repo id (USER/NAME): {hint}.")
    hub = _hub()
    problem = _repo_id_problem(source)
    if problem is not None:
        raise ValueError(f"{source} is neither an existing folder nor a valid Hub repo id ({problem}): {hint}.")
    from huggingface_hub.utils import HfHubHTTPError, LocalEntryNotFoundError

    try:
        # The cache (HF_HUB_CACHE) serves what it holds of the repo's latest commit, and alone with HF_HUB_OFFLINE=1.
        snapshot = hub.snapshot_download(source, repo_type="model", allow_patterns=HUB_FILES, library_name="sb3-dora")
    except (HfHubHTTPError, LocalEntryNotFoundError) as error:
        reason = str(error).strip().splitlines()[0]
        raise ValueError(
            f"{source} is no existing folder, and the Hub gave no model repo of that id ({type(error).__name__}: "
            f"{reason}): {hint}; a private repo needs your token (`hf auth login`, or HF_TOKEN), and offline "
            "(HF_HUB_OFFLINE=1) only a repo already downloaded loads."
        ) from error
    return Path(snapshot), f"{source} (downloaded to {snapshot})"


def load_exported(source: str | os.PathLike, env_id: str | None = None, **kwargs: Any) -> Any:
    """Load a model exported by :func:`export_model`, with the class that saved it, reading no pickled code.

    :param source: the export's folder (``OUT``), its experiment folder (``OUT/dora/ENV_1``), or, when no such
        folder exists, the id ``USER/NAME`` of a Hub repo :func:`push_to_hub` uploaded it to: that repo is read
        through huggingface_hub's cache (``snapshot_download``: downloaded once, and read from the cache alone with
        ``HF_HUB_OFFLINE=1``; a private repo needs your ``hf auth login`` or ``HF_TOKEN``). A ``Path`` is always a
        folder.
    :param env_id: the env, when ``OUT`` holds exports of several
    :param kwargs: passed to the class's ``load`` (``device=``, ``env=``)
    :return: the model (a :class:`~sb3_dora.DORA` or a :class:`~sb3_dora.PromptDT`)
    :raises ValueError: if the source is neither a folder nor a Hub repo id (or the Hub has no such repo), or it
        holds no exported model, or several and ``env_id`` is not given
    :raises ImportError: for a Hub id, without huggingface_hub
    """
    from sb3_dora import DORA, PromptDT
    from sb3_dora.offline import saved_policy_class

    folder, name = _export_source(source)
    found = [
        zip_file
        for experiment, env in _experiments(folder)
        if (zip_file := experiment / f"{env}.zip").is_file() and (env_id is None or env == env_id)
    ]
    if len(found) != 1:
        hint = f"pass env_id= one of {', '.join(p.stem for p in found)}" if found else "give the folder of an export"
        raise ValueError(f"{name} holds {len(found)} exported models: {hint} (`python -m sb3_dora.zoo export`).")
    # The same reader for a downloaded repo as for a local folder: its pickled fields go through sb3_dora.trust.
    saved = saved_policy_class(found[0])
    cls = PromptDT if saved is not None and saved[0] == "sb3_dora.promptdt.policies" else DORA
    return cls.load(found[0], **kwargs)
