"""The one-command pipeline (``sb3-dora run``): collect, train, evaluate and report, each stage cached.

A run lives in one folder::

    DIR/run.json                   the resolved settings (a second run with other settings is refused)
    DIR/data/task_XX/              the offline datasets (``sb3-dora collect``)
    DIR/models/seed_S.zip          one trained DORA per seed (SB3 zip: ``DORA.load``)
    DIR/logs/seed_S/               training losses: progress.csv, and TensorBoard events if it is installed
    DIR/eval/seed_S_episodes.csv   one row per evaluation episode
    DIR/eval/seed_S_trace.csv      z at every evaluation step (the figures' and diagnostics' input)
    DIR/results.csv                all seeds' episodes, with normalised returns
    DIR/report.md                  the paper's table, the diagnostics and the figures
    DIR/diagnostics.json           the encoder diagnostics as numbers
    DIR/figures/*.png, *.csv       Fig. 3, 4 and 5 and the points they show

Every file is written under a temporary name and renamed when complete, so an interrupted run leaves only
finished stages, and the same command again goes on from there: finished datasets, models and evaluations are
reused, the report is rebuilt from them.

Settings come from ``zoo_configs/dora.yml``: the env's entry (the paper's hyperparameters) with a named preset's
replacements (``quickstart``, ``cpu``, ``paper``).
"""

from __future__ import annotations

import copy
import importlib.util
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd
import yaml
from stable_baselines3.common.logger import configure

from sb3_dora.atomic import written_atomically
from sb3_dora.config import default_config_path, load_hyperparams

RUN_FILE = "run.json"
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
    with open(path) as f:
        content = yaml.safe_load(f) or {}
    return dict(content.get("presets") or {})


