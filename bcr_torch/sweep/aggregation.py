"""Sweep results: ``sweep.csv`` (one row per cell and controller) and ``summary.json``.

Both are computed from the cells' own ``results.json`` files, so they can be rebuilt at any
time from the folder alone. ``summary.json`` groups the cells by their grid settings; within a
group every metric gets its mean, median and a 95% Student-t interval of the mean over seeds,
and every pair of controllers the same statistics of their per-seed differences (the same seed
means the same plants and plant noise, so the pairing removes most of the seed-to-seed swing).
Those over-seed numbers show the between-seed spread. The comparison of two controllers is
``ratios``: the paired bootstrap of :func:`~bcr_torch.analysis.scoring.paired_ratio` over
every (seed, run) of the group's cells (``runs.csv``), the ratio of means and of medians with
95% intervals, a run a controller lost counting as infinitely bad and a run no controller can
be compared on (the oracle diverged, L* failed) left out and counted (``excluded_runs``): the
one statistic behind every ratio the library prints.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from bcr_torch.analysis.run_table import pool_runs, run_scores
from bcr_torch.analysis.scoring import compare
from bcr_torch.storage.manifest import manifest_problem
from bcr_torch.storage.output import finite_or_none, write_text

__all__ = ["METRICS", "aggregate", "cell_results_problem", "cell_rows", "seed_stats"]

# Column -> path into a controller's entry of results.json.
METRICS = {
    "gain_error_mean": ("gain_error", "mean"),
    "gain_error_median": ("gain_error", "median"),
    "regret_mean": ("regret", "mean"),
    "regret_vs_oracle_mean": ("regret_vs_oracle", "mean"),
    "cost_mean": ("cost", "mean"),
    "diverged_runs": ("diverged_runs",),
    "failed_solves": ("failed_solves",),
    "success_rate": ("success_rate",),  # swing-up experiments
    "episode_cost_mean": ("cost_mean",),  # swing-up: total cost of an episode
}
# Columns that exist only where the experiment has them (a linear plant, an oracle, a
# swing-up): every one but the diverged runs, which every experiment counts.
OPTIONAL = tuple(name for name in METRICS if name != "diverged_runs")


def _metric(entry: dict, path: tuple[str, ...]):
    for part in path:
        if not isinstance(entry, dict) or part not in entry:
            return None
        entry = entry[part]
    return math.nan if entry is None else entry  # null in results.json is NaN


def cell_results_problem(path: Path, controllers: list[str]) -> str | None:
    """What is wrong with a cell's ``results.json`` (unreadable, not the results of an
    experiment, or missing a planned controller), or None when it can be trusted."""
    try:
        results = json.loads(Path(path).read_text())
    except (OSError, ValueError) as error:
        return f"is unreadable ({type(error).__name__})"
    entries = results.get("controllers") if isinstance(results, dict) else None
    if not isinstance(entries, dict) or not all(isinstance(e, dict) for e in entries.values()):
        return "holds no controller results"
    missing = [key for key in controllers if key not in entries]
    if missing or not entries:
        return f"lacks the planned controller(s) {', '.join(missing) or '(any)'}"
    return None


def cell_rows(out: Path, cells: list[dict]) -> list[dict]:
    """One row per finished cell and controller, in plan order.

    Args:
        out: the sweep folder.
        cells: the plan's cells (``id``, ``seed``, ``settings`` as ``[[key, label], ...]``).

    Returns:
        dicts with ``controller``, ``seed``, each grid key (its label), each metric of
        :data:`METRICS` (``None`` where the experiment lacks it, NaN where it is undefined),
        ``wall_seconds`` (the cell's, shared by its controllers) and ``cell``.
    """
    rows = []
    for cell in cells:
        path = Path(out) / "cells" / cell["id"] / "results.json"
        if not path.exists() or cell_results_problem(path, []) or manifest_problem(path.parent):
            continue  # not finished (a bad file is rerun by the driver)
        results = json.loads(path.read_text())
        for key, entry in results["controllers"].items():
            row = {"controller": key, "seed": cell["seed"]}
            row.update({k: label for k, label in cell["settings"]})
            row.update({name: _metric(entry, p) for name, p in METRICS.items()})
            row["wall_seconds"] = results.get("wall_seconds")
            row["cell"] = cell["id"]
            rows.append(row)
    return rows


def _csv_text(rows: list[dict], keys: list[str]) -> str:
    metrics = [m for m in METRICS
               if m not in OPTIONAL or any(r[m] is not None for r in rows)]
    columns = ["controller", "seed", *keys, *metrics, "wall_seconds", "cell"]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(["" if row[c] is None else _number(row[c]) for c in columns])
    return buffer.getvalue()


def _number(value):
    if isinstance(value, float):
        return "nan" if value != value else repr(value)
    return value


def seed_stats(values) -> dict:
    """Mean, median, sample sd and 95% Student-t interval of the mean of the finite
    ``values`` (one per seed); ``missing`` counts the NaN ones (e.g. every run diverged)."""
    x = np.asarray([v for v in values if v is not None], dtype=float)
    kept = x[np.isfinite(x)]
    n = int(kept.size)
    result = {"n": n, "missing": int(x.size - n), "mean": None, "median": None, "sd": None,
              "ci95": None}
    if n:
        result["mean"] = float(kept.mean())
        result["median"] = float(np.median(kept))
    if n > 1:
        sd = float(kept.std(ddof=1))
        from scipy import stats  # on first use: scipy.stats is slow to import

        half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
        result["sd"] = sd
        result["ci95"] = [result["mean"] - half, result["mean"] + half]
    return result


def _group(rows: list[dict], controllers: list[str], metrics: list[str]) -> dict:
    by_key = {key: {r["seed"]: r for r in rows if r["controller"] == key} for key in controllers}
    out = {"seeds": sorted({r["seed"] for r in rows}), "controllers": {}, "paired": {}}
    for key in controllers:
        out["controllers"][key] = {m: seed_stats([r[m] for r in by_key[key].values()])
                                   for m in metrics}
    for i, a in enumerate(controllers):
        for b in controllers[i + 1:]:
            seeds = sorted(set(by_key[a]) & set(by_key[b]))
            pair = {}
            for m in metrics:
                d = [_nan(by_key[a][s][m]) - _nan(by_key[b][s][m]) for s in seeds]
                pair[m] = seed_stats(d)
                finite = [v for v in d if math.isfinite(v)]
                pair[m]["share_first_lower"] = (sum(v < 0 for v in finite) / len(finite)
                                                if finite else None)
            out["paired"][f"{a} - {b}"] = pair
    return out


def pooled_ratios(out: Path, cell_ids: list[str], controllers: list[str]) -> dict | None:
    """Paired bootstrap ratios of every pair of ``controllers`` (but the oracle) over the
    pooled (seed, run) of the cells' ``runs.csv``: ``{"metric", "pairs": {"a / b": {"mean":
    ..., "median": ...}}}`` on ``regret_vs_oracle`` where the cells have an oracle, else on
    ``gain_error``; None where no cell has an LQ runs.csv (a swing-up's has other columns)."""
    paths = [Path(out) / "cells" / cid / "runs.csv" for cid in cell_ids]
    pooled = pool_runs([path for path in paths if path.is_file()])
    shown = [c for c in controllers if c in pooled and c != "oracle"]
    if not shown:
        return None
    columns = {k: pooled[k] for k in shown}
    sizes = {len(c["run"]) for c in columns.values()}
    if len(sizes) != 1:
        return None  # the controllers ran on different cells: no pairing
    metric = "regret_vs_oracle" if "oracle" in pooled else "gain_error"
    if any(metric not in c for c in columns.values()):
        return None  # swing-up runs.csv files: success and episode cost, aggregated apart
    scores = {k: run_scores(c, metric) for k, c in columns.items()}
    pairs = {}
    for i, a in enumerate(shown):
        for b in shown[i + 1:]:
            pairs[f"{a} / {b}"] = {name: r.as_dict()
                                   for name, r in compare(scores[a], scores[b]).items()}
    return {"metric": metric, "pairs": pairs}


def _nan(value) -> float:
    return math.nan if value is None else value


def aggregate(out: Path, plan: dict, failures: list[dict] = ()) -> dict:
    """Write ``sweep.csv`` and ``summary.json`` for the finished cells of ``plan``.

    Args:
        out: the sweep folder.
        plan: the contents of ``sweep.json`` (experiment, axes, seeds, controllers, cells).
        failures: the cells that failed after their last attempt (``cell``, ``error``, ...).

    Returns:
        the summary dict as written.
    """
    out = Path(out)
    keys = [axis["key"] for axis in plan["axes"]]
    rows = cell_rows(out, plan["cells"])
    write_text(out / "sweep.csv", _csv_text(rows, keys))
    metrics = [m for m in METRICS if m not in OPTIONAL or any(r[m] is not None for r in rows)]
    # The plan's controllers first, then any a grid over `controllers` added, in row order.
    seen = list(dict.fromkeys(r["controller"] for r in rows))
    controllers = [c for c in plan["controllers"] if c in seen]
    controllers += [c for c in seen if c not in controllers]
    values = {axis["key"]: dict(zip(axis["labels"], axis["values"], strict=True))
              for axis in plan["axes"]}
    groups = []
    for settings in _settings_in_order(plan):
        group_rows = [r for r in rows if all(r[k] == v for k, v in settings)]
        if not group_rows:
            continue
        group = {"settings": dict(settings),
                 "values": {k: values[k][v] for k, v in settings}}
        group.update(_group(group_rows, controllers, metrics))
        group["ratios"] = pooled_ratios(out, list(dict.fromkeys(r["cell"] for r in group_rows)),
                                        controllers)
        groups.append(group)
    finished = len({r["cell"] for r in rows})
    summary = {
        "experiment": plan["experiment"],
        "grid": {axis["key"]: axis["labels"] for axis in plan["axes"]},
        "seeds": plan["seeds"],
        "controllers": controllers,
        "metrics": metrics,
        "statistics": "over seeds: mean, median, sd and ci95 = 95% Student-t interval of the "
                      "mean (null below 2 seeds); paired: 'a - b' per seed, share_first_lower = "
                      "share of seeds where a is below b; ratios: 'a / b' over every (seed, run), "
                      "the paired bootstrap ratio of means and of medians with 95% intervals "
                      "(a lost run is inf, an excluded run left out of every pairing)",
        "cells": {"planned": len(plan["cells"]), "finished": finished,
                  "failed": len(failures)},
        "failed_cells": list(failures),
        "groups": groups,
    }
    write_text(out / "summary.json", json.dumps(finite_or_none(summary), indent=2, allow_nan=False))
    return summary


def _settings_in_order(plan: dict) -> list[tuple]:
    seen = []
    for cell in plan["cells"]:
        settings = tuple(tuple(s) for s in cell["settings"])
        if settings not in seen:
            seen.append(settings)
    return seen
