"""The paper's representation figures as PNG files (matplotlib), each computed from data a test can check.

- Fig. 3, :func:`latent_scatter_points` / :func:`plot_latent_scatter`: ``z`` of windows from the IID test tasks,
  coloured by the true log-parameter (t-SNE to 2-D when ``latent_dim > 2``);
- Fig. 4, :func:`tracking_points` / :func:`plot_tracking`: ``z`` and the true parameter along one
  non-stationary episode;
- Fig. 5, :func:`plot_debias`: windows of two behaviour policies in five unseen dynamics
  (:func:`sb3_dora.diagnostics.behaviour_latents`), a marker per policy;
- the studies' figures (:mod:`sb3_dora.pipeline.experiments`), :func:`plot_study_curve` (the beta and H ablations) and
  :func:`plot_study_bars` (the loss ablations, the general OMRL setting).

The windows of Fig. 3 and 4 are those the trained policy met online in the evaluation episodes
(:func:`sb3_dora.evaluation.run_protocol` with ``record_latents=True``), the setting the encoder serves at test time.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_dora.atomic import written_atomically
from sb3_dora.diagnostics import latent_columns

#: The largest absolute u of any split: the true parameter is plotted as u / U_MAX, in [-1, 1] like tanh's z.
U_MAX = 1.8


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only: no display needed
        import matplotlib.pyplot as plt
    except ImportError as error:
        raise ImportError('The figures need matplotlib: pip install "sb3-dora[plots]"') from error
    return plt


def two_dimensional(z: np.ndarray, seed: int = 0) -> np.ndarray:
    """``z`` itself when it has at most 2 dimensions, else its t-SNE embedding in 2-D (as the paper's Fig. 3).

    :param z: shape ``(n, latent_dim)``
    :param seed: seed of t-SNE
    :return: shape ``(n, 2)`` (a zero second column for a 1-D ``z``)
    """
    z = np.asarray(z, dtype=np.float64)
    if z.shape[1] == 1:
        return np.column_stack([z[:, 0], np.zeros(len(z))])
    if z.shape[1] == 2:
        return z
    try:
        from sklearn.manifold import TSNE
    except ImportError as error:
        raise ImportError('t-SNE of a latent_dim > 2 needs scikit-learn: pip install "sb3-dora[plots]"') from error
    return TSNE(n_components=2, perplexity=min(30.0, (len(z) - 1) / 3), random_state=seed).fit_transform(z)


def latent_scatter_points(
    trace: pd.DataFrame, protocol: str = "iid", n_windows: int = 200, seed: int = 0
) -> pd.DataFrame:
    """The points of Fig. 3: ``n_windows`` windows drawn at random from a stationary protocol's trace.

    :param trace: a trace with ``z_*`` columns (``record_latents=True``)
    :param protocol: the protocol whose windows are drawn (the paper: IID test tasks)
    :param n_windows: windows drawn (fewer if the trace is shorter; the paper: 200)
    :param seed: seed of the draw and of t-SNE
    :return: ``x``, ``y`` (``z`` or its t-SNE), ``task``, ``log_scale``; ``attrs["axes"]`` names the axes
    """
    rows = trace[trace["protocol"] == protocol]
    if rows.empty:
        raise ValueError(f"The trace has no {protocol!r} rows: evaluate that protocol with record_latents=True.")
    rows = rows.sample(n=min(n_windows, len(rows)), random_state=seed)
    columns = latent_columns(rows)
    xy = two_dimensional(rows[columns].to_numpy(), seed)
    points = pd.DataFrame(
        {"x": xy[:, 0], "y": xy[:, 1], "task": rows["task_index"].to_numpy(), "log_scale": rows["log_scale"].to_numpy()}
    )
    points.attrs["axes"] = ("t-SNE 1", "t-SNE 2") if len(columns) > 2 else ("z_0", "z_1")
    return points


def tracking_points(
    trace: pd.DataFrame, protocol: str = "ns50", episode: tuple[int, int] | None = None
) -> pd.DataFrame:
    """The data of Fig. 4: one episode of a non-stationary protocol, step by step.

    :param trace: a trace with ``z_*`` columns
    :param protocol: a non-stationary protocol of the trace
    :param episode: ``(task, episode)`` to show (another method's, to compare two methods in the same seeded
        episode), default the protocol's longest
    :return: ``step``, ``parameter`` (the true ``u / U_MAX``), ``task_changed`` and the ``z_*`` columns; its
        ``attrs["episode"]`` is the ``(task, episode)`` shown
    """
    rows = trace[trace["protocol"] == protocol]
    if rows.empty:
        raise ValueError(f"The trace has no {protocol!r} rows: evaluate that protocol with record_latents=True.")
    task, number = rows.groupby(["task", "episode"]).size().idxmax() if episode is None else episode
    episode_rows = rows[(rows["task"] == task) & (rows["episode"] == number)].sort_values("step")
    points = episode_rows[["step", "task_changed", *latent_columns(rows)]].reset_index(drop=True)
    points.insert(1, "parameter", episode_rows["log_scale"].to_numpy() / U_MAX)
    points.attrs["episode"] = (int(task), int(number))
    return points


def _save(fig: Any, path: str | os.PathLike) -> Path:
    """Write a figure atomically (a finished PNG or none)."""
    with written_atomically(path) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    _pyplot().close(fig)
    return Path(path)


def plot_latent_scatter(points: pd.DataFrame, path: str | os.PathLike, title: str = "") -> Path:
    """Fig. 3: the latent scatter coloured by the true log-parameter.

    :param points: from :func:`latent_scatter_points`
    :param path: the PNG to write
    :param title: the figure's title
    :return: the path written
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 4))
    scatter = ax.scatter(points["x"], points["y"], c=points["log_scale"], cmap="viridis", s=14)
    fig.colorbar(scatter, ax=ax, label="true log-parameter u")
    xlabel, ylabel = points.attrs.get("axes", ("z_0", "z_1"))
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title or "Representations of IID test windows")
    return _save(fig, path)


