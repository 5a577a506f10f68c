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


def test_two_writers_of_one_path_write_apart_and_the_file_is_synced(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os

    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(os.readlink(f"/proc/self/fd/{fd}")) or real_fsync(fd))
    path = tmp_path / "curve.csv"
    with written_atomically(path) as first, written_atomically(path) as second:
        assert first != second  # interleaved writers (two jobs of one run) never share a temporary file
        first.write_text("first")
        second.write_text("second")
        inner = str(second)
    # The inner one landed first, then the outer one replaced it: each whole, neither mixed with the other.
    assert path.read_text() == "first" and sorted(p.name for p in tmp_path.iterdir()) == ["curve.csv"]
    assert synced[:2] == [inner, str(tmp_path)]  # the data before the rename, the folder's entry after it
