"""Process-wide torch settings, changed only inside a ``with`` block and restored exactly.

The library never changes a global setting at import or for good: the closed loop and the
benchmarks use these context managers, so a caller's own settings survive every call.
"""

from __future__ import annotations

import contextlib

import torch

__all__ = ["flush_denormal", "flush_denormal_enabled", "intra_op_threads"]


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
def intra_op_threads(threads: int | None):
    """Run the block with ``threads`` torch intra-op threads (None: leave them), then restore
    the caller's count.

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
        yield
    finally:
        torch.set_num_threads(before)