def resolve_settings(
    env_id: str | None,
    preset: str,
    seeds: Sequence[int] | None = None,
    config: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """The settings of a run: the env's DORA entry with the preset's replacements.

    :param env_id: the family id, or None for the preset's ``env``
    :param preset: a preset name of the config (``quickstart``, ``cpu``, ``paper``)
    :param seeds: training seeds, default the preset's
    :param config: a dora.yml, default the packaged one
    :return: ``env_id``, ``preset``, ``seeds``, ``collect`` (tasks, transitions, sac), ``dora`` (constructor
        arguments), ``n_timesteps`` (CQL steps), ``evaluate`` (protocols, n_episodes)
    :raises ValueError: for an unknown preset, a preset without env and no env given, or unknown keys
    """
    config_path = Path(config) if config is not None else default_config_path("dora")
    presets = load_presets(config_path)
    if preset not in presets:
        raise ValueError(f"Unknown preset {preset!r}: {config_path} defines {', '.join(presets) or 'none'}.")
    chosen = copy.deepcopy(presets[preset])
    unknown = sorted(set(chosen) - {"env", "seeds", "collect", "dora", "evaluate"})
    if unknown:
        raise ValueError(f"Preset {preset!r} has unknown keys {unknown}: use env, seeds, collect, dora, evaluate.")
    env_id = env_id or chosen.get("env")
    if env_id is None:
        raise ValueError(f"Preset {preset!r} names no env: pass --env, e.g. --env DoraCheetahGravity-v0.")
    dora = {**load_hyperparams(env_id, config_path), **(chosen.get("dora") or {})}
    n_timesteps = int(float(dora.pop("n_timesteps")))
    dora.pop("dataset", None)  # the run's own data folder replaces it
    collect = dict(chosen.get("collect") or {})
    unknown = sorted(set(collect) - {"tasks", "transitions", "sac"})
    if unknown:
        raise ValueError(f"Preset {preset!r}: unknown collect keys {unknown}; use tasks, transitions, sac.")
    evaluate = {"protocols": ["iid", "ood", "ns50"], "n_episodes": 1, **(chosen.get("evaluate") or {})}
    seeds = [int(s) for s in (seeds if seeds is not None else chosen.get("seeds", [0]))]
    if not seeds:
        raise ValueError("Give at least one seed.")
    return {
        "env_id": env_id,
        "preset": preset,
        "seeds": seeds,
        "collect": collect,
        "dora": dora,
        "n_timesteps": n_timesteps,
        "evaluate": evaluate,
    }


def prepare_run(out: str | os.PathLike, settings: dict[str, Any]) -> Path:
    """Create a run folder, or check that an existing one was made with the same settings (seeds may differ).

    :param out: the run folder
    :param settings: from :func:`resolve_settings`
    :return: the folder
    :raises ValueError: if the folder holds a run with other settings
    """
    out = Path(out)
    run_file = out / RUN_FILE
    if run_file.is_file():
        previous = json.loads(run_file.read_text())
        mine = {k: v for k, v in json.loads(json.dumps(settings)).items() if k != "seeds"}
        theirs = {k: v for k, v in previous.items() if k != "seeds"}
        if mine != theirs:
            changed = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise ValueError(
                f"{out} holds a run with other settings (they differ in: {', '.join(changed)}); "
                "use another --out, or delete that folder to start over."
            )
    _write_atomic(run_file, json.dumps(settings, indent=2))
    return out


def read_settings(out: str | os.PathLike) -> dict[str, Any]:
    """:return: the settings of an existing run folder. :raises ValueError: if it is not one."""
    run_file = Path(out) / RUN_FILE
    if not run_file.is_file():
        raise ValueError(f"{out} is not a run folder (no {RUN_FILE}): start one with `sb3-dora run --out {out}`.")
    return json.loads(run_file.read_text())


# ------------------------------------------------------------------------------------------------------ stages


def collect_stage(out: Path, settings: dict[str, Any], n_jobs: int = 1, progress_bar: bool = True) -> Path:
    """Stage 1: the behaviour data in ``out/data`` (finished tasks are kept and skipped).

    :return: the data folder
    """
    from sb3_dora.data.collect import collect

    spec = settings["collect"]
    collect(
        settings["env_id"],
        out / "data",
        tasks=spec.get("tasks"),
        transitions=spec.get("transitions"),
        n_jobs=n_jobs,
        seed=0,
        overrides=spec.get("sac"),
        progress_bar=progress_bar,
    )
    return out / "data"


def model_path(out: Path, seed: int) -> Path:
    """:return: where the run keeps the model of one seed."""
    return out / "models" / f"seed_{seed}.zip"


def log_path(out: Path, seed: int) -> Path:
    """:return: the folder of one seed's training logs (``progress.csv``, TensorBoard events when installed)."""
    return out / "logs" / f"seed_{seed}"


def train_stage(out: Path, settings: dict[str, Any], seed: int, progress_bar: bool = True) -> Path:
    """Stage 2: train DORA with one seed on ``out/data`` (skipped when that seed's model exists).

    :return: the model's path
    :raises ValueError: if the data has not been collected
    """
    from sb3_dora import DORA

    path = model_path(out, seed)
    if path.is_file():
        return path
    if not (out / "data").is_dir():
        raise ValueError(f"No data in {out / 'data'}: run `sb3-dora run --out {out}` (or its collect stage) first.")
    model = DORA(dataset=out / "data", seed=seed, **copy.deepcopy(settings["dora"]))
    model.set_logger(configure(str(log_path(out, seed)), LOG_FORMATS))
    model.learn(settings["n_timesteps"], progress_bar=progress_bar)
    with written_atomically(path) as tmp:
        model.save(tmp)
    return path


def eval_paths(out: Path, seed: int) -> tuple[Path, Path]:
    """:return: the episodes CSV and the trace CSV of one seed's evaluation."""
    return out / "eval" / f"seed_{seed}_episodes.csv", out / "eval" / f"seed_{seed}_trace.csv"


def evaluate_stage(out: Path, settings: dict[str, Any], seed: int, progress_bar: bool = True) -> tuple[Path, Path]:
    """Stage 3: evaluate one seed's model under the preset's protocols (skipped when done).

    The evaluation seed is the training seed, so each seed meets other initial states and task changes.

    :return: the episodes CSV and the trace CSV
    :raises ValueError: if that seed's model has not been trained
    """
    from sb3_dora import DORA
    from sb3_dora.data.dataset import MultiTaskDataset
    from sb3_dora.evaluation import evaluate

    episodes_path, trace_path = eval_paths(out, seed)
    if episodes_path.is_file() and trace_path.is_file():
        return episodes_path, trace_path
    path = model_path(out, seed)
    if not path.is_file():
        raise ValueError(f"No model {path}: train it first (`sb3-dora train --out {out} --seeds {seed}`).")
    model = DORA.load(path, device="cpu")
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
        record_latents=True,
        progress_bar=progress_bar,
    )
    _write_csv(trace, trace_path)  # the episodes file last: its presence marks the stage as finished
    _write_csv(episodes, episodes_path)
    return episodes_path, trace_path