def plot_tracking(points: pd.DataFrame, path: str | os.PathLike, title: str = "") -> Path:
    """Fig. 4: ``z`` and the true parameter along one non-stationary episode.

    :param points: from :func:`tracking_points`; with a ``method`` column, the rows of several methods in the same
        episode (one line style per method, as the paper's figure compares DORA with offline ESCP)
    :param path: the PNG to write
    :param title: the figure's title
    :return: the path written
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3))
    methods = list(dict.fromkeys(points["method"])) if "method" in points else [None]
    longest = max(methods, key=lambda m: len(points) if m is None else int((points["method"] == m).sum()))
    truth = points if longest is None else points[points["method"] == longest]
    ax.step(truth["step"], truth["parameter"], where="post", color="black", label="true u / 1.8")
    for method, style in zip(methods, ["-", "--", ":", "-."] * len(methods), strict=False):
        rows = points if method is None else points[points["method"] == method]
        for column in latent_columns(rows):
            if rows[column].notna().any():
                label = column if method is None else f"{method} {column}"
                ax.plot(rows["step"], rows[column], style, label=label)
    ax.set(xlabel="step", ylabel="value", title=title or "Representation tracking in non-stationary dynamics")
    ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


def plot_debias(points: pd.DataFrame, path: str | os.PathLike, title: str = "", seed: int = 0) -> Path:
    """Fig. 5: windows of several behaviour policies in unseen dynamics; colour: dynamics, marker: policy.

    :param points: from :func:`sb3_dora.diagnostics.behaviour_latents`
    :param path: the PNG to write
    :param title: the figure's title
    :param seed: seed of t-SNE (``latent_dim > 2``)
    :return: the path written
    """
    plt = _pyplot()
    xy = two_dimensional(points[latent_columns(points)].to_numpy(), seed)
    fig, ax = plt.subplots(figsize=(4.5, 4))
    markers = ["o", "^", "s", "D", "v", "P"]
    scatter = None
    for i, policy in enumerate(dict.fromkeys(points["policy"])):
        mask = (points["policy"] == policy).to_numpy()
        scatter = ax.scatter(
            xy[mask, 0],
            xy[mask, 1],
            c=points.loc[mask, "log_scale"],
            cmap="viridis",
            vmin=points["log_scale"].min(),
            vmax=points["log_scale"].max(),
            marker=markers[i % len(markers)],
            s=22,
            label=str(policy),
        )
    fig.colorbar(scatter, ax=ax, label="true log-parameter u of the dynamics")
    ax.legend(title="behaviour policy", fontsize="small")
    ax.set(xlabel="z_0", ylabel="z_1", title=title or "Debias check: policies in unseen dynamics")
    return _save(fig, path)


def plot_study_curve(
    table: pd.DataFrame, path: str | os.PathLike, title: str = "", xlabel: str = "", xscale: str = "linear"
) -> Path:
    """A study's curve (the paper's beta and H ablations): normalised return against the studied value, a line
    per protocol with the std over seeds as error bars, and the paper's values as hollow markers where it has any.

    :param table: from :func:`sb3_dora.pipeline.experiments.experiment_table`, with the studied value in column ``x``
    :param path: the PNG to write
    :param title: the figure's title
    :param xlabel: the studied value's name
    :param xscale: ``"linear"`` or ``"log"``
    :return: the path written
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.6))
    groups = list(table.sort_values("x").groupby("protocol", sort=False))
    for i, (protocol, rows) in enumerate(groups):
        # Side by side, so that the protocols' error bars do not hide each other.
        shift = 0.03 * (i - (len(groups) - 1) / 2)
        x = rows["x"] * (1 + shift) if xscale == "log" else rows["x"] + shift * np.ptp(table["x"])
        line = ax.errorbar(x, rows["mean"], yerr=rows["std"], marker="o", capsize=3, label=protocol)
        paper = rows["paper_mean"].notna().to_numpy()
        if paper.any():
            color = line[0].get_color()
            ax.scatter(x[paper], rows["paper_mean"][paper], marker="s", facecolors="none", edgecolors=color)
    ax.set_xscale(xscale)
    ax.set_xticks(sorted(set(table["x"])), [f"{v:g}" for v in sorted(set(table["x"]))])
    ax.set(xlabel=xlabel, ylabel="normalised return", title=title)
    ax.legend(title="protocol (squares: paper)" if table["paper_mean"].notna().any() else "protocol")
    return _save(fig, path)


