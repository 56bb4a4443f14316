"""Build, cache and load a compiled torch operator: shared by the compiled kernels.

A kernel's C++ source registers a torch operator (``torch.library``). It is compiled on first
use with ``torch.utils.cpp_extension`` (needs a C++ compiler and ninja) into a cache folder,
``$XDG_CACHE_HOME/bcr-torch`` or ``~/.cache/bcr-torch`` (``BCR_TORCH_CACHE`` overrides), keyed
by the torch and Python versions and a hash of the source; later processes load the cached
library in milliseconds. Concurrent first builds in several processes are serialised by an
``flock`` on the cache folder (released by the kernel when a holder dies, so a killed build
cannot leave a stale lock). Used by :mod:`inference._kalman_kernel` and
:mod:`bcr_torch.riccati_kernel` (``inference`` never imports ``bcr_torch``).
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import sys
import warnings
from pathlib import Path

import torch

__all__ = ["cache_dir", "build_and_load", "warn_once"]


def cache_dir(source: Path, prefix: str) -> Path:
    """The build folder of ``source`` for this torch and Python, ``<cache>/<prefix>-...``."""
    root = os.environ.get("BCR_TORCH_CACHE")
    if root is None:
        xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
        root = os.path.join(xdg, "bcr-torch")
    digest = hashlib.sha256(source.read_bytes()).hexdigest()[:12]
    py = f"py{sys.version_info.major}{sys.version_info.minor}"
    return Path(root) / f"{prefix}-torch{torch.__version__}-{py}-{digest}"


def build_and_load(name: str, source: Path, build: Path, verbose: bool = False) -> None:
    """Build ``source`` into ``build/<name>.so`` (first time) and load it; raise on failure."""
    build.mkdir(parents=True, exist_ok=True)
    library = build / f"{name}.so"
    done = build / "built.ok"  # written after a build that loaded, so a torn .so is rebuilt
    with open(build / "build.flock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one builder at a time across processes
        try:
            if done.exists() and library.exists():
                torch.ops.load_library(str(library))
            else:
                # Held by us, so a leftover of cpp_extension's own lock file is stale.
                (build / "lock").unlink(missing_ok=True)
                from torch.utils.cpp_extension import load as cpp_load

                cpp_load(name=name, sources=[str(source)], build_directory=str(build),
                         extra_cflags=["-O3"], is_python_module=False, verbose=verbose)
                done.write_text(f"{name} built for torch {torch.__version__}\n")
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def warn_once(warned: set, key: str, message: str, stacklevel: int) -> None:
    """One ``RuntimeWarning`` per ``key`` and process (``warned`` is the caller's set)."""
    if key not in warned:
        warned.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=stacklevel + 1)
