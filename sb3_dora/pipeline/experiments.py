"""The paper's studies as commands (``sb3-dora experiment NAME``): variants of the pipeline's methods, run by the
pipeline, with the paper's published values beside ours.

An experiment of ``zoo_configs/experiments.yml`` names variants (a method of ``dora.yml``'s registry with some
settings replaced, or trained on part of the collected data) and the protocols its table shows. Running it is
one pipeline run whose methods are the variants::

    DIR/run.json, data/, models/VARIANT/, eval/VARIANT/, ...   the pipeline's run folder (:mod:`sb3_dora.pipeline`)
    DIR/NAME.md, DIR/NAME.csv                                  the study's table: ours beside the paper's
    DIR/figures/NAME.png                                       its figure (beta and H curves, bars)

so every rule of a run holds: the data is collected once and every variant's part of it is taken from it, each
variant's trainings and evaluations are cached (a rerun or an added seed reuses finished work), an interrupted
training resumes, and the backends run the jobs. Experiments that share a folder share its data and the
variants they have in common (``no-debias`` and ``beta`` both have DORA) as long as their run settings agree; a
folder's settings are checked as a run's are. A variant that resolves to its method's own settings on this env
and preset (``dora-beta1`` where the env's beta is 1) is trained once, as the method.

Why one module of this length (about 400 lines): resolving a study's variants and writing its table share the
variants' identities (which variant is trained as which method); split, each half would need the other's.
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from sb3_dora.backends import DEFAULT_THREADS
from sb3_dora.config import path_inside
from sb3_dora.pipeline.report import curves_section
from sb3_dora.pipeline.run_folder import write_csv, write_text_atomic
from sb3_dora.pipeline.settings import (
    EXPERIMENT_KEYS,
    FIGURE_KINDS,
    VARIANT_DATA_KEYS,
    VARIANT_KEYS,
    _read,
    check_method_arguments,
    load_experiments,
    load_methods,
    load_variants,
    merge,
    method_data,
    method_settings,
    resolve_settings,
)
from sb3_dora.pipeline.stages import run_everything

if TYPE_CHECKING:
    from sb3_dora.pipeline.run_settings import RunSettings
    from sb3_dora.tracking import Tracking


def _data_spec(name: str, data: dict[str, Any], collected: list[int], train_tasks: int) -> dict[str, Any] | None:
    """A variant's ``data:`` in the pipeline's terms (``n_tasks`` as explicit indices), or None for all the data."""
    unknown = sorted(set(data) - VARIANT_DATA_KEYS)
    if unknown:
        raise ValueError(f"Variant {name!r}: unknown data keys {unknown}; use {', '.join(sorted(VARIANT_DATA_KEYS))}.")
    spec = dict(data)
    if "n_tasks" in spec:
        if "tasks" in spec:
            raise ValueError(f"Variant {name!r}: give n_tasks or tasks, not both.")
        n = int(spec.pop("n_tasks"))
        if not 0 < n <= len(collected):
            raise ValueError(
                f"Variant {name!r} trains on {n} tasks but the preset collects {len(collected)} "
                f"(tasks {collected}): use a preset that collects at least {n} of the {train_tasks} training tasks."
            )
        spec["tasks"] = collected[:n]
    if "tasks" in spec:
        spec["tasks"] = [int(k) for k in spec["tasks"]]
        missing = sorted(set(spec["tasks"]) - set(collected))
        if missing:
            raise ValueError(f"Variant {name!r} trains on tasks {missing}, which the preset does not collect.")
    fraction = float(spec.get("fraction", 1.0))
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"Variant {name!r}: data fraction must be in (0, 1], got {fraction}.")
    if spec.get("mode", "first") not in ("first", "random"):
        raise ValueError(f"Variant {name!r}: data mode must be 'first' or 'random', got {spec['mode']!r}.")
    if fraction == 1.0 and sorted(spec.get("tasks", collected)) == collected:
        return None  # all of it: the same training as the method's own
    return spec


def _identity(settings: RunSettings, method: str, entries: dict[str, Any]) -> str:
    """What a method's training and evaluation depend on, given its entries: two methods with the same identity
    give the same files."""
    run = settings.replace(methods={method: entries})
    return json.dumps(
        [entries.get("algorithm", "dora"), method_settings(run, method), method_data(run, method)],
        sort_keys=True,
    )


def resolve_experiment(
    name: str,
    env_id: str | None = None,
    preset: str = "quickstart",
    seeds: Sequence[int] | None = None,
    config: str | os.PathLike | None = None,
    experiments: str | os.PathLike | None = None,
    precision: str | None = None,
    device: str | None = None,
) -> tuple[RunSettings, dict[str, str], dict[str, Any]]:
    """The pipeline settings of one experiment: the preset's run, with the experiment's variants as its methods.

    :param name: an experiment of the experiments file
    :param env_id: the family, default the preset's
    :param preset: a preset of the DORA config
    :param seeds: training seeds, default the preset's
    :param config: a dora.yml, default the packaged one
    :param experiments: an experiments.yml, default the packaged one
    :param precision: ``"float32"`` or ``"bfloat16"`` for every training
    :param device: the trainings' device (:func:`sb3_dora.check_device`)
    :return: the settings (:func:`sb3_dora.resolve_settings`; ``methods`` holds the variants that are
        trained), ``trained_as`` (each variant -> the method of the run whose results are its own) and the
        experiment's entry
    :raises ValueError: for an unknown experiment, variant, method or protocol, or data the preset does not
        collect
    """
    from nonstationary_envs import N_TASKS
    from sb3_dora.evaluation import PROTOCOLS

    path, content = _read(experiments)
    known = dict(content.get("experiments") or {})
    if name not in known:
        raise ValueError(f"Unknown experiment {name!r}: {path} defines {', '.join(known) or 'none'}.")
    spec = copy.deepcopy(known[name])
    unknown = sorted(set(spec) - EXPERIMENT_KEYS)
    if unknown:
        raise ValueError(f"Experiment {name!r} has unknown keys {unknown}: use {', '.join(sorted(EXPERIMENT_KEYS))}.")
    protocols = list(spec.get("protocols") or [])
    bad = [p for p in protocols if p not in PROTOCOLS]
    if bad or not protocols:
        raise ValueError(f"Experiment {name!r}: protocols {bad or protocols} are not of {', '.join(PROTOCOLS)}.")
    figure = spec.get("figure") or {}
    if figure and figure.get("kind") not in FIGURE_KINDS:
        raise ValueError(f"Experiment {name!r}: figure kind must be one of {', '.join(FIGURE_KINDS)}.")

    registry = load_methods(config)
    named = dict(content.get("variants") or {})
    definitions = {}
    for variant in spec.get("variants") or []:
        definition = named.get(variant, {"method": variant} if variant in registry else None)
        if definition is None:
            raise ValueError(
                f"Experiment {name!r}: variant {variant!r} is neither a variant of {path} nor a method of the "
                f"registry ({', '.join(registry)}): define it under `variants:`."
            )
        unknown = sorted(set(definition) - VARIANT_KEYS)
        if unknown:
            raise ValueError(f"Variant {variant!r} has unknown keys {unknown}: use method, settings, data.")
        if definition.get("method") not in registry:
            raise ValueError(
                f"Variant {variant!r} starts from method {definition.get('method')!r}, which the registry does not "
                f"define (it has {', '.join(registry)})."
            )
        definitions[variant] = definition
    if not definitions:
        raise ValueError(f"Experiment {name!r} names no variant.")

    methods = list(dict.fromkeys(d["method"] for d in definitions.values()))
    settings = resolve_settings(
        env_id=env_id, preset=preset, seeds=seeds, config=config, methods=methods, precision=precision, device=device
    )
    evaluate = dict(settings.evaluate)
    evaluate["protocols"] = [*evaluate["protocols"], *(p for p in protocols if p not in evaluate["protocols"])]
    settings = settings.replace(evaluate=evaluate)
    collect_tasks = settings.collect.get("tasks")
    collected = sorted(int(k) for k in (range(N_TASKS) if collect_tasks is None else collect_tasks))
    needed = int((spec.get("requires") or {}).get("train_tasks", 0))
    if len(collected) < needed:
        raise ValueError(
            f"Experiment {name!r} needs {needed} training tasks; preset {settings.preset!r} collects "
            f"{len(collected)} (tasks {collected}): use a preset that collects them all, such as cpu."
        )

    bases = settings.methods
    entries_of = dict(bases)
    seen: dict[str, str] = {}  # identity -> the first method or variant that has it (a method before variants)
    for method, entries in bases.items():
        seen.setdefault(_identity(settings, method, entries), method)
    trained: dict[str, dict[str, Any]] = {}
    trained_as: dict[str, str] = {}
    for variant, definition in definitions.items():
        entries = merge(bases[definition["method"]], definition.get("settings") or {})
        data = _data_spec(variant, definition.get("data") or {}, collected, N_TASKS)
        if data is not None:
            entries["data"] = data
        trained_as[variant] = seen.setdefault(_identity(settings, variant, entries), variant)
        entries_of.setdefault(variant, entries)
        trained[trained_as[variant]] = entries_of[trained_as[variant]]
    settings = settings.replace(methods=trained)
    for variant in trained:
        check_method_arguments(settings, variant, f"Experiment {name!r}, variant {variant!r}")
    return settings, trained_as, spec


def _cell(value: Any) -> str:
    return "-" if value is None else f"{value[0]:.1f} +- {value[1]:.1f}"


def experiment_table(
    results: pd.DataFrame, spec: dict[str, Any], trained_as: dict[str, str], env_id: str
) -> pd.DataFrame:
    """The study's numbers: per variant and protocol, ours (mean and std over seeds of each seed's mean normalised
    return, and rliable's interquartile mean with its 95% interval) and the paper's.

    :param results: the run's evaluation rows (``results.csv``)
    :param spec: the experiment's entry
    :param trained_as: variant -> the run's method holding its results (:func:`resolve_experiment`)
    :param env_id: the run's family
    :return: one row per variant and protocol, in the experiment's order
    """
    from sb3_dora.evaluation import interquartile_means

    protocols = spec["protocols"]
    rows = results[results["method"].isin(set(trained_as.values())) & results["protocol"].isin(protocols)]
    per_seed = rows.groupby(["method", "protocol", "seed"])["normalized_return"].mean()
    iqm = interquartile_means(rows).set_index(["method", "protocol"])
    paper = (spec.get("paper") or {}).get(env_id) or {}
    table = []
    for variant, method in trained_as.items():
        for protocol in protocols:
            scores = per_seed.loc[(method, protocol)]
            theirs = (paper.get(variant) or {}).get(protocol)
            interval = iqm.loc[(method, protocol)]
            table.append(
                {
                    "env_id": env_id,
                    "variant": variant,
                    "trained_as": method,
                    "protocol": protocol,
                    "seeds": len(scores),
                    "mean": float(scores.mean()),
                    "std": float(scores.std()) if len(scores) > 1 else 0.0,
                    "iqm": float(interval["iqm"]),
                    "iqm_low": float(interval["iqm_low"]),
                    "iqm_high": float(interval["iqm_high"]),
                    "paper_mean": None if theirs is None else float(theirs[0]),
                    "paper_std": None if theirs is None else float(theirs[1]),
                }
            )
    return pd.DataFrame(table)


def _figure(out: Path, name: str, spec: dict[str, Any], table: pd.DataFrame, env_id: str) -> list[str]:
    """Draw the experiment's figure; :return: the markdown lines that show it."""
    from sb3_dora import plotting

    figure, trained_as = spec.get("figure") or {}, dict(zip(table["variant"], table["trained_as"], strict=False))
    kind = figure.get("kind")
    if kind is None:
        return []
    if kind == "latent":  # the run report's Fig. 3 of each variant (its first seed)
        lines = []
        for variant, method in trained_as.items():
            path = path_inside(out, "figures", f"fig3_latent_scatter_{method}.png")
            if path.is_file():
                lines += [f"![{variant}: z of IID test windows](figures/{path.name})", ""]
        return lines
    path = path_inside(out, "figures", f"{name}.png")
    title = f"{env_id}: {spec.get('title', name)}"
    if kind == "curve":
        x = figure.get("x") or {}
        plotting.plot_study_curve(
            table.assign(x=table["variant"].map(x)),
            path,
            title,
            figure.get("xlabel", ""),
            figure.get("xscale", "linear"),
        )
    else:
        plotting.plot_study_bars(table, path, title)
    return [f"![{spec.get('title', name)}](figures/{path.name})", ""]


