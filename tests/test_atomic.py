"""A file is written whole or not at all."""

from __future__ import annotations

from pathlib import Path

import pytest

from sb3_dora.atomic import written_atomically


def test_a_finished_write_replaces_the_file(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "report.md"
    with written_atomically(path) as tmp:
        assert tmp.suffix == ".md" and tmp.parent == path.parent
        tmp.write_text("new")
    assert path.read_text() == "new" and sorted(p.name for p in path.parent.iterdir()) == ["report.md"]


def test_an_interrupted_write_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "results.csv"
    path.write_text("good")
    with pytest.raises(KeyboardInterrupt), written_atomically(path) as tmp:
        tmp.write_text("part")
        raise KeyboardInterrupt
    assert path.read_text() == "good" and sorted(p.name for p in tmp_path.iterdir()) == ["results.csv"]