def plot_study_bars(table: pd.DataFrame, path: str | os.PathLike, title: str = "") -> Path:
    """A study's bar chart (the paper's ablation bars): a group per protocol, a bar per variant with the std over
    seeds, and the paper's values as black ticks where it has any.

    :param table: from :func:`sb3_dora.pipeline.experiments.experiment_table`
    :param path: the PNG to write
    :param title: the figure's title
    :return: the path written
    """
    plt = _pyplot()
    variants, protocols = list(dict.fromkeys(table["variant"])), list(dict.fromkeys(table["protocol"]))
    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(1.2 + 1.4 * len(protocols), 3.6))
    for i, variant in enumerate(variants):
        rows = table[table["variant"] == variant].set_index("protocol").loc[protocols]
        x = np.arange(len(protocols)) + (i - (len(variants) - 1) / 2) * width
        ax.bar(x, rows["mean"], width, yerr=rows["std"], capsize=3, label=variant)
        paper = rows["paper_mean"].to_numpy(dtype=float)
        ax.scatter(x, paper, marker="_", s=200, color="black")  # NaN (no paper value) draws nothing
    ax.set_xticks(np.arange(len(protocols)), protocols)
    ax.set(ylabel="normalised return", title=title)
    ax.legend(fontsize="small")
    return _save(fig, path)


def _banded_panels(
    frame: pd.DataFrame, x: str, y: str, labels: tuple[str, str], path: str | os.PathLike, title: str, marker: str
) -> Path:
    """A panel per protocol and a line per method of ``y`` against ``x``, its interval (``low``, ``high`` or
    ``iqm_low``, ``iqm_high``) as a band."""
    plt = _pyplot()
    low, high = ("iqm_low", "iqm_high") if "iqm_low" in frame.columns else ("low", "high")
    protocols = list(dict.fromkeys(frame["protocol"]))
    fig, axes = plt.subplots(1, len(protocols), figsize=(4.6 * len(protocols), 3.6), squeeze=False, sharey=True)
    for ax, protocol in zip(axes[0], protocols, strict=True):
        for method, rows in frame[frame["protocol"] == protocol].groupby("method", sort=False):
            rows = rows.sort_values(x)
            (line,) = ax.plot(rows[x], rows[y], marker=marker, markersize=3, label=method)
            ax.fill_between(rows[x], rows[low], rows[high], color=line.get_color(), alpha=0.2)
        ax.set(xlabel=labels[0], title=protocol)
    axes[0][0].set_ylabel(labels[1])
    axes[0][-1].legend(fontsize="small")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_learning_curves(intervals: pd.DataFrame, path: str | os.PathLike, title: str = "") -> Path:
    """Learning curves: normalised return against gradient steps, a panel per protocol and a line per method,
    the interquartile mean over seeds x tasks with its 95% bootstrap interval as a band (as rliable draws them).

    :param intervals: from :func:`sb3_dora.curves.curve_intervals`
    :param path: the PNG to write
    :param title: the figure's title
    :return: the path written
    """
    labels = ("gradient steps", "normalised return (IQM, 95% CI)")
    return _banded_panels(intervals, "step", "iqm", labels, path, title, marker="o")


def plot_performance_profiles(profiles: pd.DataFrame, path: str | os.PathLike, title: str = "") -> Path:
    """Performance profiles (rliable): the fraction of (seed, task) scores above each threshold tau, a panel per
    protocol and a line per method, with the 95% bootstrap interval as a band.

    :param profiles: from :func:`sb3_dora.comparison.performance_profiles` (one env)
    :param path: the PNG to write
    :param title: the figure's title
    :return: the path written
    """
    labels = ("normalised return tau", "fraction of runs with score > tau")
    return _banded_panels(profiles, "tau", "fraction", labels, path, title, marker="")
