"""Every path a run writes lies inside its folder: '..', absolute names and symbolic links are refused."""

from __future__ import annotations

from pathlib import Path

import pytest

from sb3_dora import pipeline
from sb3_dora.config import path_inside


def test_a_path_below_the_run_folder_is_kept_as_given(tmp_path: Path) -> None:
    assert path_inside(tmp_path, "models", "dora", "seed_0.zip") == tmp_path / "models" / "dora" / "seed_0.zip"
    assert path_inside(tmp_path / "run", "a..b.md") == tmp_path / "run" / "a..b.md"  # not a parent: a name


@pytest.mark.parametrize("parts", [("..", "x.md"), ("models", "..", "..", "x"), ("/tmp/x",), ("eval", "/etc/x.csv")])
def test_dot_dot_and_absolute_names_are_refused(parts: tuple[str, ...], tmp_path: Path) -> None:
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=r"outside the run folder .*run \(through '..', an absolute name"):
        path_inside(out, *parts)


def test_a_symbolic_link_out_of_the_run_folder_is_refused(tmp_path: Path) -> None:
    out, elsewhere = tmp_path / "run", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (out / "models").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(ValueError, match=r"leads to .*elsewhere.*seed_0.zip, outside the run folder"):
        pipeline.model_path(out, "dora", 0)
    (out / "logs").mkdir()
    (out / "logs" / "inner").symlink_to(out / "logs", target_is_directory=True)  # a link that stays inside is fine
    assert path_inside(out, "logs", "inner", "x") == out / "logs" / "inner" / "x"
