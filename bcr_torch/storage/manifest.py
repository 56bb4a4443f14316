"""A run folder's manifest: the SHA-256 of every file that carries its results.

A finished run (``bcr run --out``, a sweep's or a suite's cell) writes ``bcr-manifest.json``
last, atomically, listing ``config.json``, ``results.json``, ``runs.csv`` and each
``trace_*.npz`` with its size and SHA-256. Whoever reads the folder's numbers later checks
them against it first (:func:`manifest_problem`): a file deleted, truncated or edited since
(a hand-set ``regret_vs_oracle = 999``, a ``J_star`` changed in ``results.json``) is a
problem named in one line, never data. The sweep and the suite recompute such a cell;
``load_runs`` and ``bcr plot`` refuse it. Hashing is ``hashlib``'s, the standard library's.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from bcr_torch.storage.output import write_json

__all__ = ["MANIFEST_NAME", "forget_results", "manifest_changed", "manifest_problem",
           "result_files", "write_manifest"]

MANIFEST_NAME = "bcr-manifest.json"
_FORMAT = 1


def result_files(folder: Path) -> list[str]:
    """The names of ``folder``'s files that carry its results, in a fixed order."""
    names = [n for n in ("config.json", "results.json", "runs.csv") if (folder / n).is_file()]
    return names + sorted(p.name for pattern in ("trace_*.npz", "episodes_*.npz")
                          for p in folder.glob(pattern) if p.is_file())


def _digest(path: Path) -> str:
    sha = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            sha.update(block)
    return sha.hexdigest()


def write_manifest(folder: str | Path) -> None:
    """Write ``folder``'s manifest of its result files (call last, holding its lock)."""
    folder = Path(folder)
    files = {name: {"bytes": (folder / name).stat().st_size, "sha256": _digest(folder / name)}
             for name in result_files(folder)}
    write_json(folder / MANIFEST_NAME, {"format": _FORMAT, "files": files})


def manifest_changed(folder: str | Path) -> str | None:
    """The problem where ``folder`` has a manifest and a result file no longer matches it (or
    the manifest itself is unreadable), else None: the case in which nothing of the folder
    may be reused, its traces included (they verify themselves against damage only)."""
    folder = Path(folder)
    if not os.path.lexists(folder / MANIFEST_NAME):
        return None
    return manifest_problem(folder)


def forget_results(folder: str | Path) -> None:
    """Delete ``folder``'s result files that its manifest cannot vouch for (the ones
    :func:`result_files` names, the manifest, never anything else; ``config.json`` stays), so
    that its run is recomputed from its config. The caller holds the folder's lock."""
    folder = Path(folder)
    for name in [*result_files(folder), MANIFEST_NAME]:
        if name != "config.json":
            (folder / name).unlink(missing_ok=True)


def manifest_problem(folder: str | Path, required: tuple[str, ...] = ()) -> str | None:
    """What is wrong with ``folder``'s result files against its manifest, in a few words, or
    None when every listed file is there with its size and SHA-256 and every name in
    ``required`` is listed. A missing manifest is a problem too (the folder was written
    before manifests, or its run never finished)."""
    folder = Path(folder)
    path = folder / MANIFEST_NAME
    if path.is_symlink() or not path.is_file():
        return f"has no {MANIFEST_NAME} (not finished, or written by an older version)"
    try:
        manifest = json.loads(path.read_text())
        files = manifest["files"]
        if not isinstance(files, dict):
            raise TypeError
    except (OSError, ValueError, KeyError, TypeError):
        return f"has an unreadable {MANIFEST_NAME}"
    for name in required:
        if name not in files:
            return f"{MANIFEST_NAME} does not list {name}"
    for name, entry in files.items():
        target = folder / name
        if "/" in name or name.startswith(".") or target.is_symlink() or not target.is_file():
            return f"lacks {name}, which {MANIFEST_NAME} lists"
        try:
            size, digest = int(entry["bytes"]), str(entry["sha256"])
        except (KeyError, TypeError, ValueError):
            return f"has an unreadable {MANIFEST_NAME}"
        if target.stat().st_size != size or _digest(target) != digest:
            return f"{name} changed since it was written (its SHA-256 differs from " \
                   f"{MANIFEST_NAME})"
    return None
