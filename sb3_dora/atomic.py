"""Files written whole or not at all: an interrupted job never leaves a partial file under a final name."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def written_atomically(path: str | os.PathLike) -> Iterator[Path]:
    """Write to a temporary file beside ``path``, renamed to ``path`` when the block finishes without error.

    The temporary name keeps the suffix (``.seed_0.tmp.zip`` for ``seed_0.zip``), for writers that choose the
    format by it; it is removed if the block raises.

    :param path: the final file (its folder is created)
    :return: the temporary path to write to
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
