"""Build, cache and load a compiled torch operator: shared by the compiled kernels.

A kernel's C++ source registers a torch operator (``torch.library``). It is compiled on first
use with ``torch.utils.cpp_extension`` (needs a C++ compiler and ninja) into a cache folder,
``$XDG_CACHE_HOME/bcr-torch`` or ``~/.cache/bcr-torch`` (``BCR_TORCH_CACHE`` overrides), keyed
by the torch and Python versions and a hash of the source; later processes load the cached
library in milliseconds. Concurrent first builds in several processes are serialised by an
``flock`` on the cache folder (released by the kernel when a holder dies, so a killed build
cannot leave a stale lock). Used by :mod:`bcr_torch.inference._kalman_kernel`,
:mod:`bcr_torch.control.riccati_kernel` and :mod:`bcr_torch.running.loop_kernel`.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import importlib.util
import os
import subprocess
import sys
import warnings
from pathlib import Path

import torch

from bcr_torch.errors import KernelUnavailable

__all__ = ["CHOICES", "CompiledKernel", "build_and_load", "cache_dir", "warn_once"]


CFLAGS = ("-O3",)


@functools.lru_cache(maxsize=1)
def _compiler_identity() -> str:
    """The C++ compiler torch would use (``$CXX`` or ``c++``) and its version line."""
    compiler = os.environ.get("CXX", "c++")
    try:
        version = subprocess.run([compiler, "--version"], capture_output=True, text=True,
                                 timeout=30).stdout.splitlines()[:1]
    except (OSError, subprocess.SubprocessError):
        version = ["(not found)"]
    return f"{compiler} {' '.join(version)}"


def cache_dir(source: Path, prefix: str, headers: tuple[Path, ...] = ()) -> Path:
    """The build folder of ``source`` for this torch and Python, ``<cache>/<prefix>-...``;
    its hash covers the source and the ``headers`` it includes, the flags, the compiler and
    torch's exact build, so a library built another way is never loaded."""
    # An empty value is "not set" (as for XDG_CACHE_HOME): never the working directory.
    root = os.environ.get("BCR_TORCH_CACHE") or None
    if root is None:
        xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
        root = os.path.join(xdg, "bcr-torch")
    key = b"\0".join([source.read_bytes(), *(h.read_bytes() for h in headers),
                      " ".join(CFLAGS).encode(),
                      _compiler_identity().encode(),
                      str(getattr(torch.version, "git_version", "")).encode()])
    digest = hashlib.sha256(key).hexdigest()[:12]
    py = f"py{sys.version_info.major}{sys.version_info.minor}"
    return Path(root) / f"{prefix}-torch{torch.__version__}-{py}-{digest}"


def build_and_load(name: str, source: Path, build: Path, verbose: bool = False,
                   headers: tuple[Path, ...] = (), python_module: bool = False):
    """Build ``source`` into ``build/<name>.so`` (first time) and load it; raise on failure.
    The folders of ``headers`` are on the include path. With ``python_module`` the library's
    own pybind11 module (``PYBIND11_MODULE(TORCH_EXTENSION_NAME, ...)``) is returned too, else
    None: its functions skip the dispatcher, for calls where its overhead is the cost."""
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

                includes = sorted({str(h.parent) for h in headers})
                cpp_load(name=name, sources=[str(source)], build_directory=str(build),
                         extra_cflags=list(CFLAGS), extra_include_paths=includes,
                         is_python_module=False, verbose=verbose)
                done.write_text(f"{name} built for torch {torch.__version__}\n")
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    if not python_module:
        return None
    # The same file, already loaded: the import only runs its module initialiser.
    spec = importlib.util.spec_from_file_location(name, library)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def warn_once(warned: set, key: str, message: str, stacklevel: int) -> None:
    """One ``RuntimeWarning`` per ``key`` and process (``warned`` is the caller's set)."""
    if key not in warned:
        warned.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=stacklevel + 1)


CHOICES = ("auto", "cpp", "torch")


