"""A fixture's work done once per test run, whichever pytest-xdist worker asks first: the others wait on a file
lock and read what it left (pytest-xdist's own recipe; scheduling by group does not hold under pytest 9.2, whose
node ids xdist 3.8 can no longer suffix)."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from filelock import FileLock


def run_once(tmp_path_factory: pytest.TempPathFactory, name: str, compute: Callable[[Path], Any]) -> tuple[Path, Any]:
    """(the folder ``compute`` wrote into, what it returned, JSON-able), computed by one worker of this run."""
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if run is None:  # no xdist: this process is the only one
        folder = tmp_path_factory.mktemp(name)
        return folder, compute(folder)
    folder = tmp_path_factory.getbasetemp().parent / f"{name}-{run}"
    with FileLock(f"{folder}.lock"):
        done = folder / "once.json"
        if not done.exists():
            folder.mkdir(exist_ok=True)
            done.with_suffix(".tmp").write_text(json.dumps(compute(folder)))
            done.with_suffix(".tmp").rename(done)
        return folder, json.loads(done.read_text())
