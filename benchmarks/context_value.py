"""The context-value study's summary over run folders: per family and data design, whether and from which
budget the oracle (and DORA) beats cql, and how the behaviour data differ between tasks.

Each folder is a run of ``sb3-dora experiment context-value`` (preset ``context-value`` or
``context-value-shared``, any ``--env``). The page it writes holds, per run:

- the crossing points of the learning curves against ``cql`` (the first evaluated step at which a method's 95%
  IQM interval lies wholly above ``cql``'s, and whether it still does at the last step), with the IQMs there;
- the final evaluation's IQM per method on every protocol of the run;
- the behaviour data: per task, the best and the median finished-episode return, and their spread over the tasks
  (the confound's size: under the per-task design each task's data has its own quality);
- the wall time the run took, read from the ``/usr/bin/time -v`` log beside it when there is one;
- the run's learning-curve figure (its report's ``figures/learning_curves.png``), copied beside the page into
  ``PAGE_figures/RUN.png``.

    python benchmarks/context_value.py runs/cv-pendulum runs/cv-pendulum-shared [--out PAGE.md] [--logs a.log,b.log]

The page goes to the documentation's results, ``docs/results/context_value.md``, unless ``--out`` names another
file. It records the commit of the checkout that wrote it; a run folder does not record the commit it was made
with, so say which code ran the runs when that was another.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_dora import pipeline
from sb3_dora.curves import crossing_points, curve_intervals
from sb3_dora.evaluation import interquartile_means


def _data_table(run: Path) -> tuple[pd.DataFrame, str]:
    rows = []
    design = "per-task"
    for meta_file in sorted((run / "data").glob("task_*/meta.json")):
        meta = json.loads(meta_file.read_text())
        design = meta["collection"].get("design", "per-task")
        if meta["collection"].get("shared_runs", 1) > 1:
            design += f" ({meta['collection']['shared_runs']} runs)"
        returns = np.asarray(meta["episode_returns"], dtype=float)
        lengths = np.asarray(meta["episode_lengths"], dtype=int)
        rows.append(
            {
                "task": meta["task"]["index"],
                "u": meta["task"]["log_scale"],
                "episodes": len(returns),
                "full": int((lengths >= 1000).sum()),
                "in_full": float(lengths[lengths >= 1000].sum() / max(int(meta["n_transitions"]), 1)),
                "best": float(returns.max()) if len(returns) else float("nan"),
                "median": float(np.median(returns)) if len(returns) else float("nan"),
            }
        )
    return pd.DataFrame(rows), design


def _wall_time(run: Path, log: Path | None) -> str:
    """The run's wall time from its ``/usr/bin/time -v`` log, else the span of its files' times (a run that was
    stopped, or run in parts)."""
    if log is not None and log.is_file():
        match = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (\S+)", log.read_text())
        if match:
            return match.group(1)
    stamps = [p.stat().st_mtime for p in [*run.glob("data/task_*/meta.json"), *run.glob("eval/*/*.csv")]]
    if not stamps:
        return "-"
    minutes = (max(stamps) - min(stamps)) / 60
    return f"{minutes:.0f} min from the first collected task to the last evaluation (no complete time log)"


def run_section(run: Path, log: Path | None, figures: Path | None = None) -> list[str]:
    """:return: the markdown lines of one run folder.

    :param figures: a folder beside the page: the run's learning-curve figure is copied there (as ``RUN.png``)
        and shown, when the run's report drew one
    """
    settings = pipeline.read_settings(run)
    data, design = _data_table(run)
    methods = list(settings.methods)
    precision = settings.dora.get("precision", "float32")
    command = (
        f"sb3-dora run --preset {settings.preset} --env {settings.env_id} --methods {','.join(methods)} "
        f"--precision {precision} --out {run.name}"
    )
    unfinished = [m for m in methods if not all(pipeline.eval_paths(run, m, s)[0].is_file() for s in settings.seeds)]
    lines = [
        f"## {settings.env_id}, {design} behaviour data (`{run.name}`, preset `{settings.preset}`)",
        "",
        f"Made by `{command}` (`sb3-dora experiment context-value` runs the same for cql, oracle and dora). Seeds "
        f"{', '.join(map(str, settings.seeds))}; {settings.n_timesteps} gradient steps; wall time of the "
        f"whole run (collection included): {_wall_time(run, log)}."
        + (f" Stopped before {', '.join(unfinished)} finished: not shown." if unfinished else ""),
        "",
    ]
    curves = pipeline.read_curves(run, settings.seeds, [m for m in methods if m not in unfinished])
    if curves is not None:
        intervals = curve_intervals(curves)
        seeds = intervals.groupby("method")["n_seeds"].min()
        lines += [
            "Learning curves (IQM over seeds x tasks, 95% interval): the first step at which a method's interval "
            "lies above cql's.",
            "",
            "| protocol | method | seeds | first above cql | above at end | IQM at end | cql at end |",
            "|---|---|---|---|---|---|---|",
        ]
        if "cql" in set(intervals["method"]):
            for row in crossing_points(intervals).itertuples():
                first = "never" if np.isnan(row.first_above) else str(int(row.first_above))
                lines.append(
                    f"| {row.protocol} | {row.method} | {int(seeds.get(row.method, 0))} | {first} | "
                    f"{'yes' if row.above_at_end else 'no'} | {row.iqm:.1f} | {row.reference_iqm:.1f} |"
                )
        lines.append("")
        drawn = run / "figures" / "learning_curves.png"
        if figures is not None and drawn.is_file():
            figures.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(drawn, figures / f"{run.name}.png")
            caption = f"{settings.env_id}, {design} data: normalised return against gradient steps (IQM, 95% band)"
            lines += [f"![{caption}]({figures.name}/{run.name}.png)", ""]
    results_file = run / "results.csv"
    if results_file.is_file():
        iqm = interquartile_means(pd.read_csv(results_file))
        lines += ["Final evaluation, IQM [95% CI]:", "", "| method | " + " | ".join(iqm["protocol"].unique()) + " |"]
        lines.append("|---|" + "---|" * iqm["protocol"].nunique())
        for method, rows in iqm.groupby("method", sort=False):
            cells = [f"{r.iqm:.1f} [{r.iqm_low:.1f}, {r.iqm_high:.1f}]" for r in rows.itertuples()]
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        lines.append("")
    if not data.empty:
        lines += [
            f"Behaviour data: best finished-episode return per task from {data['best'].min():.0f} to "
            f"{data['best'].max():.0f} (median over tasks {data['best'].median():.0f}); median episode return per "
            f"task from {data['median'].min():.0f} to {data['median'].max():.0f}.",
            "",
            "| task | u | episodes | 1000-step episodes | transitions in them | best return | median return |",
            "|---|---|---|---|---|---|---|",
            *(
                f"| {r.task} | {r.u:+.2f} | {r.episodes} | {r.full} | {100 * r.in_full:.0f}% | {r.best:.0f} | "
                f"{r.median:.0f} |"
                for r in data.itertuples()
            ),
            "",
        ]
    return lines


#: The page this script writes by default: the context-value study's page of the documentation.
DEFAULT_PAGE = Path(__file__).resolve().parents[1] / "docs" / "results" / "context_value.md"


def _commit() -> str:
    """:return: the short commit of this checkout, marked when the working tree has uncommitted changes."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return f"{commit} (with uncommitted changes)" if dirty else commit


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of `sb3-dora experiment context-value`")
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_PAGE, help="the markdown page to write (default: the documentation's)"
    )
    parser.add_argument("--logs", default="", help="comma-separated /usr/bin/time -v logs, one per run, in order")
    parser.add_argument(
        "--code", default=None, help="which commits' code ran the runs (a run folder does not record it), for the page"
    )
    args = parser.parse_args(argv)
    logs = [Path(p) for p in args.logs.split(",") if p] or [None] * len(args.runs)
    if len(logs) != len(args.runs):
        parser.error(f"--logs names {len(logs)} files for {len(args.runs)} runs: give one per run.")
    command = " ".join(["python benchmarks/context_value.py", *sys.argv[1:]]) if argv is None else " ".join(argv)
    lines = ["# The context-value study", "", f"Made by `{command}` at commit {_commit()}."]
    if args.code:
        lines.append(f"The runs' code: {args.code}.")
    lines.append("")
    figures = args.out.parent / f"{args.out.stem}_figures"
    for run, log in zip(args.runs, logs, strict=True):
        lines += run_section(run, log, figures)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
