"""The distribution ships every package of the source tree (the tests run on an editable install, which
would not notice a package missing from setup.cfg; a user's ``pip install .`` would)."""

from __future__ import annotations

import configparser
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_is_listed_in_setup_cfg() -> None:
    config = configparser.ConfigParser()
    config.read(ROOT / "setup.cfg")
    listed = {line.strip() for line in config["options"]["packages"].splitlines() if line.strip()}
    on_disk = {".".join(init.parent.relative_to(ROOT).parts) for init in (ROOT / "sb3_dora").rglob("__init__.py")}
    assert on_disk - listed == set(), f"add these to setup.cfg's packages: {sorted(on_disk - listed)}"