def experiment_markdown(
    name: str,
    spec: dict[str, Any],
    table: pd.DataFrame,
    settings: RunSettings,
    diagnostics: dict[str, Any],
    figure_lines: list[str],
) -> str:
    """The study's report: the table, ours beside the paper's, the encoder's probe R2, the figure.

    :return: the markdown text
    """
    seeds = ", ".join(map(str, settings.seeds))
    lines = [
        f"# {name}: {spec.get('title', '')}",
        "",
        f"{settings.env_id}, preset `{settings.preset}`, seeds {seeds}. Paper: {spec.get('source', '-')}.",
        "",
        "Normalised return: mean +- std over seeds of each seed's mean over the protocol's 10 test tasks, and the "
        "interquartile mean with its 95% stratified-bootstrap interval (rliable) over seeds x tasks. The paper's "
        "values are mean +- std over 5 seeds.",
        "",
    ]
    if spec.get("claim"):
        lines += [f"The paper gives no number here; its text says: {spec['claim'].strip()}", ""]
    lines += ["| variant | protocol | ours | IQM [95% CI] | paper |", "|---|---|---|---|---|"]
    for row in table.itertuples():
        paper = None if pd.isna(row.paper_mean) else (row.paper_mean, row.paper_std)
        label = row.variant if row.trained_as == row.variant else f"{row.variant} (= {row.trained_as})"
        lines.append(
            f"| {label} | {row.protocol} | {row.mean:.1f} +- {row.std:.1f} | "
            f"{row.iqm:.1f} [{row.iqm_low:.1f}, {row.iqm_high:.1f}] | {_cell(paper)} |"
        )
    if (table["trained_as"] != table["variant"]).any():
        lines += ["", "`a (= b)`: variant a has method b's settings on this env and preset, so b's runs are its own."]
    probes = []
    for variant, method in dict(zip(table["variant"], table["trained_as"], strict=False)).items():
        values = [seed.get("probe_r2_iid") for seed in (diagnostics.get(method) or {}).values()]
        values = [v for v in values if v is not None]
        if values:
            probes.append(f"| {variant} | {sum(values) / len(values):.3f} ({len(values)} seeds) |")
    if probes:
        lines += [
            "",
            "Encoder: held-out R2 of a linear probe from z to the true log-parameter on the IID windows the policy "
            "met (0 is chance; `report.md` has every diagnostic).",
            "",
            "| variant | probe R2 (iid) |",
            "|---|---|",
            *probes,
        ]
    lines += ["", *figure_lines, f"The run's full report: [report.md](report.md). Numbers: {name}.csv.", ""]
    return "\n".join(lines)


