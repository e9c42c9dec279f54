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
PROJECT = re.compile(r"^(cpo_agent|services|simulator|dso_feed|stack|benchmarks)/")
"""A frame of this project (py-spy names files from their sys.path entry: ``cpo_agent/csms/connection.py``)."""
LIBRARIES = (
    ("ocpp library", re.compile(r"^ocpp/")),
    ("jsonschema", re.compile(r"^(jsonschema|referencing|rpds)/")),
    ("websockets", re.compile(r"^websockets/")),
    ("sqlalchemy / sqlite", re.compile(r"^sqlalchemy/|sqlite3")),
    ("ssl", re.compile(r"^ssl\.py")),
    ("asyncio", re.compile(r"^asyncio/")),
    ("json / dataclasses / re", re.compile(r"^(json/|dataclasses\.py|re/|copy\.py)")),
    ("zenoh", re.compile(r"zenoh")),
    ("torch / numpy", re.compile(r"^(torch|numpy)/")),
    ("start-up (imports)", re.compile(r"importlib")),
)
"""Where the innermost frame of a sample is (self time), first match wins; the rest is "other"."""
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
    """py-spy's raw (collapsed) stacks, ``frame;frame;... count`` per line, as shares of the samples: self time
    by library (the innermost frame), and time by the innermost frame of this project's code (what our function
    spent, the library calls it made included)."""
    libraries: Counter[str] = Counter()
    ours: Counter[str] = Counter()
    total = 0
    for line in lines:
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        n = int(count)
        total += n
        frames = [_frame(frame) for frame in stack.split(";")]
        leaf_file = frames[-1][1]
        if PROJECT.search(leaf_file):
            libraries["this project"] += n
        else:
            libraries[next((name for name, pattern in LIBRARIES if pattern.search(leaf_file)), "other")] += n
        own = next((f for f in reversed(frames) if PROJECT.search(f[1])), None)
        ours["(no project frame)" if own is None else f"{own[0]} ({own[1]})"] += n

    def shares(counts: Counter[str], limit: int | None = None) -> dict[str, float]:
        return {name: round(100.0 * n / max(total, 1), 1) for name, n in counts.most_common(limit)}

    return {"samples": total, "self_pct_by_library": shares(libraries), "pct_by_project_function": shares(ours, top)}


def _frame(text: str) -> tuple[str, str]:
    """(function, file) of one py-spy frame ``function (file:line)``."""
    match = FRAME.match(text)
    return (match["function"], match["file"]) if match else (text, "")


__all__ = ["Sampler", "summarise"]
