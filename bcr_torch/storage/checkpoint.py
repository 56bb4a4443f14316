"""Checkpoints of a running simulation that do not grow with the run.

A checkpoint folder holds

* ``chunk_A_B.pt``: the trace's per-step records of steps ``[A, B)``, append-only; each save
  writes only the steps since the previous one;
* ``state_T.pt``: everything else at step T (plant state and noise generator, controller and
  filter state, the per-run records); the two newest are kept, so a state file broken by a
  crash or a bad disk falls back to the one before.

Every file is written atomically (:func:`~bcr_torch.storage.output.atomic_path`) and loaded with
``torch.load(weights_only=True)``: plain tensors, numbers and strings only, so a file placed in
the folder cannot run code. A torch file is a zip archive with a CRC-32 of every member, which
``torch.load`` does not check: the CRCs are verified first, so a flipped bit in a state or a
chunk counts as damage (one warning line; the previous state is used), never as data.
"""

from __future__ import annotations

import contextlib
import re
import warnings
import zipfile
from pathlib import Path

import torch

from bcr_torch.errors import OutputError
from bcr_torch.storage.output import atomic_path, is_temporary, no_link

__all__ = ["CheckpointStore"]

_STATE = re.compile(r"state_(\d+)\.pt$")
_CHUNK = re.compile(r"chunk_(\d+)_(\d+)\.pt$")
_KEEP_STATES = 2


class CheckpointStore:
    """A checkpoint folder (created on the first save).

    Args:
        folder: the folder's path.
        step_fields: names of the trace's per-step records, `(T, ...)` each; chunks hold
            exactly these.
    """

    def __init__(self, folder: str | Path, step_fields: tuple[str, ...]):
        self.folder = no_link(folder, "checkpoint folder")
        self.step_fields = tuple(step_fields)
        self._saved_until = 0

    def exists(self) -> bool:
        return self.folder.is_dir() and any(self._states())

    def save(self, t: int, state: dict, steps: dict[str, torch.Tensor]) -> None:
        """Save the state at step ``t`` and the per-step records since the last save.

        Args:
            t: steps done.
            state: plain data (tensors, numbers, strings; nested dicts, lists, tuples).
            steps: the full per-step records `(T, ...)`; only ``[last save, t)`` is written.
        """
        try:
            no_link(self.folder, "checkpoint folder")  # a link placed while the run ran
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise OutputError(f"cannot create checkpoint folder {self.folder}: "
                              f"{error.strerror or error}") from None
        if t > self._saved_until:
            a, b = self._saved_until, t
            chunk = {k: steps[k][a:b].clone() for k in self.step_fields}
            _save(chunk, self.folder / f"chunk_{a:09d}_{b:09d}.pt")
        _save({"t": t, **state}, self.folder / f"state_{t:09d}.pt")
        self._saved_until = t
        for old in self._states()[:-_KEEP_STATES]:
            old[1].unlink(missing_ok=True)

    def load(self, steps: dict[str, torch.Tensor]) -> dict | None:
        """The newest good state, with its per-step records copied into ``steps``.

        A state file or chunk that does not load (truncated, corrupt, wrong shapes) is
        reported in one warning line and the previous state is tried. Returns None when no
        state is good (the run starts over).
        """
        for t, path in reversed(self._states()):
            try:
                state = _load(path)
                if state.get("t") != t:
                    raise ValueError(f"holds step {state.get('t')!r}, expected {t}")
                self._read_chunks(t, steps)
            except Exception as error:  # any damage: report it, fall back to an older state
                warnings.warn(f"checkpoint {path} is broken ({_reason(error)}); "
                              "falling back to an earlier checkpoint", stacklevel=2)
                path.unlink(missing_ok=True)  # useless now; it must not outlive good saves
                continue
            self._saved_until = t
            # Newer (broken) states and chunks past t belong to saves that failed: drop them.
            for newer, broken in self._states():
                if newer > t:
                    broken.unlink(missing_ok=True)
            for (a, _b), chunk in self._chunks():
                if a >= t:
                    chunk.unlink(missing_ok=True)
            return state
        if self.folder.is_dir() and any(self.folder.iterdir()):
            warnings.warn(f"no checkpoint in {self.folder} is readable; starting over",
                          stacklevel=2)
            self.clear()
        return None

    def clear(self) -> None:
        """Remove the checkpoint's files and folder (after the run's trace is saved)."""
        if no_link(self.folder, "checkpoint folder") and not self.folder.is_dir():
            return
        for path in self.folder.iterdir():  # only our own files; anything else stays
            ours = _STATE.match(path.name) or _CHUNK.match(path.name)
            if ours or is_temporary(path.name):
                with contextlib.suppress(OSError):
                    path.unlink()
        with contextlib.suppress(OSError):
            self.folder.rmdir()  # fails, harmlessly, if a foreign file is left

    def _states(self) -> list[tuple[int, Path]]:
        if not self.folder.is_dir():
            return []
        found = [(int(m.group(1)), p) for p in self.folder.iterdir()
                 if (m := _STATE.match(p.name)) and p.is_file()]
        return sorted(found)

    def _chunks(self) -> list[tuple[tuple[int, int], Path]]:
        found = [((int(m.group(1)), int(m.group(2))), p) for p in self.folder.iterdir()
                 if (m := _CHUNK.match(p.name))]
        return sorted(found)

    def _read_chunks(self, t: int, steps: dict[str, torch.Tensor]) -> None:
        """Copy the chunks covering ``[0, t)`` into ``steps``; raise if any is missing/bad."""
        done = 0
        for (a, b), path in self._chunks():
            if b > t or a != done:
                continue  # a chunk past t, or one that a later chunk already covers
            chunk = _load(path)
            for key in self.step_fields:
                value = chunk[key]
                expected = (b - a, *steps[key].shape[1:])
                if tuple(value.shape) != expected or value.dtype != steps[key].dtype:
                    raise ValueError(f"{path.name}: {key} has shape {tuple(value.shape)}, "
                                     f"expected {expected}")
                steps[key][a:b] = value
            done = b
        if done != t:
            raise ValueError(f"the records of steps {done}-{t} are missing")


def _save(data: dict, path: Path) -> None:
    """``torch.save`` atomically; a failed write (a full disk: torch raises RuntimeError) is
    an OutputError naming the file."""
    with atomic_path(path) as tmp:
        try:
            torch.save(data, tmp)
        except RuntimeError as error:
            first = (str(error).strip().splitlines() or [type(error).__name__])[0]
            raise OutputError(f"cannot write checkpoint {path}: {first[:200]}") from None


def _load(path: Path) -> dict:
    with zipfile.ZipFile(path) as archive:  # torch.load reads past a bad CRC: check them
        damaged = archive.testzip()
    if damaged is not None:
        raise ValueError(f"checksum mismatch in {path.name}")
    data = torch.load(path, weights_only=True)
    if not isinstance(data, dict):
        raise ValueError(f"holds a {type(data).__name__}, not a dict")
    return data


def _reason(error: Exception) -> str:
    text = str(error).splitlines()[0] if str(error) else ""
    return f"{type(error).__name__}: {text[:160]}" if text else type(error).__name__
