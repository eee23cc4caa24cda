"""Every subpackage is in pyproject.toml's ``packages`` (the folder -> package mapping lists them
by hand): one left out installs nowhere but an editable checkout (``daemon/components`` once did,
so a wheel's daemon had no parts at all)."""

from __future__ import annotations

import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FOLDER_PACKAGE = {"daemon": "skynav", "drivers": "skynav.drivers", "hil": "skynav.hil"}


def test_every_subpackage_is_listed() -> None:
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    found = set()
    for folder, package in FOLDER_PACKAGE.items():
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / folder)
            found.add(".".join([package, *rel.parts]))
    assert found - listed == set()
