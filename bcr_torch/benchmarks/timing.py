"""Wall-clock timing shared by the benchmarks."""

from __future__ import annotations

import time
from collections.abc import Callable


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
