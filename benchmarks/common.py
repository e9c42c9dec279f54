"""Timing helpers shared by the benchmarks."""

from __future__ import annotations

import json
import os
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


PORTS_FROM, PORTS_PER_PROCESS = 20_000, 1_500
"""Where `free_port` draws: 20000-31999, below Linux's ephemeral range (32768-60999), so no client socket of any
process is handed one of them between the check and the service's bind; each test worker (pytest-xdist's
PYTEST_XDIST_WORKER) or other process its own block of 1500, so two parallel tests never draw the same one; and
above the stack's defaults (7447, 8000, 8443, 9000, 91xx), so a stack running beside keeps its ports."""
_next_port: dict[str, int] = {}


def _block() -> int:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    index = int(worker[2:]) if worker.startswith("gw") and worker[2:].isdigit() else os.getpid()
    return PORTS_FROM + (index % ((32_000 - PORTS_FROM) // PORTS_PER_PROCESS)) * PORTS_PER_PROCESS


def free_port(count: int = 1) -> int:
    """The first of ``count`` consecutive TCP ports on 127.0.0.1 that are free now (for the services a benchmark or
    test starts: a mesh's routers, an agent and its standby), from this process's own block (`PORTS_FROM`); each
    call moves on, so a port a finished test just let go is not handed out again at once."""
    block = _block()
    for _ in range(PORTS_PER_PROCESS):
        start = _next_port.get("port", block)
        if start + count > block + PORTS_PER_PROCESS:
            start = block
        _next_port["port"] = start + count
        sockets = [socket.socket() for _ in range(count)]
        try:
            for k, sock in enumerate(sockets):
                sock.bind(("127.0.0.1", start + k))
            return start
        except OSError:
            continue
        finally:
            for sock in sockets:
                sock.close()
    raise OSError(f"no {count} consecutive free ports in {block}-{block + PORTS_PER_PROCESS - 1}")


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
