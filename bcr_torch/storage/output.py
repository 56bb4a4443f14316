"""An experiment's output folder: one writer at a time, files that are whole or absent.

* :class:`FolderLock` makes a process the folder's only writer (``fcntl.flock`` on a lock
  file holding the owner's pid and host; the kernel releases it when the owner dies).
* :func:`atomic_path` and the writers built on it write to a temporary name in the same folder
  and rename (``os.replace`` is atomic on POSIX), so a kill mid-write leaves the old file or
  none, never half of one.

Hand-written: the standard library has the primitives (``fcntl.flock``, ``os.replace``); a
third-party lock package would add a dependency for thirty lines.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import re
import socket
from pathlib import Path

from bcr_torch.errors import InputError, OutputError

__all__ = ["FolderBusy", "FolderLock", "TMP_MARK", "atomic_path", "clean_temporaries",
           "is_bcr_folder", "is_temporary", "make_folder", "no_link", "write_bytes",
           "write_json", "write_text"]

LOCK_NAME = ".bcr.lock"
# Temporary files are ".bcr-tmp-<pid>-<name>": a prefix of the library's own, so the clean-up
# of a killed writer's leftovers never takes a user's ".tmp-notes" with it.
TMP_MARK = ".bcr-tmp-"
# Earlier versions wrote ".tmp-<pid>-<name>": still recognised (pid digits and a dash), so a
# folder they left is cleaned as before, while a user's ".tmp-notes" is not.
_LEGACY_TMP = re.compile(r"\.tmp-\d+-")
# What marks a folder as the library's: its lock file (kept for good once made) or, for one
# written before the lock existed, a run's or a sweep's own files.
_OURS = (LOCK_NAME, "bcr-manifest.json", "sweep.json")


class FolderBusy(InputError):
    """Another live process holds the folder's lock."""


def make_folder(folder: str | Path) -> Path:
    """Create ``folder`` (and parents) or raise :class:`OutputError` in one line. An existing
    ``folder`` must be empty or the library's own (:func:`is_bcr_folder`): a run writes,
    renames and removes files there, never among someone else's (``--out /``, a home
    folder). Neither it nor any folder above it up to an existing one may be a link."""
    folder = Path(folder)
    try:
        if folder.is_symlink():
            raise OutputError(f"--out {str(folder)!r} is a symbolic link; give the folder it "
                              "points to, or another one")
        if folder.exists() and not folder.is_dir():
            raise OutputError(f"--out {str(folder)!r} is a file, not a folder")
        if folder.is_dir() and not is_bcr_folder(folder) and any(folder.iterdir()):
            raise OutputError(f"--out {str(folder)!r} holds files that are not a bcr run's; "
                              "give an empty or new folder (or one a bcr command wrote)")
        folder.mkdir(parents=True, exist_ok=True)
    except OutputError:  # already one line naming the folder (an OSError itself)
        raise
    except OSError as error:
        raise OutputError(f"cannot create --out folder {str(folder)!r}: "
                          f"{error.strerror or error}") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"--out folder {str(folder)!r} is not writable")
    return folder


def is_bcr_folder(folder: str | Path) -> bool:
    """Whether ``folder`` is one a bcr command wrote (its lock file, a run's manifest or a
    sweep's plan is there)."""
    return any(os.path.lexists(Path(folder) / name) for name in _OURS)


def no_link(path: str | Path, what: str) -> Path:
    """``path`` itself, after checking that it is not a symbolic link (lstat: the link, not
    its target); :class:`OutputError` naming ``what`` otherwise. For the folders a run
    creates under its ``--out`` (checkpoints, cells): one placed there as a link would have
    the run write into, and delete files of, the place it points to."""
    path = Path(path)
    if path.is_symlink():
        raise OutputError(f"{what} {str(path)!r} is a symbolic link, not a folder of this run; "
                          "remove the link and run the same command again")
    return path


