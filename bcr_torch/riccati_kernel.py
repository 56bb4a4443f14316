"""The compiled CPU kernel of :func:`bcr_torch.solve_dare`: build, cache, load, choose.

``csrc/dare.cpp`` registers the torch operator ``bcr_torch::dare`` (``torch.library``). It is
compiled on first use and cached by :mod:`inference._cpp_build` (shared with the compiled
Kalman step): ``torch.utils.cpp_extension`` (needs a C++ compiler and ninja) builds into
``$XDG_CACHE_HOME/bcr-torch`` or ``~/.cache/bcr-torch`` (``BCR_TORCH_CACHE`` overrides), keyed
by the torch and Python versions and a hash of the source; later processes load the cached
library in milliseconds; concurrent first builds are serialised by an ``flock``.

``BCR_RICCATI_BACKEND`` chooses: ``auto`` (default: the kernel where it applies, else
torch), ``torch`` (never the kernel), ``cpp`` (the kernel, raising if it cannot be built).
When the torch path runs because of the variable or a failed build, one warning says so,
once per process.
"""

from __future__ import annotations

import os
from pathlib import Path

from bcr_torch.errors import InputError
from inference import _cpp_build

SOURCE = Path(__file__).parent / "csrc" / "dare.cpp"
NAME = "bcr_torch_dare"
MAX_SIZE = 16  # the kernel's fixed-size arrays; larger n or m run on the torch path
BACKENDS = ("auto", "torch", "cpp")

_state: dict[str, object] = {"loaded": False, "error": None, "warned": set()}


def cache_dir() -> Path:
    """The build folder for this torch, Python and kernel source."""
    return _cpp_build.cache_dir(SOURCE, "riccati")


def load(verbose: bool = False) -> None:
    """Build (first time) and load the kernel into this process; raise if that fails."""
    if _state["loaded"]:
        return
    _cpp_build.build_and_load(NAME, SOURCE, cache_dir(), verbose)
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
    _cpp_build.warn_once(_state["warned"], key, message, stacklevel=4)
