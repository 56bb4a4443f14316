"""Process-wide torch settings, changed only inside a ``with`` block and restored exactly.

The library never changes a global setting at import or for good: the closed loop and the
benchmarks use these context managers, so a caller's own settings survive every call.
"""

from __future__ import annotations

import contextlib

import torch

__all__ = ["flush_denormal", "flush_denormal_enabled", "intra_op_threads", "thread_counts"]


def flush_denormal_enabled() -> bool:
    """Whether the CPU flushes subnormal floats to zero now (torch has no getter: a subnormal
    float64 multiplied by one comes out zero exactly when flushing is on)."""
    tiny = torch.tensor([2.5e-310], dtype=torch.float64)
    return bool((tiny * 1.0 == 0).item())


@contextlib.contextmanager
def flush_denormal(enabled: bool = True):
    """Flush subnormal floats to zero inside the block (where the CPU supports it), then
    restore the caller's setting.

    Long runs breed subnormal numbers (covariances of well-known parameters, converged
    doubling terms); arithmetic on them is 10-100x slower on x86 CPUs and carries no
    information at these scales.
    """
    before = flush_denormal_enabled()
    torch.set_flush_denormal(enabled)
    try:
        yield
    finally:
        torch.set_flush_denormal(before)


@contextlib.contextmanager
def intra_op_threads(threads: int | None, blas: bool = False):
    """Run the block with ``threads`` torch intra-op threads (None: leave them), and with
    ``blas`` numpy's and scipy's BLAS pools at the same count (threadpoolctl), then restore
    the caller's counts. The one home of the project's thread settings: the closed loop, the
    command line, a sweep's cells and the benchmarks all come here.

    Small-matrix work (4 x 4 solves, 24 x 24 covariances over a batch) gains nothing from
    more threads and loses a lot when they oversubscribe the cores: one thread is the fast
    default for the closed loop.
    """
    if threads is None:
        yield
        return
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        from bcr_torch.errors import InputError

        raise InputError(f"threads must be an integer >= 1 or None, got {threads!r}")
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        if blas:
            from threadpoolctl import threadpool_limits

            with threadpool_limits(limits=threads):
                yield
        else:
            yield
    finally:
        torch.set_num_threads(before)


def thread_counts() -> str:
    """``"torch threads=T, numpy/scipy BLAS threads=B"``: what a benchmark prints."""
    from threadpoolctl import threadpool_info

    torch_threads = torch.get_num_threads()
    blas = sorted({pool["num_threads"] for pool in threadpool_info()}) or [torch_threads]
    return (f"torch threads={torch_threads}, numpy/scipy BLAS threads="
            f"{','.join(map(str, blas))}")
