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


def cpu_description() -> str:
    """The CPU's model name and the cores the process sees, e.g. ``"AMD EPYC, 2 cores"``:
    benchmarks print it, since the ratios they report differ from one CPU to another
    (``/proc/cpuinfo`` where there is one, else :func:`platform.processor`)."""
    import os
    import platform

    name = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as info:
            for line in info:
                if line.startswith("model name"):
                    name = line.partition(":")[2].strip()
                    break
    except OSError:
        pass
    name = name or platform.processor() or platform.machine() or "unknown CPU"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{name}, {cores} cores"


@contextlib.contextmanager
def pinned_threads():
    """Pin numpy/scipy BLAS threads to torch's intra-op thread count for a benchmark, restore
    them afterwards; yields a line naming both counts and the CPU.

    An unpinned BLAS on a loaded machine is many times slower than a pinned one and distorts
    any comparison; threadpoolctl is the maintained way to set it from Python.
    """
    from bcr_torch.running.runtime import intra_op_threads, thread_counts

    with intra_op_threads(torch.get_num_threads(), blas=True):
        yield f"{thread_counts()}, CPU: {cpu_description()}"