def _behaviour_policies(data: Path) -> dict[str, Any] | None:
    """The saved SAC models of the first and the last training task: two behaviour policies of the data
    (None when the data holds fewer than two, e.g. data collected elsewhere)."""
    from stable_baselines3 import SAC

    folders = sorted(p for p in data.glob("task_*") if (p / "sac_model.zip").is_file())
    if len(folders) < 2:
        return None
    policies = {}
    for folder in (folders[0], folders[-1]):
        sac = SAC.load(folder / "sac_model.zip", device="cpu")
        policies[f"SAC {folder.name}"] = lambda obs, sac=sac: sac.predict(obs, deterministic=True)[0]
    return policies


def seed_diagnostics(model: Any, trace: pd.DataFrame, points: pd.DataFrame | None) -> dict[str, Any]:
    """The encoder diagnostics of one seed.

    :param model: the trained model
    :param trace: its evaluation trace
    :param points: its debias-study points (:func:`sb3_dora.diagnostics.behaviour_latents`), or None
    :return: probe R2 per stationary protocol, the policy-bias ratio, adaptation latencies per non-stationary one
    """
    from sb3_dora import diagnostics

    result: dict[str, Any] = {}
    if points is not None:
        result["policy_bias_ratio"] = diagnostics.policy_bias_ratio(points)
    z_cols = diagnostics.latent_columns(trace)
    for protocol, rows in trace.groupby("protocol", sort=False):
        if rows["task_changed"].any():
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


def report_stage(out: Path, settings: dict[str, Any], seeds: Sequence[int] | None = None) -> Path:
    """Stage 4: results CSV, figures, diagnostics and the markdown report, rebuilt from the evaluations.

    :param seeds: the seeds to report, default the settings'
    :return: the report's path
    :raises ValueError: if a seed has not been evaluated
    """
    from sb3_dora import DORA, plotting
    from sb3_dora.diagnostics import behaviour_latents
    from sb3_dora.evaluation import interquartile_means, results_table

    seeds = list(settings["seeds"] if seeds is None else seeds)
    frames, traces = [], {}
    for seed in seeds:
        episodes_path, trace_path = eval_paths(out, seed)
        if not episodes_path.is_file():
            raise ValueError(f"Seed {seed} has not been evaluated: run `sb3-dora evaluate --out {out} --seeds {seed}`.")
        frames.append(pd.read_csv(episodes_path))
        traces[seed] = pd.read_csv(trace_path)
    results = pd.concat(frames, ignore_index=True)
    _write_csv(results, out / "results.csv")
    iqm = interquartile_means(results)
    table = results_table(results, iqm)

    env_id, figures = settings["env_id"], out / "figures"
    policies = _behaviour_policies(out / "data")
    diagnostics: dict[str, Any] = {}
    for seed in seeds:
        model = DORA.load(model_path(out, seed), device="cpu")
        points = (
            None if policies is None else behaviour_latents(model.policy.context_encoder, env_id, policies, seed=seed)
        )
        diagnostics[str(seed)] = seed_diagnostics(model, traces[seed], points)
        if seed == seeds[0]:  # the figures show the first seed, as the paper's show one run
            scatter = plotting.latent_scatter_points(traces[seed], "iid", seed=seed)
            _write_csv(scatter, figures / "fig3_latent_scatter.csv")
            plotting.plot_latent_scatter(scatter, figures / "fig3_latent_scatter.png", f"{env_id}: IID test windows")
            ns = _most_changes(traces[seed])
            if ns is not None:
                tracking = plotting.tracking_points(traces[seed], ns)
                _write_csv(tracking, figures / "fig4_tracking.csv")
                plotting.plot_tracking(tracking, figures / "fig4_tracking.png", f"{env_id}: {ns} episode")
            if points is not None:
                _write_csv(points, figures / "fig5_debias.csv")
                plotting.plot_debias(points, figures / "fig5_debias.png", f"{env_id}: debias check")
    _write_atomic(out / "diagnostics.json", json.dumps(diagnostics, indent=2))
    return _write_atomic(out / "report.md", _report_markdown(settings, seeds, results, table, diagnostics, figures))


