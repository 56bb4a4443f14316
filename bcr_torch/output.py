"""An experiment's output folder: one writer at a time, files that are whole or absent.

* :class:`FolderLock` makes a process the folder's only writer (a lock file created with
  ``O_EXCL`` holding the owner's pid and host; a lock left by a dead process is taken over).
* :func:`atomic_path` and the writers built on it write to a temporary name in the same folder
  and rename (``os.replace`` is atomic on POSIX), so a kill mid-write leaves the old file or
  none, never half of one.
* :func:`load_trace` verifies a trace (every field present, CRCs of the zip members, the
  expected shapes) so a broken file is reported and recomputed, never half-used.

Hand-written: the standard library has the primitives (``os.open(O_EXCL)``, ``os.replace``)
but no lock with stale-pid recovery; a third-party lock package would add a dependency for
forty lines.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import socket
import zipfile
from pathlib import Path

import numpy as np
import torch

from bcr_torch.errors import InputError, OutputError

__all__ = ["FolderBusy", "FolderLock", "TraceBroken", "atomic_path", "clean_temporaries",
           "load_trace", "make_folder", "save_trace", "write_json"]

LOCK_NAME = ".bcr.lock"
_TMP_MARK = ".tmp-"  # temporary files are ".tmp-<pid>-<name>"; leftovers are removed on start


class FolderBusy(InputError):
    """Another live process holds the folder's lock."""


class TraceBroken(Exception):
    """A trace file exists but is incomplete or corrupt; the message says how."""


def make_folder(folder: str | Path) -> Path:
    """Create ``folder`` (and parents) or raise :class:`OutputError` in one line."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"--out {str(folder)!r} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OutputError(f"cannot create --out folder {str(folder)!r}: "
                          f"{error.strerror or error}") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"--out folder {str(folder)!r} is not writable")
    return folder


class FolderLock:
    """Exclusive lock on an output folder for the lifetime of a ``with`` block.

    The lock file ``.bcr.lock`` is created atomically (``O_CREAT | O_EXCL``) with
    ``pid host`` inside. A second process raises :class:`FolderBusy` naming the holder. A lock
    whose pid is dead on this host is stale (the holder was killed) and is taken over. A lock
    from another host is never assumed stale. Re-entrant within one process.
    """

    _held: dict[Path, int] = {}  # folder -> depth, for nested use in one process

    def __init__(self, folder: str | Path):
        self.folder = Path(folder).resolve()
        self.path = self.folder / LOCK_NAME

    def __enter__(self) -> FolderLock:
        if self._held.get(self.folder):
            self._held[self.folder] += 1
            return self
        for _ in range(3):  # a stale lock removed by us or by a racing process: try again
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                if holder is None or not self._stale(holder):
                    who = f"pid {holder[0]} on {holder[1]}" if holder else "another process"
                    raise FolderBusy(f"--out {str(self.folder)!r} is in use by {who} (lock "
                                     f"file {self.path.name}); wait for it or use another "
                                     "--out") from None
                with contextlib.suppress(FileNotFoundError):
                    self.path.unlink()
                continue
            except OSError as error:
                raise OutputError(f"cannot lock --out folder {str(self.folder)!r}: "
                                  f"{error.strerror or error}") from None
            with os.fdopen(fd, "w") as handle:
                handle.write(f"{os.getpid()} {socket.gethostname()}\n")
            self._held[self.folder] = 1
            return self
        raise FolderBusy(f"--out {str(self.folder)!r}: could not take its lock")

    def __exit__(self, *exc) -> None:
        self._held[self.folder] -= 1
        if self._held[self.folder] == 0:
            del self._held[self.folder]
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()

    def _holder(self) -> tuple[int, str] | None:
        try:
            pid, host = self.path.read_text().split()
            return int(pid), host
        except (OSError, ValueError):
            return None  # being written this instant, or garbage: not provably stale

    @staticmethod
    def _stale(holder: tuple[int, str]) -> bool:
        pid, host = holder
        if host != socket.gethostname():
            return False
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            return False  # alive, owned by someone else
        return False


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path`` (same suffix); on success rename it to ``path``.

    On any error the temporary file is removed and ``path`` is untouched; an ``OSError``
    (full disk, permissions) becomes an :class:`OutputError` naming the file.
    """
    path = Path(path)
    tmp = path.with_name(f"{_TMP_MARK}{os.getpid()}-{path.name}")
    try:
        yield tmp
        with open(tmp, "rb+") as handle:  # data on disk before the rename makes it visible
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except OSError as error:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise OutputError(f"cannot write {path}: {error.strerror or error}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_json(path: str | Path, data, strict: bool = True) -> None:
    """JSON written atomically; ``strict`` refuses NaN and inf (results for every parser),
    else they are written as Python's ``json`` reads them back (a config's infinite bounds)."""
    text = json.dumps(data, indent=2, allow_nan=not strict)
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def clean_temporaries(folder: str | Path) -> None:
    """Remove temporary files a killed writer left (call while holding the folder's lock)."""
    for leftover in Path(folder).glob(f"{_TMP_MARK}*"):
        with contextlib.suppress(OSError):
            leftover.unlink()


def save_trace(trace, path: str | Path) -> None:
    """A :class:`~bcr_torch.simulate.Trace` as a compressed ``.npz``, written atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, **{k: v.numpy() for k, v in trace.as_dict().items()})


def load_trace(path: str | Path, steps: int | None = None, runs: int | None = None):
    """Read and verify a trace written by :func:`save_trace`.

    Args:
        steps, runs: the shape the trace must have (T steps, B runs); None skips the check.

    Raises:
        TraceBroken: the file is truncated, corrupt (a CRC mismatch), lacks a field or has
            the wrong shape.
    """
    from bcr_torch.simulate import Trace

    names = {f.name for f in dataclasses.fields(Trace)}
    try:
        with np.load(path) as data:  # reading every member checks its CRC
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as error:
        raise TraceBroken(f"unreadable ({type(error).__name__}: {error})") from None
    except Exception as error:  # zlib.error and friends from a damaged member
        raise TraceBroken(f"corrupt ({type(error).__name__}: {error})") from None
    if set(arrays) != names:
        missing = sorted(names - set(arrays))
        raise TraceBroken(f"fields missing: {', '.join(missing) or 'none'}; "
                          f"unknown: {', '.join(sorted(set(arrays) - names)) or 'none'}")
    if steps is not None and arrays["cost"].shape[0] != steps:
        raise TraceBroken(f"holds {arrays['cost'].shape[0]} steps, expected {steps}")
    if runs is not None and arrays["diverged"].shape != (runs,):
        raise TraceBroken(f"holds {arrays['diverged'].shape} runs, expected {runs}")
    return Trace(**{k: torch.from_numpy(v) for k, v in arrays.items()})
