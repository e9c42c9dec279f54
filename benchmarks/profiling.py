"""Where a stack process's time goes: py-spy sampling a running service (``pip install -e '.[profile]'``), its
stacks summarised per module group and per function (self time), as JSON a benchmark can write beside its
timings.

    with Sampler({"csms": pid, "simulator": pid}, folder):   # py-spy record --format raw on each
        ...                                                   # the day
    summary = Sampler.summary(folder)                          # {process: {"groups": ..., "functions": ...}}
"""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

RATE_HZ = 200
"""Samples per second and process (py-spy's default is 100)."""
GROUPS = (
    ("project: CSMS blocks", re.compile(r"cpo_agent/csms/")),
    ("project: services.ocpp", re.compile(r"services/ocpp/")),
    ("project: records", re.compile(r"services/records/")),
    ("project: emulated site", re.compile(r"simulator/service/")),
    ("project: physics", re.compile(r"simulator/physics/")),
    ("project: transport", re.compile(r"services/")),
    ("ocpp library", re.compile(r"site-packages/ocpp/")),
    ("jsonschema", re.compile(r"site-packages/(jsonschema|referencing|rpds)")),
    ("websockets", re.compile(r"site-packages/websockets/")),
    ("sqlalchemy / sqlite", re.compile(r"site-packages/sqlalchemy/|sqlite3")),
    ("zenoh", re.compile(r"zenoh")),
    ("torch / numpy", re.compile(r"site-packages/(torch|numpy)/")),
    ("ssl", re.compile(r"ssl\.py|_ssl")),
    ("asyncio", re.compile(r"asyncio/")),
    ("json", re.compile(r"json/|orjson")),
)
"""Module groups, first match wins, matched on the innermost frame (self time)."""
FRAME = re.compile(r"^(?P<function>.*) \((?P<file>[^()]*?)(?::\d+)?\)$")


class Sampler:
    """py-spy on some processes while the block runs; raw stacks in ``folder/<name>.txt``."""

    def __init__(self, pids: dict[str, int], folder: Path) -> None:
        self.pids, self.folder = pids, folder
        self.running: dict[str, subprocess.Popen[bytes]] = {}

    def __enter__(self) -> Sampler:
        beside = Path(sys.executable).parent / "py-spy"  # the virtual environment's, when it is not on PATH
        spy = str(beside) if beside.exists() else shutil.which("py-spy")
        if spy is None:
            raise RuntimeError("py-spy is not installed: pip install -e '.[profile]'")
        self.folder.mkdir(parents=True, exist_ok=True)
        for name, pid in self.pids.items():
            command = [spy, "record", "--pid", str(pid), "--format", "raw", "--rate", str(RATE_HZ), "--nonblocking",
                       "--output", str(self.folder / f"{name}.txt")]  # fmt: skip
            self.running[name] = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return self

    def __exit__(self, *exc: object) -> None:
        for process in self.running.values():
            process.send_signal(signal.SIGINT)  # py-spy writes its file on SIGINT
        for process in self.running.values():
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()

    @staticmethod
    def summary(folder: Path, *, top: int = 12) -> dict[str, Any]:
        """Per process: samples, the share of self time per module group, and the functions with the most."""
        out = {}
        for path in sorted(folder.glob("*.txt")):
            out[path.stem] = summarise(path.read_text().splitlines(), top=top)
        return out


def summarise(lines: list[str], *, top: int = 12) -> dict[str, Any]:
    """py-spy's raw (collapsed) stacks, ``frame;frame;... count`` per line, as shares of the samples."""
    groups: Counter[str] = Counter()
    functions: Counter[str] = Counter()
    total = 0
    for line in lines:
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        n = int(count)
        total += n
        leaf = stack.split(";")[-1]
        match = FRAME.match(leaf)
        function, file = (match["function"], match["file"]) if match else (leaf, "")
        functions[f"{function} ({short(file)})"] += n
        groups[next((name for name, pattern in GROUPS if pattern.search(file)), "other")] += n
    share = {name: round(100.0 * n / max(total, 1), 1) for name, n in groups.most_common()}
    hot = [
        {"function": name, "self_pct": round(100.0 * n / max(total, 1), 1)} for name, n in functions.most_common(top)
    ]
    return {"samples": total, "self_pct_by_group": share, "top_self": hot}


ROOT = str(Path(__file__).resolve().parents[1])


def short(file: str) -> str:
    """A frame's file from the package root (``cpo_agent/csms/connection.py``, ``websockets/frames.py``)."""
    for marker in ("site-packages/", ROOT + "/", "python3.11/"):
        if marker in file:
            file = file.split(marker, 1)[1]
    return file


__all__ = ["Sampler", "summarise"]
