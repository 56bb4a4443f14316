"""Wall-clock timing shared by the benchmarks."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable

import torch


def best_time(fn: Callable[[], object], min_seconds: float = 0.2, repeats: int = 5) -> float:
    """Seconds per call of ``fn``: the best of ``repeats`` rounds of at least ``min_seconds``.

    The minimum over rounds is the estimate least disturbed by other load on the machine.
    """
    fn()  # warm up caches and lazy initialisation
    start = time.perf_counter()
    fn()
    once = max(time.perf_counter() - start, 1e-7)
    calls = max(1, int(min_seconds / once))
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - start) / calls)
    return best


@contextlib.contextmanager
def pinned_threads():
    """Pin numpy/scipy BLAS threads to torch's intra-op thread count for a benchmark, restore
    them afterwards; yields a line naming both counts.

    An unpinned BLAS on a loaded machine is many times slower than a pinned one and distorts
    any comparison; threadpoolctl is the maintained way to set it from Python.
    """
    from threadpoolctl import threadpool_info, threadpool_limits

    torch_threads = torch.get_num_threads()
    with threadpool_limits(limits=torch_threads):
        blas = sorted({pool["num_threads"] for pool in threadpool_info()}) or [torch_threads]
        yield (f"torch threads={torch_threads}, numpy/scipy BLAS threads="
               f"{','.join(map(str, blas))}")