class CompiledKernel:
    """One compiled kernel: its source, its default choice and its per-process state.

    Every call that may use the kernel takes a choice, ``kernel``: ``"auto"`` (the kernel where
    it applies and builds, else torch), ``"cpp"`` (the kernel where it applies, raising if it
    cannot be built) or ``"torch"`` (never); None takes the process default, ``$ENV_VAR``
    read once on first use (``auto`` when unset). :meth:`applies` is the one rule that decides.
    A failed build is tried once per process and reported in one warning; a default of
    ``torch`` from the environment is reported once too.

    Args:
        name: the extension's module name; source: its ``.cpp`` file; prefix: the cache
            sub-folder; env_var: the variable of the default; label: what the kernel is, for
            messages (e.g. "Riccati kernel"); fallback: what runs instead (e.g. "solve_dare
            runs the pure-torch solver"); owner: the warning's prefix; error: the exception
            class for a bad choice; headers: the files the build depends on besides the
            source (they key the cache; their folders are on the include path): the headers
            it includes, and the sources of operators it calls by schema; requires: kernels
            whose operators this one calls (loaded first; one whose build failed fails it);
            python_module: the library defines a pybind11 module too (:attr:`module`).
    """

    def __init__(self, name: str, source: Path, prefix: str, env_var: str, label: str,
                 fallback: str, owner: str, error: type[Exception],
                 headers: tuple[Path, ...] = (), requires: tuple[CompiledKernel, ...] = (),
                 python_module: bool = False):
        self.name, self.source, self.prefix, self.env_var = name, source, prefix, env_var
        self.label, self.fallback, self.owner, self.error = label, fallback, owner, error
        self.headers, self.requires = tuple(headers), tuple(requires)
        self.python_module = python_module
        self.state: dict[str, object] = {"loaded": False, "error": None, "warned": set(),
                                         "default": None}
        self.module = None  # the library's pybind11 module once loaded, with python_module

    def cache_dir(self) -> Path:
        """The build folder for this torch, Python and kernel source."""
        return cache_dir(self.source, self.prefix, self.headers)

    def load(self, verbose: bool = False) -> None:
        """Build (first time) and load the kernel (and those it requires) into this process;
        raise if that fails."""
        if self.state["loaded"]:
            return
        for kernel in self.requires:
            if kernel.state["error"] is not None:  # its build failed once: not again
                raise kernel.state["error"]
            kernel.load(verbose)
        self.module = build_and_load(self.name, self.source, self.cache_dir(), verbose,
                                     self.headers, self.python_module)
        self.state["loaded"] = True

    def read_default(self) -> str:
        """``$ENV_VAR`` checked (``auto`` when unset or empty); a bad value raises naming it."""
        raw = os.environ.get(self.env_var, "auto")
        value = raw.strip().lower() or "auto"
        if value not in CHOICES:
            raise self.error(f"{self.env_var} must be one of {', '.join(CHOICES)}, got {raw!r}")
        return value

    def default(self) -> str:
        """The process default: :meth:`read_default` on first use, then kept."""
        if self.state["default"] is None:
            self.state["default"] = self.read_default()
        return self.state["default"]

    def load_default(self) -> str:
        """Read ``$ENV_VAR`` now and make it the process default (a program's start-up)."""
        self.state["default"] = self.read_default()
        return self.state["default"]

    @contextlib.contextmanager
    def default_set_to(self, choice: str):
        """The process default is ``choice`` inside the block and what it was after."""
        before = self.state["default"], self.state.get("default_set")
        self.state["default"], self.state["default_set"] = self.choice(choice), True
        try:
            yield
        finally:
            self.state["default"], self.state["default_set"] = before

    def choice(self, kernel: str | None) -> str:
        """``kernel`` checked, or the process default where it is None."""
        if kernel is None:
            return self.default()
        if kernel not in CHOICES:
            raise self.error(f"kernel: expected one of {', '.join(CHOICES)}, got {kernel!r}")
        return kernel

    def in_use(self, kernel: str | None = None) -> str:
        """``"cpp"`` or ``"torch"``: the path ``kernel`` (or the process default) takes for the
        float64 CPU operands the kernel handles (``auto`` is ``cpp`` where the build loads).
        A run records it, since the two paths agree only to round-off."""
        return "cpp" if self.applies(kernel, torch.ones(1, dtype=torch.float64)) else "torch"

    def applies(self, kernel: str | None, *operands: torch.Tensor, fits: bool = True,
                float64: bool = True, gradients: bool = False) -> bool:
        """Whether the compiled kernel runs for ``operands``: the one rule of every caller.

        It runs where ``fits`` (the caller's own limits: sizes, structure), every operand is a
        non-empty CPU tensor, of float64 unless the kernel casts (``float64=False``), none
        needing a gradient unless the caller differentiates around the kernel
        (``gradients=True``), the choice (``kernel``, or the default) is not ``torch``, and
        the kernel is built (tried once; with ``cpp`` a failed build raises).
        """
        choice = self.choice(kernel)
        if not fits:
            return False
        grad_matters = not gradients and torch.is_grad_enabled()
        for t in operands:  # a plain loop: this runs on every small solve (~1 us a generator)
            if not t.is_cpu or t.numel() == 0 or (float64 and t.dtype is not torch.float64) \
                    or (grad_matters and t.requires_grad):
                return False
        if choice == "torch":
            if kernel is None and not self.state.get("default_set"):  # the environment chose
                self._warn_once("env", f"{self.owner}: {self.env_var}=torch, {self.fallback}")
            return False
        if not self.state["loaded"] and self.state["error"] is None:
            try:
                self.load()
            except Exception as exc:  # no compiler, no ninja, a read-only cache: fall back
                self.state["error"] = exc
        error = self.state["error"]
        if error is not None:
            if choice == "cpp":
                asked = f"{self.env_var}=cpp" if kernel is None else "kernel='cpp'"
                first = (str(error).strip().splitlines() or [type(error).__name__])[0]
                raise KernelUnavailable(f"{asked} but the {self.label} could not be built: "
                                        f"{first[:300]}; use auto or torch") from None
            first = str(error).strip().splitlines() or [type(error).__name__]
            self._warn_once("build", f"{self.owner}: compiled {self.label} unavailable "
                                     f"({first[0][:200]}); {self.fallback}")
            return False
        return True

    def _warn_once(self, key: str, message: str) -> None:
        warn_once(self.state["warned"], key, message, stacklevel=4)