class FolderLock:
    """Exclusive lock on an output folder for the lifetime of a ``with`` block.

    ``fcntl.flock`` on the lock file ``.bcr.lock``: the kernel releases it when its holder
    exits, however it exits (kill -9 included), so a lock is never stale and two processes
    can never both hold it. The holder writes ``pid host`` into the file so a second process
    can raise :class:`FolderBusy` naming it. Re-entrant within one process.
    """

    _held: dict[Path, list] = {}  # folder -> [depth, fd], for nested use in one process

    def __init__(self, folder: str | Path):
        self.folder = Path(folder).resolve()
        self.path = self.folder / LOCK_NAME

    def __enter__(self) -> FolderLock:
        held = self._held.get(self.folder)
        if held:
            held[0] += 1
            return self
        if self.path.is_symlink():  # opening it would empty whatever file it points to
            raise OutputError(f"cannot lock --out folder {str(self.folder)!r}: its lock file "
                              f"{LOCK_NAME} is a symbolic link; remove it")
        try:  # O_NOFOLLOW: a link placed after the check is refused too, never followed
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as error:
            raise OutputError(f"cannot lock --out folder {str(self.folder)!r}: "
                              f"{error.strerror or error}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = self._holder()
            os.close(fd)
            who = f"pid {holder[0]} on {holder[1]}" if holder else "another process"
            raise FolderBusy(f"--out {str(self.folder)!r} is in use by {who} (lock file "
                             f"{self.path.name}); wait for it or use another --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
        self._held[self.folder] = [1, fd]
        return self

    def __exit__(self, *exc) -> None:
        held = self._held[self.folder]
        held[0] -= 1
        if held[0] == 0:
            del self._held[self.folder]
            # The file stays (unlinking a locked file lets a newcomer lock a fresh inode
            # while a waiter holds the old one); emptied, it names no holder.
            with contextlib.suppress(OSError):
                os.ftruncate(held[1], 0)
            os.close(held[1])  # releases the flock

    def _holder(self) -> tuple[int, str] | None:
        try:
            pid, host = self.path.read_text().split()
            return int(pid), host
        except (OSError, ValueError):
            return None  # being written this instant


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path`` (same suffix); on success rename it to ``path``.

    On any error the temporary file is removed and ``path`` is untouched; an ``OSError``
    (full disk, permissions) becomes an :class:`OutputError` naming the file.
    """
    path = Path(path)
    tmp = path.with_name(f"{TMP_MARK}{os.getpid()}-{path.name}")
    try:
        if tmp.is_symlink():  # writing through it would write outside the folder
            tmp.unlink()
        yield tmp
        with open(tmp, "rb+") as handle:  # data on disk before the rename makes it visible
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except OutputError:  # already one line naming the file (an OSError itself)
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    except OSError as error:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise OutputError(f"cannot write {path}: {error.strerror or error}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_text(path: str | Path, text: str) -> None:
    """``text`` written atomically (:func:`atomic_path`): the file is whole or absent."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes(path: str | Path, data: bytes) -> None:
    """``data`` written atomically (:func:`atomic_path`): the file is whole or absent."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def finite_or_none(value):
    """``value`` with every NaN and infinite float (in dicts, lists and tuples) made None:
    strict JSON that every parser reads."""
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | Path, data, strict: bool = True) -> None:
    """JSON written atomically; ``strict`` refuses NaN and inf (results for every parser),
    else they are written as Python's ``json`` reads them back (a config's infinite bounds)."""
    write_text(path, json.dumps(data, indent=2, allow_nan=not strict))


def is_temporary(name: str) -> bool:
    """Whether a file name is one of the library's temporaries (this version's or earlier)."""
    return name.startswith(TMP_MARK) or _LEGACY_TMP.match(name) is not None


def clean_temporaries(folder: str | Path) -> None:
    """Remove temporary files a killed writer left (call while holding the folder's lock)."""
    for leftover in Path(folder).iterdir():
        if is_temporary(leftover.name):
            with contextlib.suppress(OSError):
                leftover.unlink()
