"""Files written whole or not at all: an interrupted job never leaves a partial file under a final name."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def written_atomically(path: str | os.PathLike) -> Iterator[Path]:
    """Write to a temporary file beside ``path``, renamed to ``path`` when the block finishes without error.

    The temporary name is the writer's own (process id and a random part), so two writers of one path never write
    into one file, and it keeps the suffix (``.seed_0.tmp-PID-XXXXXXXX.zip`` for ``seed_0.zip``) for writers that
    choose the format by it; it is removed if the block raises. The file is flushed to the disk before the rename
    and the rename after it, so that a crash of the machine leaves the old file or the new one, whole.

    :param path: the final file (its folder is created)
    :return: the temporary path to write to
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}{path.suffix}")
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
        _fsync(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def _fsync(path: Path) -> None:
    """Flush a file's (or a folder's entries') data to the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
