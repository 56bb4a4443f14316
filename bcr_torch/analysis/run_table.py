"""``runs.csv``: one row per controller and run of a run folder, and :func:`load_runs` to read
it (or every cell's of a sweep or suite folder) as a table.

The per-run numbers are the ones ``results.json`` summarises, before any run is left out, so
a pandas user can group, pair and plot them freely.
"""

from __future__ import annotations

import csv
import io
import math
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from bcr_torch.errors import InputError

if TYPE_CHECKING:
    from bcr_torch.storage.trace import Trace

__all__ = ["RUN_COLUMNS", "SWINGUP_COLUMNS", "gain_error_ratio", "load_runs", "pool_runs",
           "read_runs_csv", "run_columns", "run_scores", "runs_table", "swingup_runs_table"]

RUN_COLUMNS = ("controller", "run", "regret", "regret_vs_oracle", "expected_regret",
               "gain_error", "cost", "max_state_norm", "diverged", "excluded")
# The per-run numbers (empty where undefined); the last two columns are 0/1 flags.
METRIC_COLUMNS = RUN_COLUMNS[2:-2]
# A swing-up folder's runs.csv: per run whether it swung up and stayed, when (seconds to the
# step it was upright from; empty if never), the episode's total cost, and its failure flags.
SWINGUP_COLUMNS = ("controller", "run", "success", "time_to_success", "total_cost",
                   "diverged", "off_track")
FLAG_COLUMNS = ("diverged", "excluded", "success", "off_track")
_NUMBER_COLUMNS = (*METRIC_COLUMNS, "time_to_success", "total_cost")


def run_columns(traces: dict[str, Trace], window: int, optimal_cost: torch.Tensor | None,
                reference_ok: torch.Tensor) -> dict[str, dict[str, np.ndarray]]:
    """The numbers of ``runs.csv`` as ``{controller: {column: (R,) array}}``: NaN where a
    metric is undefined (no J*, no oracle, a run the controller lost or whose L* failed);
    ``diverged`` flags a run the controller lost; ``excluded`` a run no controller can be
    compared on (the reference gain L* failed, or the oracle diverged), the same for every
    controller: the scoring leaves it out of every pairing."""
    oracle = traces.get("oracle")
    excluded = ~reference_ok
    if oracle is not None:
        excluded = excluded | oracle.diverged
    table = {}
    for key, trace in traces.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            columns = {"gain_error": trace.gain_error[-window:].nanmean(0),
                       "cost": trace.cost[-window:].nanmean(0),
                       "max_state_norm": trace.max_state_norm}
        lost = trace.diverged | ~reference_ok
        if optimal_cost is not None:
            columns["regret"] = (trace.cost - optimal_cost).sum(0)
            stable = torch.isfinite(trace.expected_cost)
            expected = torch.where(stable, trace.expected_cost - optimal_cost, 0.0).sum(0)
            columns["expected_regret"] = torch.where(stable.any(0), expected, torch.nan)
        if oracle is not None:
            columns["regret_vs_oracle"] = torch.where(
                oracle.diverged, torch.nan, (trace.cost - oracle.cost).sum(0))
        runs = trace.cost.shape[1]
        entry = {"run": np.arange(runs, dtype=float)}
        for name in METRIC_COLUMNS:
            value = columns.get(name)
            value = (np.full(runs, math.nan) if value is None
                     else value.detach().to(torch.float64).numpy().copy())
            value[~np.isfinite(value) | lost.numpy()] = math.nan
            entry[name] = value
        entry["diverged"] = trace.diverged.numpy().astype(float)
        entry["excluded"] = excluded.numpy().astype(float)
        table[key] = entry
    return table


