"""The compiled CPU kernel of :func:`bcr_torch.solve_dare`: build, cache, load, choose.

``csrc/dare.cpp`` registers the torch operator ``bcr_torch::dare`` (``torch.library``) and a
pybind11 module whose ``dare_canonical`` is ``solve_dare``'s small-solve fast path. It is
compiled on first use and cached by :mod:`bcr_torch.support.cpp_build` (shared with the compiled
Kalman step): ``torch.utils.cpp_extension`` (needs a C++ compiler and ninja) builds into
``$XDG_CACHE_HOME/bcr-torch`` or ``~/.cache/bcr-torch`` (``BCR_TORCH_CACHE`` overrides), keyed
by the torch and Python versions and a hash of the source; later processes load the cached
library in milliseconds; concurrent first builds are serialised by an ``flock``.

The solvers take ``kernel="auto" | "cpp" | "torch"`` (see
:class:`~bcr_torch.support.cpp_build.CompiledKernel`): ``auto`` runs the kernel where it
applies and builds, ``cpp`` raises if it cannot be built, ``torch`` never runs it. None (the
default) takes the process default, ``BCR_RICCATI_BACKEND`` read once on first use (``auto``
when unset; the CLI checks it at start). When the torch path runs because of the variable or a
failed build, one warning says so, once per process.
"""

from __future__ import annotations

from pathlib import Path

from bcr_torch.errors import InputError
from bcr_torch.support import cpp_build as _cpp_build

SOURCE = Path(__file__).parent / "csrc" / "dare.cpp"
NAME = "bcr_torch_dare"
MAX_SIZE = 16  # the kernel's fixed-size arrays; larger n or m run on the torch path

KERNEL = _cpp_build.CompiledKernel(
    NAME, SOURCE, "riccati", "BCR_RICCATI_BACKEND", "Riccati kernel",
    "solve_dare runs the pure-torch solver", "bcr_torch", InputError, python_module=True)
cache_dir, load, applies = KERNEL.cache_dir, KERNEL.load, KERNEL.applies
