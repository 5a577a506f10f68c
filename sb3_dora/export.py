"""Shareable models: one trained model of a run folder packaged in rl-zoo3's layout, with a model card.

``export_model`` writes, for the model of one method and seed of an ``sb3-dora run`` folder::

    OUT/dora/ENV_1/ENV.zip          the model (rl-zoo3's name for a final model)
    OUT/dora/ENV_1/ENV/config.yml   its constructor arguments and budgets, plain YAML
    OUT/dora/ENV_1/results.csv      the run's evaluation episodes of that method and seed
    OUT/dora/ENV_1/README.md        a model card (Hugging Face's metadata header, as huggingface_sb3 writes it)

so that rl-zoo3's ``enjoy`` replays it (``python -m sb3_dora.zoo enjoy --algo dora --env ENV -f OUT``), and
:func:`load_exported` reads it back. Uploading the folder to the Hugging Face Hub is not part of this module.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import pandas as pd
import yaml

from sb3_dora.atomic import written_atomically
from sb3_dora.config import path_inside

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

    run = Path(run)
    settings = pipeline.read_settings(run)
    model = pipeline.model_path(run, method, seed)
    if method not in settings["methods"] or not model.is_file():
        raise ValueError(
            f"{run} has no trained model of method {method!r} and seed {seed} (it runs "
            f"{', '.join(settings['methods'])}, seeds {settings['seeds']}): train it with "
            f"`sb3-dora train --out {run} --methods {method} --seeds {seed}`."
        )
    env_id = settings["env_id"]
    folder = exported_folder(out, env_id)
    config = {
        "algorithm": pipeline.method_algorithm(settings, method).__name__,
        "method": method,
        "seed": seed,
        "n_timesteps": settings["n_timesteps"],
        "collect": settings["collect"],
        "preset": settings["preset"],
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


def model_card(settings: dict[str, Any], method: str, seed: int, episodes: pd.DataFrame | None) -> str:
    """The README.md of an exported model: Hugging Face's metadata header and what the model is and did.

    :param settings: the run's settings
    :param method: the exported method
    :param seed: its seed
    :param episodes: its evaluation episodes (``results.csv`` rows), or None
    :return: the markdown
    """
    env_id = settings["env_id"]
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
    collect = settings["collect"]
    transitions = collect.get("transitions", "the config's")
    lines = [
        "---",
        yaml.safe_dump(header, sort_keys=False).rstrip(),
        "---",
        "",
        f"# {method} on {env_id} (sb3-dora)",
        "",
        f"An offline meta-RL policy of [sb3-dora](https://pypi.org/project/sb3-dora/): method `{method}`, seed "
        f"{seed}, trained for {settings['n_timesteps']} gradient steps on the {collect.get('design', 'per-task')} "
        f"behaviour data of {env_id}'s training tasks ({transitions} SAC "
        f"transitions per task, preset `{settings['preset']}`). Its settings are in `{env_id}/config.yml`.",
        "",
        "## Use",
        "",
        "```python",
        "from sb3_dora.export import load_exported",
        "",
        'model = load_exported("THIS_FOLDER")  # reads no pickled code: see sb3_dora.trust',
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


def load_exported(folder: str | os.PathLike, env_id: str | None = None, **kwargs: Any) -> Any:
    """Load a model exported by :func:`export_model`, with the class that saved it, reading no pickled code.

    :param folder: the export's folder (``OUT``), or its experiment folder (``OUT/dora/ENV_1``)
    :param env_id: the env, when ``OUT`` holds exports of several
    :param kwargs: passed to the class's ``load`` (``device=``, ``env=``)
    :return: the model (a :class:`~sb3_dora.DORA` or a :class:`~sb3_dora.PromptDT`)
    :raises ValueError: if the folder holds no exported model, or several and ``env_id`` is not given
    """
    from sb3_dora import DORA, PromptDT
    from sb3_dora.offline import saved_policy_class

    folder = Path(folder)
    experiments = [folder] if folder.name.endswith("_1") else sorted((folder / ZOO_ALGO).glob("*_1"))
    found = [
        zip_file
        for experiment in experiments
        if (zip_file := experiment / f"{experiment.name[: -len('_1')]}.zip").is_file()
        and (env_id is None or zip_file.stem == env_id)
    ]
    if len(found) != 1:
        hint = f"pass env_id= one of {', '.join(p.stem for p in found)}" if found else "give the folder of an export"
        raise ValueError(f"{folder} holds {len(found)} exported models: {hint} (`python -m sb3_dora.zoo export`).")
    saved = saved_policy_class(found[0])
    cls = PromptDT if saved is not None and saved[0] == "sb3_dora.promptdt.policies" else DORA
    return cls.load(found[0], **kwargs)