def runs_table(columns: dict[str, dict[str, np.ndarray]]) -> str:
    """``runs.csv``: one row per controller and run, the numbers of :func:`run_columns`
    (before any run is left out), empty where undefined."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(RUN_COLUMNS)
    for key, entry in columns.items():
        for run in range(len(entry["run"])):
            row = [key, run]
            for name in METRIC_COLUMNS:
                value = float(entry[name][run])
                row.append("" if math.isnan(value) else repr(value))
            row += [int(entry["diverged"][run]), int(entry["excluded"][run])]
            writer.writerow(row)
    return buffer.getvalue()


def swingup_runs_table(results: dict, dt: float) -> str:
    """``runs.csv`` of a swing-up folder from ``{controller: SwingUpResult}`` and the plant's
    step ``dt`` (:data:`SWINGUP_COLUMNS`)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(SWINGUP_COLUMNS)
    for key, result in results.items():
        success = result.success
        total = result.cost.to(torch.float64).sum(0)
        for run in range(success.numel()):
            up = bool(success[run])
            seconds = (int(result.success_step[run]) + 1) * dt if up else math.nan
            cost = float(total[run])
            writer.writerow([key, run, int(up), "" if math.isnan(seconds) else repr(seconds),
                             repr(cost) if math.isfinite(cost) else "",
                             int(result.diverged[run]), int(result.off_track[run])])
    return buffer.getvalue()


def _cell_settings(folder: Path) -> dict[str, dict[str, str]]:
    """Cell id -> its settings and seed, from a sweep or suite folder's ``sweep.json``."""
    import json

    plan = json.loads((folder / "sweep.json").read_text())
    return {c["id"]: {**{k: v for k, v in c["settings"]}, "seed": c["seed"]}
            for c in plan["cells"]}


def load_runs(folder: str | Path):
    """The per-run table of a run folder (its ``runs.csv``), or of every finished cell of a
    sweep or suite folder (with the cell's settings, seed and id as extra columns). A
    swing-up folder's table has :data:`SWINGUP_COLUMNS` (success, time to success, total
    cost) instead of the LQ ones.

    Returns:
        a ``pandas.DataFrame`` when pandas is installed (``pip install 'bcr-torch[pandas]'``),
        else a dict of column name -> numpy array. Undefined numbers are NaN; ``diverged`` is
        0 or 1.

    Raises:
        InputError: the folder holds no ``runs.csv`` (not a run, or not finished).
    """
    folder = Path(folder)
    if (folder / "sweep.json").is_file():
        settings = _cell_settings(folder)
        sources = [(folder / "cells" / cid / "runs.csv", extra | {"cell": cid})
                   for cid, extra in settings.items()]
        sources = [(path, extra) for path, extra in sources if path.is_file()]
    else:
        sources = [(folder / "runs.csv", {})] if (folder / "runs.csv").is_file() else []
    if not sources:
        raise InputError(f"{folder} holds no runs.csv (a finished bcr run, sweep or suite "
                         "folder has one per run folder)")
    columns: dict[str, list] = {}
    single = not (folder / "sweep.json").is_file()
    for path, extra in sources:
        if single:
            check_run_folder(path.parent, "runs.csv")
        else:  # a sweep's cell being rerun (or one whose files changed) is left out, as the
            # sweep's own aggregate leaves it out; the rerun puts it back
            from bcr_torch.storage.manifest import manifest_problem

            problem = manifest_problem(path.parent, required=("runs.csv",))
            if problem:
                warnings.warn(f"{path.parent} {problem}; its runs are left out", stacklevel=2)
                continue
        rows = _read_rows(path)
        for row in rows:
            for key, value in {**row, **extra}.items():
                columns.setdefault(key, []).append(value)
    try:
        table = {key: _typed(key, values) for key, values in columns.items()}
    except (TypeError, ValueError) as error:  # _read_rows checked each file; a mixed table
        raise InputError(f"{folder}: its runs.csv files do not fit together ({error})") \
            from None
    try:
        import pandas
    except ImportError:
        return table
    return pandas.DataFrame(table)


def check_run_folder(folder: Path, needed: str) -> None:
    """Raise :class:`InputError` naming the file where ``folder``'s result files are not the
    ones its run wrote (:func:`~bcr_torch.storage.manifest.manifest_problem`): a reader cannot
    recompute the run, so it refuses the folder rather than return edited numbers."""
    from bcr_torch.storage.manifest import manifest_problem

    problem = manifest_problem(folder, required=(needed,))
    if problem:
        raise InputError(f"{folder} {problem}; run the same `bcr run` (or sweep, suite) again "
                         "to recompute it")


