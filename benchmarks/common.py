"""Timing helpers shared by the benchmarks."""

from __future__ import annotations

import json
import platform
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch


def best_time(fn: Callable[[], object], *, min_seconds: float = 0.3, repeats: int = 5) -> float:
    """Seconds per call: the best of ``repeats`` rounds, each looping for at least ``min_seconds`` / ``repeats``."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        calls, started = 0, time.perf_counter()
        while True:
            fn()
            calls += 1
            elapsed = time.perf_counter() - started
            if elapsed >= min_seconds / repeats:
                break
        best = min(best, elapsed / calls)
    return best


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (for a service a benchmark or test starts)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def stack_ports(first: int, offset: int) -> tuple[int, int, int]:
    """(router, status API, CSMS) ports of one benchmarked stack: ``first + offset`` and the two after it, or, with
    ``first`` 0, three ports the system reports free now (so the benchmark runs beside another stack)."""
    if first:
        return first + offset, first + offset + 1, first + offset + 2
    with socket.socket() as a, socket.socket() as b, socket.socket() as c:
        for sock in (a, b, c):
            sock.bind(("127.0.0.1", 0))
        return a.getsockname()[1], b.getsockname()[1], c.getsockname()[1]


def process_memory_mib(pid: int, field: str = "VmRSS") -> float:
    """A memory figure of a process from /proc/<pid>/status [MiB] (Linux): VmRSS now, VmHWM its peak."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def machine() -> dict[str, Any]:
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "processor": platform.processor() or platform.machine(),
    }


def write_json(path: str | None, payload: dict[str, Any]) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(payload, indent=2) + "\n")
        print(f"\nwrote {path}")
