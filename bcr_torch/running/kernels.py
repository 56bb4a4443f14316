"""The one home of kernel selection: the compiled kernels a run's numbers depend on, the path
each takes, and the command line's reading of their process defaults.

Each kernel's own :class:`~bcr_torch.support.cpp_build.CompiledKernel` decides per call
(``choice``, ``applies``); this module is the list of them, so that a new kernel is added in
one place and the CLI, ``config.json`` and the resume check all see it.
"""

from __future__ import annotations

__all__ = ["compiled_kernels", "kernels_in_use", "load_defaults"]


def compiled_kernels() -> dict:
    """``{"riccati": CompiledKernel, "kalman": ..., "loop": ...}``: the compiled kernels a
    run's numbers depend on."""
    from bcr_torch.control import riccati_kernel
    from bcr_torch.inference import _kalman_kernel
    from bcr_torch.running import loop_kernel

    return {"riccati": riccati_kernel.KERNEL, "kalman": _kalman_kernel.KERNEL,
            "loop": loop_kernel.KERNEL}


def kernels_in_use() -> dict[str, str]:
    """``{"riccati": "cpp" | "torch", "kalman": ..., "loop": ...}``: the path each compiled
    kernel's process default takes. Recorded in ``config.json``: the paths agree only to
    round-off, which a chaotic closed loop amplifies, so a run resumes only under the kernels
    it started with."""
    paths = {name: kernel.in_use() for name, kernel in compiled_kernels().items()}
    if paths["riccati"] != "cpp" or paths["kalman"] != "cpp":
        paths["loop"] = "torch"  # the closed-loop step runs only on their compiled arithmetic
    return paths


def load_defaults() -> None:
    """Read every kernel's process default once (its ``BCR_*_BACKEND`` setting) and build or
    load the kernels it asks for; raises the kernel's ValueError for a bad setting."""
    for kernel in compiled_kernels().values():
        kernel.load_default()