def _read_rows(path: Path) -> list[dict]:
    """The rows of one ``runs.csv``, each checked: a file cut short, binary garbage or a
    non-number in a number column is an :class:`InputError` naming the file and line."""
    try:
        with open(path, newline="", encoding="utf-8") as handle:
            rows = list(csv.DictReader(handle))
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise InputError(f"{path} is not a readable runs.csv ({type(error).__name__})") \
            from None
    for line, row in enumerate(rows, start=2):
        if None in row or None in row.values():
            raise InputError(f"{path}, line {line}: expected {len(row) - (None in row)} "
                             "columns (the file is cut short or malformed)")
        for key, value in row.items():
            try:
                _typed(key, [value])
            except (TypeError, ValueError):
                raise InputError(f"{path}, line {line}: column {key!r} expected a number, "
                                 f"got {value!r}") from None
    return rows


def _typed(key: str, values: list) -> np.ndarray:
    if key in ("run", "seed", *FLAG_COLUMNS):
        return np.asarray([int(v) for v in values])
    if key in _NUMBER_COLUMNS:
        return np.asarray([float(v) if v != "" else math.nan for v in values])
    return np.asarray([str(v) for v in values])


def read_runs_csv(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """One ``runs.csv`` as ``{controller: {column: (R,) array}}`` (NaN where empty). A file
    written before the ``excluded`` column existed gets it from the oracle's rows (a run the
    oracle lost cannot be compared), or all zeros without an oracle."""
    table: dict[str, dict[str, list]] = {}
    for row in _read_rows(Path(path)):
        entry = table.setdefault(row.get("controller", ""), {})
        for key, value in row.items():
            if key != "controller":
                entry.setdefault(key, []).append(float(value) if value not in ("", None)
                                                 else math.nan)
    runs = {k: {c: np.asarray(v) for c, v in cols.items()} for k, cols in table.items()}
    if runs and not all("excluded" in cols for cols in runs.values()):
        oracle = runs.get("oracle")
        for cols in runs.values():
            size = len(cols["run"])
            cols["excluded"] = (oracle["diverged"].copy() if oracle is not None
                                and len(oracle["run"]) == size else np.zeros(size))
    return runs


def pool_runs(paths) -> dict[str, dict[str, np.ndarray]]:
    """Several ``runs.csv`` files (one per seed of a setting) pooled: ``{controller: {column:
    (sum R,) array}}``, the files' runs one after another, so run i of every controller is the
    same (seed, run): the pairing survives."""
    pooled: dict[str, dict[str, list]] = {}
    for path in paths:
        for key, columns in read_runs_csv(path).items():
            entry = pooled.setdefault(key, {})
            for column, values in columns.items():
                entry.setdefault(column, []).append(values)
    return {k: {c: np.concatenate(v) for c, v in cols.items()} for k, cols in pooled.items()}


def run_scores(columns: dict[str, np.ndarray], metric: str = "regret_vs_oracle") -> np.ndarray:
    """``metric`` of one controller's runs.csv columns as scores (+inf where it diverged, NaN
    where the run is excluded): see :func:`bcr_torch.analysis.scoring.as_scores`."""
    from bcr_torch.analysis.scoring import as_scores

    excluded = columns.get("excluded")
    return as_scores(columns[metric], columns["diverged"] > 0,
                     None if excluded is None else excluded > 0)


def gain_error_ratio(columns: dict[str, dict[str, np.ndarray]]) -> dict | None:
    """The paper's comparison: the baseline's (``ce``, else ``pi``) per-run gain error over
    ``bcr``'s, the ratio of means and of medians, each with its paired bootstrap 95% interval
    (:func:`bcr_torch.analysis.scoring.compare`): ``{"baseline", "mean": {...}, "median":
    {...}}``, or None without both controllers. A run a controller lost has error +inf."""
    from bcr_torch.analysis.scoring import compare

    base = "ce" if "ce" in columns else "pi" if "pi" in columns else None
    if base is None or "bcr" not in columns:
        return None
    ratios = compare(run_scores(columns[base], "gain_error"),
                     run_scores(columns["bcr"], "gain_error"))
    return {"baseline": base, **{name: r.as_dict() for name, r in ratios.items()}}
