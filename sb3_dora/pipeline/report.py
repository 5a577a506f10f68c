"""The report of a run: ``results.csv``, the paper's table with interquartile means, the encoder diagnostics,
the method comparison (rliable), the learning curves, the figures and ``report.md``, rebuilt from the
evaluations."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
import yaml

from sb3_dora.config import path_inside
from sb3_dora.data.storage import BEHAVIOUR_DESIGNS
from sb3_dora.pipeline.run_folder import curve_path, eval_paths, model_path, write_csv, write_text_atomic
from sb3_dora.pipeline.settings import method_algorithm

if TYPE_CHECKING:
    from sb3_dora.pipeline.run_settings import RunSettings


def _behaviour_policies(data: Path) -> dict[str, Any] | None:
    """The saved SAC models of the first and the last training task: two behaviour policies of the data
    (None when the data holds fewer than two, e.g. data collected elsewhere)."""
    from stable_baselines3 import SAC

    from sb3_dora.data.storage import task_folders
    from sb3_dora.trust import load_sb3

    folders = [p for p in task_folders(data) if (p / "sac_model.zip").is_file()]
    if len(folders) < 2:
        return None
    policies = {}
    for folder in (folders[0], folders[-1]):
        sac = load_sb3(SAC, folder / "sac_model.zip", device="cpu")
        policies[f"SAC {folder.name}"] = lambda obs, sac=sac: sac.predict(obs, deterministic=True)[0]
    return policies


def seed_diagnostics(model: Any, trace: pd.DataFrame, points: pd.DataFrame | None) -> dict[str, Any]:
    """The encoder diagnostics of one seed (none for a model without context: its trace holds no z).

    :param model: the trained model
    :param trace: its evaluation trace
    :param points: its debias-study points (:func:`sb3_dora.diagnostics.behaviour_latents`), or None
    :return: probe R2 per stationary protocol, the policy-bias ratio, adaptation latencies per non-stationary one
        (None where the tasks change more often than the history length, so that no window lies in one task)
    """
    from sb3_dora import diagnostics

    result: dict[str, Any] = {}
    if not any(column.startswith("z_") for column in trace.columns):
        return result
    z_cols = diagnostics.latent_columns(trace)
    if points is not None:
        result["policy_bias_ratio"] = diagnostics.policy_bias_ratio(points)
    for protocol, rows in trace.groupby("protocol", sort=False):
        if rows["task_changed"].any():
            if not diagnostics.settled(rows, model.history_len).any():
                # Tasks change more often than a window is long (ns10 with H = 16): no window ever lies in one
                # task, so there are no task means to be nearer to, and no latency.
                result[f"latency_{protocol}"] = None
                continue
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


#: Fig. 4 compares these two methods in the same episode when a run has both (as the paper's figure does).
TRACKING_PAIR = ("dora", "escp")


def _tracking_figure(traces: dict[str, pd.DataFrame], figures: Path, env_id: str) -> None:
    """Fig. 4: z along the non-stationary episode with the most changes, for DORA and offline ESCP together when
    the run has both (the same seeded episode: same start, same task changes), else for its first method with z."""
    from sb3_dora import plotting

    with_z = [m for m, trace in traces.items() if any(c.startswith("z_") for c in trace.columns)]
    shown = [m for m in TRACKING_PAIR if m in with_z]
    shown = shown if len(shown) == 2 else with_z[:1]
    if not shown:
        return
    protocol = _most_changes(traces[shown[0]])
    if protocol is None:
        return
    first = plotting.tracking_points(traces[shown[0]], protocol)
    frames = [first.assign(method=shown[0])]
    for method in shown[1:]:
        frames.append(
            plotting.tracking_points(traces[method], protocol, episode=first.attrs["episode"]).assign(method=method)
        )
    points = pd.concat(frames, ignore_index=True)
    write_csv(points, figures / "fig4_tracking.csv")
    plotting.plot_tracking(points, figures / "fig4_tracking.png", f"{env_id}: {protocol} episode")


def report_stage(
    out: Path, settings: RunSettings, seeds: Sequence[int] | None = None, methods: Sequence[str] | None = None
) -> Path:
    """Stage 4: results CSV, figures, diagnostics and the markdown report, rebuilt from the evaluations.

    :param seeds: the seeds to report, default the settings'
    :param methods: the methods to report, default the settings'
    :return: the report's path
    :raises ValueError: if a method's seed has not been evaluated
    """
    from sb3_dora import plotting
    from sb3_dora.diagnostics import behaviour_latents
    from sb3_dora.evaluation import interquartile_means, results_table

    seeds = list(settings.seeds if seeds is None else seeds)
    methods = list(settings.methods if methods is None else methods)
    frames, traces = [], {}
    for method in methods:
        for seed in seeds:
            episodes_path, trace_path = eval_paths(out, method, seed)
            if not episodes_path.is_file():
                raise ValueError(
                    f"Method {method}, seed {seed} has not been evaluated: run "
                    f"`sb3-dora evaluate --out {out} --methods {method} --seeds {seed}`."
                )
            frames.append(pd.read_csv(episodes_path))
            traces[method, seed] = pd.read_csv(trace_path)
    results = pd.concat(frames, ignore_index=True)
    write_csv(results, out / "results.csv")
    iqm = interquartile_means(results)
    table = results_table(results, iqm)

    env_id, figures = settings.env_id, out / "figures"
    policies = _behaviour_policies(out / "data")
    diagnostics: dict[str, dict[str, Any]] = {}
    for method in methods:
        diagnostics[method] = {}
        for seed in seeds:
            model = method_algorithm(settings, method).load(model_path(out, method, seed), device="cpu")
            trace = traces[method, seed]
            has_z = model.latent_dim > 0
            points = None
            if has_z and policies is not None:
                points = behaviour_latents(model.policy.context_encoder, env_id, policies, seed=seed)
            diagnostics[method][str(seed)] = seed_diagnostics(model, trace, points)
            if seed != seeds[0] or not has_z:  # the figures show the first seed, as the paper's show one run
                continue
            scatter = plotting.latent_scatter_points(trace, "iid", seed=seed)
            write_csv(scatter, path_inside(figures, f"fig3_latent_scatter_{method}.csv"))
            title = f"{env_id}, {method}: IID test windows" + (" (t-SNE)" if model.latent_dim > 2 else "")
            plotting.plot_latent_scatter(scatter, path_inside(figures, f"fig3_latent_scatter_{method}.png"), title)
            if points is not None:
                write_csv(points, path_inside(figures, f"fig5_debias_{method}.csv"))
                plotting.plot_debias(
                    points, path_inside(figures, f"fig5_debias_{method}.png"), f"{env_id}, {method}: debias check"
                )
    _tracking_figure({m: traces[m, seeds[0]] for m in methods}, figures, env_id)
    write_text_atomic(out / "diagnostics.json", json.dumps(diagnostics, indent=2))
    markdown = _report_markdown(settings, seeds, methods, results, table, diagnostics, figures, policies is not None)
    sections = [*comparison_section(results, figures, env_id), *curves_section(out, settings, seeds, methods)]
    return write_text_atomic(out / "report.md", markdown + "\n".join(sections))


def comparison_section(results: pd.DataFrame, figures: Path, env_id: str) -> list[str]:
    """The report's method comparison (rliable): probability of improvement of each method over ``cql`` and over
    ``dora``, the optimality gap, and the performance profiles (``figures/performance_profiles.png``; the numbers in
    ``figures/comparison_*.csv``). No lines for a run of one method.

    :return: the section's markdown lines
    """
    from sb3_dora import plotting
    from sb3_dora.comparison import optimality_gap, performance_profiles, probability_of_improvement

    if results["method"].nunique() < 2:
        return []
    improvement = probability_of_improvement(results, references=("cql", "dora"))
    gaps = optimality_gap(results)
    profiles = performance_profiles(results)
    write_csv(improvement, figures / "comparison_improvement.csv")
    write_csv(gaps, figures / "comparison_optimality_gap.csv")
    write_csv(profiles, figures / "comparison_profiles.csv")
    plotting.plot_performance_profiles(
        profiles, figures / "performance_profiles.png", f"{env_id}: performance profiles"
    )
    lines = [
        "## Method comparison (rliable)",
        "",
        "95% stratified-bootstrap intervals over seeds (P(X > Y): 200 replications, the others 2,000). P(X > Y): the "
        "chance that a run of X beats a run of Y on a "
        "test task drawn at random (0.5: a tie). Optimality gap: the mean shortfall of the normalised return below "
        "100 (lower is better).",
        "",
    ]
    if not improvement.empty:
        lines += ["| protocol | X | Y | P(X > Y) |", "|---|---|---|---|"]
        lines += [
            f"| {r.protocol} | {r.method} | {r.reference} | {r.probability:.2f} [{r.low:.2f}, {r.high:.2f}] |"
            for r in improvement.itertuples()
        ]
        lines.append("")
    lines += ["| protocol | method | optimality gap |", "|---|---|---|"]
    lines += [f"| {r.protocol} | {r.method} | {r.gap:.1f} [{r.low:.1f}, {r.high:.1f}] |" for r in gaps.itertuples()]
    lines += ["", "![Performance profiles](figures/performance_profiles.png)", ""]
    return lines


def read_curves(out: Path, seeds: Sequence[int], methods: Sequence[str]) -> pd.DataFrame | None:
    """:return: the learning curves of these methods and seeds, one frame (None when the run has none)."""
    from sb3_dora.curves import read_curve

    frames = [read_curve(curve_path(out, m, s)) for m in methods for s in seeds if curve_path(out, m, s).is_file()]
    return pd.concat(frames, ignore_index=True) if frames else None


def curves_section(
    out: Path, settings: RunSettings, seeds: Sequence[int], methods: Sequence[str], name: str = "learning_curves"
) -> list[str]:
    """The report's learning-curve section: the figure (``figures/NAME.png``), the intervals behind it
    (``figures/NAME.csv``) and the crossing points against ``cql`` (no lines when the run has no curves).

    :return: the section's markdown lines
    """
    from sb3_dora import plotting
    from sb3_dora.curves import crossing_points, curve_intervals

    curves = read_curves(out, seeds, methods)
    if curves is None:
        return []
    intervals = curve_intervals(curves)
    figures = out / "figures"
    write_csv(intervals, path_inside(figures, f"{name}.csv"))
    design = settings.collect.get("design", BEHAVIOUR_DESIGNS[0])
    runs = settings.collect.get("shared_runs", 1)
    title = f"{settings.env_id} ({design}{f', {runs} runs' if runs > 1 else ''} behaviour data)"
    plotting.plot_learning_curves(intervals, path_inside(figures, f"{name}.png"), title)
    spec = settings.curve or {}
    lines = [
        "## Learning curves",
        "",
        f"Every {spec.get('eval_every_steps', '?')} gradient steps each training evaluated itself on "
        f"{', '.join(spec.get('protocols', []))} ({spec.get('n_episodes', 1)} episode(s) per test task, the final "
        "evaluation's seeds): the interquartile mean of the normalised return over seeds x tasks with its 95% "
        "stratified-bootstrap interval.",
        "",
        f"![Learning curves](figures/{name}.png)",
        "",
    ]
    if "cql" not in set(intervals["method"]):
        return [*lines, "No `cql` curve in this run: no crossing points.", ""]
    points = crossing_points(intervals, reference="cql")
    lines += [
        "Crossing points: the first evaluated step at which a method's interval lies wholly above `cql`'s (its "
        "lower end above `cql`'s upper end); `-` where it never does. `above at end`: at the last step.",
        "",
        "| protocol | method | first above cql | above at end | IQM at end | cql's IQM at end |",
        "|---|---|---|---|---|---|",
    ]
    for row in points.itertuples():
        first = "-" if np.isnan(row.first_above) else f"{int(row.first_above)}"
        lines.append(
            f"| {row.protocol} | {row.method} | {first} | {'yes' if row.above_at_end else 'no'} | {row.iqm:.1f} | "
            f"{row.reference_iqm:.1f} |"
        )
    return [*lines, ""]


#: The learners of the paper's Table 7, as methods of the registry.
TABLE7_METHODS = ("dora", "dora-edac", "dora-combo")


def _learner_table(results: pd.DataFrame, env_id: str) -> list[str]:
    """The report's Table 7 section: each learner's score in the study's protocol beside the paper's (no lines
    when the run has fewer than two of the learners or not that protocol)."""
    from sb3_dora.pipeline.settings import load_experiments

    study = load_experiments()["table7"]
    protocol = study["protocols"][0]
    paper = {m: cells[protocol] for m, cells in (study.get("paper") or {}).get(env_id, {}).items()}
    rows = results[(results["protocol"] == protocol) & results["method"].isin(TABLE7_METHODS)]
    present = [m for m in TABLE7_METHODS if m in set(rows["method"])]
    if len(present) < 2:
        return []
    per_seed = rows.groupby(["method", "seed"])["normalized_return"].mean()
    lines = [
        f"## Learners (paper Table 7, protocol `{protocol}`)",
        "",
        "Normalised return, mean +- std over seeds, DORA's encoder with each offline learner; the paper's value "
        "(5 seeds) beside ours, where the paper has this env.",
        "",
        "| method | ours | paper |",
        "|---|---|---|",
    ]
    for method in present:
        scores = per_seed.loc[method]
        std = float(scores.std()) if len(scores) > 1 else 0.0
        theirs = paper.get(method)
        cell = "-" if theirs is None else f"{theirs[0]:.1f} +- {theirs[1]:.1f}"
        lines.append(f"| {method} | {float(scores.mean()):.1f} +- {std:.1f} | {cell} |")
    return [*lines, ""]


def _diagnostic_cell(value: Any) -> str:
    if isinstance(value, dict):
        median = "-" if value["median"] is None else f"{value['median']:.0f}"
        return f"{median} ({value['followed']}/{value['changes']} followed)"
    return "-" if value is None else f"{value:.3f}"


def _report_markdown(
    settings: RunSettings,
    seeds: list[int],
    methods: list[str],
    results: pd.DataFrame,
    table: str,
    diagnostics: dict[str, dict[str, Any]],
    figures: Path,
    has_policies: bool,
) -> str:
    r_min, r_max = float(results["r_min"].iloc[0]), float(results["r_max"].iloc[0])
    lines = [
        f"# {settings.env_id}: {', '.join(methods)} (preset `{settings.preset}`, seeds {', '.join(map(str, seeds))})",
        "",
        "## Normalised return",
        "",
        "Mean +- std over seeds of each seed's mean normalised return over the 10 test tasks of each protocol "
        "(`iid`, `ood`: stationary; `nsK`: a new task every K steps), and the interquartile mean with its 95% "
        "stratified-bootstrap interval (rliable) over seeds x tasks (it resamples seeds: one seed gives a point). "
        "Every method meets the same initial states and task changes.",
        "",
        table,
        "",
        f"Normalised return: 100 (R - R_min) / (R_max - R_min), R_min = {r_min:.1f} and R_max = {r_max:.1f} "
        "being the lowest and highest finished-episode returns of the offline datasets.",
        "",
        *_learner_table(results, settings.env_id),
        "## Encoder diagnostics",
        "",
        "- probe R2: held-out R2 of a linear probe predicting the true log-parameter u from z on the windows the "
        "policy met in a stationary protocol (0 is chance);",
        "- policy-bias ratio: spread of z across two behaviour policies (the first and last training tasks' SAC "
        "models) within one of 5 unseen dynamics, over its spread across the dynamics (lower is better);",
        "- latency: transitions of the new dynamics seen before z is nearer the new task's mean than the old "
        "one's, median over the changes it followed.",
        "",
        "Methods without a context encoder (`cql`, `oracle`, `promptdt`) have no z and no diagnostics.",
        "",
    ]
    columns = sorted({key for method in diagnostics.values() for seed in method.values() for key in seed})
    lines += ["| method | seed | " + " | ".join(columns) + " |", "|" + "---|" * (len(columns) + 2)]
    for method, per_seed in diagnostics.items():
        for seed, values in per_seed.items():
            if values:
                lines.append(
                    f"| {method} | {seed} | " + " | ".join(_diagnostic_cell(values.get(k)) for k in columns) + " |"
                )
    lines += ["", "## Figures", ""]
    captions = [
        (f"fig3_latent_scatter_{m}.png", f"Fig. 3 ({m}): z of IID test windows, coloured by the true log-parameter")
        for m in methods
    ]
    captions.append(("fig4_tracking.png", "Fig. 4: z and the true parameter along one non-stationary episode"))
    captions += [
        (f"fig5_debias_{m}.png", f"Fig. 5 ({m}): two behaviour policies in 5 unseen dynamics (marker: policy)")
        for m in methods
    ]
    for name, caption in captions:
        if (figures / name).is_file():
            lines += [f"![{caption}](figures/{name})", ""]
    if not has_policies:
        lines += ["Fig. 5 and the policy-bias ratio need the SAC models of two tasks in the data (none here).", ""]
    lines += ["## Settings", "", "```yaml", yaml.safe_dump(settings.to_dict(), sort_keys=False).rstrip(), "```", ""]
    return "\n".join(lines)
