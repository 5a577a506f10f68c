"""The figures' data (points per figure) and their PNG files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sb3_dora.plotting import (
    U_MAX,
    latent_scatter_points,
    plot_debias,
    plot_latent_scatter,
    plot_study_bars,
    plot_study_curve,
    plot_tracking,
    tracking_points,
    two_dimensional,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _trace(n_per_task: int = 30, latent_dim: int = 2) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    rows = []
    for protocol in ("iid", "ns10"):
        for task in range(3):
            length = n_per_task + 5 * task  # task 2 has the longest episode
            for step in range(length):
                current = task if protocol == "iid" else (task + step // 10) % 3
                row = {"protocol": protocol, "task": task, "episode": 0, "step": step, "task_index": current}
                row.update(log_scale=0.5 * current - 0.5, task_changed=protocol == "ns10" and step % 10 == 0 < step)
                row.update({f"z_{d}": float(rng.normal(current, 0.1)) for d in range(latent_dim)})
                rows.append(row)
    return pd.DataFrame(rows)


def test_latent_scatter_points() -> None:
    trace = _trace()
    points = latent_scatter_points(trace, "iid", n_windows=40, seed=0)
    assert len(points) == 40 and list(points.columns) == ["x", "y", "task", "log_scale"]
    iid = trace[trace.protocol == "iid"]
    assert set(zip(points.x, points.y, strict=True)) <= set(zip(iid.z_0, iid.z_1, strict=True))
    assert len(latent_scatter_points(trace, "iid", n_windows=10_000)) == len(iid)  # no more than there are
    with pytest.raises(ValueError, match="no 'ood' rows"):
        latent_scatter_points(trace, "ood")


def test_more_than_two_latent_dimensions_go_through_tsne() -> None:
    z = _trace(latent_dim=4)[["z_0", "z_1", "z_2", "z_3"]].to_numpy()[:60]
    xy = two_dimensional(z)
    assert xy.shape == (60, 2) and np.isfinite(xy).all()
    np.testing.assert_array_equal(two_dimensional(z[:, :2]), z[:, :2])


def test_tracking_points_follow_the_longest_episode() -> None:
    points = tracking_points(_trace(), "ns10")
    assert len(points) == 40  # task 2's episode: 30 + 10 steps
    np.testing.assert_array_equal(points["step"], np.arange(40))
    assert points["task_changed"].sum() == 3
    expected = (0.5 * ((2 + np.arange(40) // 10) % 3) - 0.5) / U_MAX
    np.testing.assert_allclose(points["parameter"], expected)


@pytest.mark.smoke
def test_figures_are_written_as_png(tmp_path: Path) -> None:
    trace = _trace()
    debias = pd.DataFrame(
        {"policy": ["a", "b"] * 6, "task": np.repeat(range(3), 4), "log_scale": np.repeat([-1, 0, 1], 4)}
    )
    debias["z_0"], debias["z_1"] = np.linspace(-1, 1, 12), np.zeros(12)
    paths = [
        plot_latent_scatter(latent_scatter_points(trace), tmp_path / "fig3.png"),
        plot_tracking(tracking_points(trace, "ns10"), tmp_path / "fig4.png"),
        plot_debias(debias, tmp_path / "figures" / "fig5.png"),
    ]
    for path in paths:
        assert path.read_bytes()[:8] == PNG_SIGNATURE
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["fig3.png", "fig4.png", "fig5.png", "figures"]


@pytest.mark.smoke
def test_study_figures_are_written_as_png(tmp_path: Path) -> None:
    table = pd.DataFrame(
        {
            "variant": ["a", "a", "b", "b"],
            "protocol": ["iid", "ns50"] * 2,
            "mean": [50.0, 40.0, 60.0, 30.0],
            "std": [5.0, 4.0, 0.0, 3.0],
            "paper_mean": [55.0, None, None, None],
            "x": [0.2, 0.2, 10.0, 10.0],
        }
    )
    curve = plot_study_curve(table, tmp_path / "curve.png", "beta", "beta", "log")
    bars = plot_study_bars(table, tmp_path / "bars.png", "ablation")
    assert curve.read_bytes()[:8] == PNG_SIGNATURE and bars.read_bytes()[:8] == PNG_SIGNATURE
