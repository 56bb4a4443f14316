"""The compiled CPU kernel of :func:`bcr_torch.solve_dare`: build, cache, load, choose.

``csrc/dare.cpp`` registers the torch operator ``bcr_torch::dare`` (``torch.library``). It is
compiled on first use with ``torch.utils.cpp_extension`` (needs a C++ compiler and ninja) into
a cache folder, ``$XDG_CACHE_HOME/bcr-torch`` or ``~/.cache/bcr-torch`` (``BCR_TORCH_CACHE``
overrides), keyed by the torch and Python versions and a hash of the source; later processes
load the cached library in milliseconds. Concurrent first builds in several processes are
serialised by an ``flock`` on the cache folder (released by the kernel when a holder dies, so
a killed build cannot leave a stale lock).

``BCR_RICCATI_BACKEND`` chooses: ``auto`` (default: the kernel where it applies, else
torch), ``torch`` (never the kernel), ``cpp`` (the kernel, raising if it cannot be built).
When the torch path runs because of the variable or a failed build, one warning says so,
once per process.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import sys
import warnings
from pathlib import Path

import torch

from bcr_torch.errors import InputError

SOURCE = Path(__file__).parent / "csrc" / "dare.cpp"
NAME = "bcr_torch_dare"
MAX_SIZE = 16  # the kernel's fixed-size arrays; larger n or m run on the torch path
BACKENDS = ("auto", "torch", "cpp")

_state: dict[str, object] = {"loaded": False, "error": None, "warned": set()}


def cache_dir() -> Path:
    """The build folder for this torch, Python and kernel source."""
    root = os.environ.get("BCR_TORCH_CACHE")
    if root is None:
        xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
        root = os.path.join(xdg, "bcr-torch")
    digest = hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:12]
    py = f"py{sys.version_info.major}{sys.version_info.minor}"
    return Path(root) / f"riccati-torch{torch.__version__}-{py}-{digest}"


def load(verbose: bool = False) -> None:
    """Build (first time) and load the kernel into this process; raise if that fails."""
    if _state["loaded"]:
        return
    build = cache_dir()
    build.mkdir(parents=True, exist_ok=True)
    library = build / f"{NAME}.so"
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

                cpp_load(name=NAME, sources=[str(SOURCE)], build_directory=str(build),
                         extra_cflags=["-O3"], is_python_module=False, verbose=verbose)
                done.write_text(f"{NAME} built for torch {torch.__version__}\n")
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    _state["loaded"] = True


def backend() -> str:
    """The backend asked for by ``BCR_RICCATI_BACKEND`` (``auto`` when unset)."""
    value = os.environ.get("BCR_RICCATI_BACKEND", "auto").strip().lower() or "auto"
    if value not in BACKENDS:
        raise InputError(f"BCR_RICCATI_BACKEND must be one of {', '.join(BACKENDS)}, "
                         f"got {value!r}")
    return value


def available() -> bool:
    """Whether the kernel may run: not switched off, and built and loaded (tried once)."""
    choice = backend()
    if choice == "torch":
        _warn_once("env", "bcr_torch: BCR_RICCATI_BACKEND=torch, solve_dare runs the pure-torch "
                          "solver")
        return False
    if not _state["loaded"] and _state["error"] is None:
        try:
            load()
        except Exception as exc:  # no compiler, no ninja, a read-only cache: fall back
            _state["error"] = exc
    if _state["error"] is not None:
        if choice == "cpp":
            raise RuntimeError("BCR_RICCATI_BACKEND=cpp but the Riccati kernel could not be "
                               f"built: {_state['error']}") from _state["error"]
        first = str(_state["error"]).strip().splitlines() or [type(_state["error"]).__name__]
        _warn_once("build", "bcr_torch: compiled Riccati kernel unavailable "
                            f"({first[0][:200]}); solve_dare runs the pure-torch solver")
        return False
    return True


def _warn_once(key: str, message: str) -> None:
    warned = _state["warned"]
    if key not in warned:
        warned.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=4)
