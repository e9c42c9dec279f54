"""Process-wide numeric settings, set deliberately by each entry point (CLIs, services, benchmarks, tests).

On 2 cores, multithreaded BLAS and torch intra-op threads on this project's tiny matrices cost far more than
they save, so both default to one thread. Parallelism that pays is coarse: the NumPy power-flow kernel can split
large batches (>= 256 scenarios) over worker threads, each working on its own chunk.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import torch
from threadpoolctl import threadpool_limits

_state: dict[str, object] = {"power_flow_workers": 1, "pool": None}


def set_threads(n: int = 1, *, power_flow_workers: int = 1) -> None:
    """Use ``n`` torch intra-op threads and single-threaded BLAS; ``power_flow_workers`` threads for large
    power-flow batches."""
    if n < 1 or power_flow_workers < 1:
        raise ValueError("thread counts must be >= 1")
    torch.set_num_threads(n)
    threadpool_limits(limits=1, user_api="blas")
    if _state["power_flow_workers"] != power_flow_workers and _state["pool"] is not None:
        pool = _state["pool"]
        assert isinstance(pool, ThreadPoolExecutor)
        pool.shutdown(wait=True)
        _state["pool"] = None
    _state["power_flow_workers"] = power_flow_workers


def power_flow_workers() -> int:
    """Threads that split large power-flow batches."""
    workers = _state["power_flow_workers"]
    assert isinstance(workers, int)
    return workers


def worker_pool() -> ThreadPoolExecutor:
    """The shared thread pool of the power flow, created on first use."""
    pool = _state["pool"]
    if pool is None:
        pool = ThreadPoolExecutor(max_workers=power_flow_workers(), thread_name_prefix="power-flow")
        _state["pool"] = pool
    assert isinstance(pool, ThreadPoolExecutor)
    return pool
