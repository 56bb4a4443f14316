"""Running a test with a compiled kernel switched on or off (shared by the kernel tests)."""

from __future__ import annotations

import contextlib

import pytest

from bcr_torch.support.cpp_build import CompiledKernel


@contextlib.contextmanager
def switched_backend(kernel: CompiledKernel, choice: str):
    """Make ``choice`` (``cpp`` or ``torch``) ``kernel``'s process default for the block (the
    default is restored after): ``cpp`` skips the test where the kernel cannot be built here
    (`make test` builds it first, so there it runs)."""
    if choice == "cpp":
        try:
            kernel.load()
        except Exception as exc:  # no compiler
            pytest.skip(f"compiled {kernel.label} unavailable: {exc}")
    with kernel.default_set_to(choice):
        yield choice
