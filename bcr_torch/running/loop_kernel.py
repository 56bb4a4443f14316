"""The compiled closed-loop step: build, cache, load, choose.

``csrc/closed_loop.cpp`` registers the torch operator ``bcr_loop::step``: one closed-loop step
of ``bcr`` or ``ce`` with an exact Kalman posterior on a linear plant (the draw, the Riccati
solves, the gain, the input, the plant step, the stage cost, the gain error and the Kalman
update with its drift) for a batch of runs, in one call. Its arithmetic is the compiled Kalman
kernel's (``inference/csrc/kalman_core.h``, included) and the compiled Riccati solver's
(``bcr_torch::dare``, called through the dispatcher, so that kernel is loaded first).
:mod:`bcr_torch.running.compiled_step` decides when it runs.

Built and cached like the other kernels (:mod:`bcr_torch.support.cpp_build`). The
simulator takes ``kernel="auto" | "cpp" | "torch"``; None takes the process default,
``BCR_LOOP_BACKEND`` read once on first use (``auto`` when unset; the CLI checks it at start).
"""

from __future__ import annotations

from pathlib import Path

from bcr_torch.control import riccati_kernel
from bcr_torch.errors import InputError
from bcr_torch.inference import _kalman_kernel
from bcr_torch.support import cpp_build as _cpp_build

SOURCE = Path(__file__).parent / "csrc" / "closed_loop.cpp"
NAME = "bcr_torch_loop"

KERNEL = _cpp_build.CompiledKernel(
    NAME, SOURCE, "loop", "BCR_LOOP_BACKEND", "closed-loop kernel",
    "the simulator steps through the controller's Python path", "bcr_torch", InputError,
    # dare.cpp keys the cache too: the step calls its operator by schema.
    headers=(_kalman_kernel.HEADER, riccati_kernel.SOURCE), requires=(riccati_kernel.KERNEL,))
cache_dir, load, applies = KERNEL.cache_dir, KERNEL.load, KERNEL.applies