def experiment_report(out: Path, name: str, settings: RunSettings, trained_as: dict[str, str], spec: dict) -> Path:
    """Write ``out/NAME.md``, ``out/NAME.csv`` and the figure from the run's evaluations.

    :return: the markdown's path
    """
    results = pd.read_csv(out / "results.csv")
    table = experiment_table(results, spec, trained_as, settings.env_id)
    write_csv(table.assign(experiment=name), path_inside(out, f"{name}.csv"))
    diagnostics_file = out / "diagnostics.json"
    diagnostics = json.loads(diagnostics_file.read_text()) if diagnostics_file.is_file() else {}
    figure_lines = _figure(out, name, spec, table, settings.env_id)
    methods = list(dict.fromkeys(trained_as.values()))
    figure_lines += curves_section(out, settings, settings.seeds, methods, name=f"{name}_curves")
    markdown = experiment_markdown(name, spec, table, settings, diagnostics, figure_lines)
    return write_text_atomic(path_inside(out, f"{name}.md"), markdown)


def run_experiment(
    name: str,
    out: str | os.PathLike,
    env_id: str | None = None,
    preset: str = "quickstart",
    seeds: Sequence[int] | None = None,
    n_jobs: int = 1,
    config: str | os.PathLike | None = None,
    experiments: str | os.PathLike | None = None,
    progress_bar: bool = True,
    backend: str = "local",
    threads: int = DEFAULT_THREADS,
    ray_address: str | None = None,
    precision: str | None = None,
    checkpoint: dict[str, Any] | None = None,
    device: str | None = None,
    track: Tracking | None = None,
) -> Path:
    """Run one experiment: collect (once), train and evaluate every variant not done yet, report.

    :param name: an experiment of the experiments file (``table1`` ... ``omrl-context``)
    :param out: the run folder
    :param env_id: the family, default the preset's
    :param preset: a preset of the DORA config (the budget)
    :param seeds: training seeds, default the preset's
    :param n_jobs: jobs at once
    :param config: a dora.yml, default the packaged one
    :param experiments: an experiments.yml, default the packaged one
    :param progress_bar: progress bars
    :param backend: ``"local"`` or ``"ray"``
    :param threads: torch threads of each job
    :param ray_address: an existing Ray cluster's address
    :param precision: ``"float32"`` or ``"bfloat16"``
    :param checkpoint: ``every_steps`` / ``every_minutes`` of the trainings' checkpoints
    :param device: the trainings' device, ``auto`` (default: the config's), ``cpu``, ``cuda`` or ``cuda:N``
    :param track: send each training's metrics to a W&B run (:class:`~sb3_dora.tracking.Tracking`; its group
        default the run folder's name), or None
    :return: the path of ``out/NAME.md``
    """
    settings, trained_as, spec = resolve_experiment(name, env_id, preset, seeds, config, experiments, precision, device)
    runner = dict(backend=backend, threads=threads, ray_address=ray_address)
    options = dict(n_jobs=n_jobs, progress_bar=progress_bar, checkpoint=checkpoint, track=track)
    run_everything(out, settings, **options, **runner)
    out = Path(out)
    return experiment_report(out, name, settings, trained_as, spec)


__all__ = [
    "experiment_markdown",
    "experiment_report",
    "experiment_table",
    "load_experiments",
    "load_variants",
    "resolve_experiment",
    "run_experiment",
]