def _report_markdown(
    settings: dict[str, Any],
    seeds: list[int],
    results: pd.DataFrame,
    table: str,
    diagnostics: dict[str, Any],
    figures: Path,
) -> str:
    r_min, r_max = float(results["r_min"].iloc[0]), float(results["r_max"].iloc[0])
    lines = [
        f"# DORA on {settings['env_id']} (preset `{settings['preset']}`, seeds {', '.join(map(str, seeds))})",
        "",
        "## Normalised return",
        "",
        "Mean +- std over seeds of each seed's mean normalised return over the 10 test tasks of each protocol "
        "(`iid`, `ood`: stationary; `nsK`: a new task every K steps), and the interquartile mean with its 95% "
        "stratified-bootstrap interval (rliable) over seeds x tasks (it resamples seeds: one seed gives a point).",
        "",
        table,
        "",
        f"Normalised return: 100 (R - R_min) / (R_max - R_min), R_min = {r_min:.1f} and R_max = {r_max:.1f} "
        "being the lowest and highest finished-episode returns of the offline datasets.",
        "",
        "## Encoder diagnostics",
        "",
        "- probe R2: held-out R2 of a linear probe predicting the true log-parameter u from z on the windows the "
        "policy met in a stationary protocol (0 is chance);",
        "- policy-bias ratio: spread of z across two behaviour policies (the first and last training tasks' SAC "
        "models) within one of 5 unseen dynamics, over its spread across the dynamics (lower is better);",
        "- latency: transitions of the new dynamics seen before z is nearer the new task's mean than the old "
        "one's, median over the changes it followed.",
        "",
    ]
    columns = sorted({key for seed in diagnostics.values() for key in seed})
    lines += ["| seed | " + " | ".join(columns) + " |", "|" + "---|" * (len(columns) + 1)]
    for seed, values in diagnostics.items():
        cells = []
        for key in columns:
            value = values.get(key)
            if isinstance(value, dict):
                median = "-" if value["median"] is None else f"{value['median']:.0f}"
                cells.append(f"{median} ({value['followed']}/{value['changes']} followed)")
            else:
                cells.append("-" if value is None else f"{value:.3f}")
        lines.append(f"| {seed} | " + " | ".join(cells) + " |")
    lines += ["", "## Figures", ""]
    for name, caption in (
        ("fig3_latent_scatter.png", "Fig. 3: z of IID test windows, coloured by the true log-parameter"),
        ("fig4_tracking.png", "Fig. 4: z and the true parameter along one non-stationary episode"),
        ("fig5_debias.png", "Fig. 5: two behaviour policies in 5 unseen dynamics (marker: policy)"),
    ):
        if (figures / name).is_file():
            lines += [f"![{caption}](figures/{name})", ""]
        elif name.startswith("fig5"):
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
) -> Path:
    """Collect, train, evaluate and report, reusing whatever stage an earlier run finished.

    :param out: the run folder
    :param preset: a preset of the config
    :param env_id: the family id, default the preset's
    :param seeds: training seeds, default the preset's
    :param n_jobs: collection worker processes
    :param config: a dora.yml, default the packaged one
    :param progress_bar: progress bars for the long stages
    :return: the report's path
    """
    settings = resolve_settings(env_id, preset, seeds, config)
    out = prepare_run(out, settings)
    collect_stage(out, settings, n_jobs=n_jobs, progress_bar=progress_bar)
    for seed in settings["seeds"]:
        train_stage(out, settings, seed, progress_bar=progress_bar)
    for seed in settings["seeds"]:
        evaluate_stage(out, settings, seed, progress_bar=progress_bar)
    return report_stage(out, settings)


__all__ = [
    "collect_stage",
    "evaluate_stage",
    "load_presets",
    "prepare_run",
    "read_settings",
    "report_stage",
    "resolve_settings",
    "run",
    "train_stage",
]
