"""Scratch tensors reused from one update to the next (the particle filter's cloud-sized
temporaries).

A fresh `(100, 1000, 24)` tensor costs its page faults when first written, more than the pass
that fills it (docs/inference.md: ``a + b`` into a fresh tensor 7.2 ms, into an existing one
2.2 ms), and torch's CPU allocator returns such blocks to the system. A temporary that never
leaves a call (noise, products, whitened copies) can instead live in a buffer kept for the
next call. Hand-written: torch has no CPU caching allocator to switch on per object, and the
process-wide malloc settings that would do it are global state.
"""

from __future__ import annotations

import math

import torch

__all__ = ["Workspace"]


class Workspace:
    """Named scratch buffers: :meth:`take` returns a tensor of the shape asked for, reusing the
    buffer of the same ``tag`` where it is large enough. A tag's previous tensor is overwritten
    by its next use: only for temporaries that do not outlive their call. Never saved
    (pickling or deep-copying gives an empty workspace)."""

    def __init__(self):
        self._buffers: dict[str, torch.Tensor] = {}

    def take(self, tag: str, shape: tuple[int, ...] | torch.Size, dtype: torch.dtype,
             device: torch.device | str = "cpu") -> torch.Tensor:
        """An uninitialised contiguous tensor `shape` for ``tag`` (a view of its buffer)."""
        numel = math.prod(shape)
        buffer = self._buffers.get(tag)
        if buffer is None or buffer.dtype != dtype or buffer.device != torch.device(device) \
                or buffer.numel() < numel:
            buffer = self._buffers[tag] = torch.empty(numel, dtype=dtype, device=device)
        return buffer[:numel].view(shape)

    def clear(self) -> None:
        self._buffers.clear()

    def __getstate__(self):
        return {"_buffers": {}}

    def __deepcopy__(self, memo):
        return Workspace()
