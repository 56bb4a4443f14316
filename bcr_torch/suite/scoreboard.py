"""The suite's scoreboard: per (system, regime, controller) the paired regret against the oracle
and its ratio to the best certainty-equivalence baseline of that cell, from the cells' files.

Written into the suite folder: ``scoreboard.csv`` (one row per system, regime and controller),
``scoreboard.md`` (per regime a table of the ratio of means and one of the ratio of medians:
systems x controllers) and ``scoreboard.png`` (a heat map of log10 of one of the ratios:
systems x regimes, one panel per controller). The runs of every seed are
pooled, paired by (seed, run): every controller of a cell saw the same plants and noise.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from bcr_torch.analysis.run_table import pool_runs, run_scores
from bcr_torch.analysis.scoring import STATISTICS, best_baseline, mean_ci, paired_ratio
from bcr_torch.storage.manifest import manifest_problem
from bcr_torch.storage.output import write_text

__all__ = ["COLUMNS", "build_scoreboard", "write_scoreboard"]

COLUMNS = ("system", "regime", "controller", "runs", "diverged_runs", "excluded_runs", "J_star",
           "regret_vs_oracle_mean", "regret_vs_oracle_sem", "regret_vs_oracle_median",
           "regret_vs_oracle_ci95_low", "regret_vs_oracle_ci95_high", "best_ce_baseline",
           "ratio_to_best_ce", "ratio_ci95_low", "ratio_ci95_high", "best_ce_baseline_median",
           "median_ratio_to_best_ce", "median_ratio_ci95_low", "median_ratio_ci95_high",
           "expected_regret_mean", "unstable_steps", "wall_seconds")

# The scoreboard's columns of each statistic: (baseline, ratio, low, high).
_RATIO_COLUMNS = {
    "mean": ("best_ce_baseline", "ratio_to_best_ce", "ratio_ci95_low", "ratio_ci95_high"),
    "median": ("best_ce_baseline_median", "median_ratio_to_best_ce", "median_ratio_ci95_low",
               "median_ratio_ci95_high"),
}


def _pooled_runs(out: Path, cells: list[dict]):
    """The finished cells' runs.csv columns pooled over seeds, ``{controller: {column: (R,)}}``
    (runs paired by (seed, run): every controller of a cell saw the same plants and noise),
    with J* of every run and each controller's unstable steps and wall seconds."""
    J, unstable, seconds, paths = [], {}, {}, []
    for cell in cells:
        folder = Path(out) / "cells" / cell["id"]
        if not ((folder / "runs.csv").is_file() and (folder / "results.json").is_file()):
            continue
        if manifest_problem(folder, required=("runs.csv", "results.json")):
            continue  # the driver recomputes such a cell before it scores (sweep/driver.py)
        paths.append(folder / "runs.csv")
        results = json.loads((folder / "results.json").read_text())
        reference = results.get("reference") or {}
        J.extend(np.atleast_1d(np.asarray(reference.get("J_star"), dtype=float)).tolist())
        for key in results["controllers"]:
            summary = results["controllers"][key]
            unstable[key] = unstable.get(key, 0) + (summary.get("unstable_steps") or 0)
            spent = (results.get("wall_seconds_by_controller") or {}).get(key)
            seconds[key] = seconds.get(key, 0.0) + (spent or 0.0)
    return pool_runs(paths), J, unstable, seconds


def build_scoreboard(out: Path, plan: dict) -> list[dict]:
    """The scoreboard rows from the cells of ``plan`` (``sweep.json``) under ``out/cells``;
    a (system, regime) whose cells have not finished is left out.

    Per statistic (mean, median) the row's baseline is the best in hindsight of ``ce`` and the
    ``ce-explore`` levels under that statistic (a diverged run counts as infinitely bad), and
    every ratio is the paired bootstrap of :func:`~bcr_torch.analysis.scoring.paired_ratio`
    over the runs that can be compared (``excluded_runs``: the oracle diverged or L* failed).
    """
    groups: dict[tuple[str, str], list[dict]] = {}
    for cell in plan["cells"]:
        settings = dict(tuple(s) for s in cell["settings"])
        groups.setdefault((settings["system"], settings["regime"]), []).append(cell)
    rows = []
    for (system, regime), cells in groups.items():
        columns, J, unstable, seconds = _pooled_runs(out, cells)
        if not columns:
            continue
        scores = {k: run_scores(c) for k, c in columns.items() if k != "oracle"}
        best = {name: best_baseline(scores, statistic=name) for name in STATISTICS}
        for key, c in columns.items():
            regret = c["regret_vs_oracle"]
            excluded = c["excluded"] > 0
            finite = regret[np.isfinite(regret) & ~excluded]
            low, high = mean_ci(finite)
            expected = c["expected_regret"][np.isfinite(c["expected_regret"]) & ~excluded]
            row = {
                "system": system, "regime": regime, "controller": key,
                "runs": int(len(regret)), "diverged_runs": int(np.nansum(c["diverged"])),
                "excluded_runs": int(excluded.sum()),
                "J_star": float(np.nanmean(J)) if J else math.nan,
                "regret_vs_oracle_mean": float(finite.mean()) if len(finite) else math.nan,
                "regret_vs_oracle_sem": (float(finite.std(ddof=1) / np.sqrt(len(finite)))
                                         if len(finite) > 1 else math.nan),
                "regret_vs_oracle_median": float(np.median(finite)) if len(finite) else math.nan,
                "regret_vs_oracle_ci95_low": low, "regret_vs_oracle_ci95_high": high,
                "expected_regret_mean": float(expected.mean()) if len(expected) else math.nan,
                "unstable_steps": int(unstable.get(key, 0)),
                "wall_seconds": float(seconds.get(key, 0.0)),
            }
            for name, (base_col, ratio_col, low_col, high_col) in _RATIO_COLUMNS.items():
                ratio = (math.nan, math.nan, math.nan)
                if key != "oracle" and best[name] is not None:
                    ratio = tuple(paired_ratio(scores[key], scores[best[name]], name))
                row[base_col] = best[name] or ""
                row[ratio_col], row[low_col], row[high_col] = ratio
            rows.append(row)
    return rows


def _csv(rows: list[dict]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in rows:
        writer.writerow([_text(row[c]) for c in COLUMNS])
    return buffer.getvalue()


def _text(value) -> str:
    if isinstance(value, float):
        return "" if math.isnan(value) else ("inf" if math.isinf(value) else repr(value))
    return str(value)


def _cell_text(row: dict | None, statistic: str) -> str:
    if row is None:
        return "n/a"
    base_col, ratio_col, low_col, high_col = _RATIO_COLUMNS[statistic]
    ratio, low, high = row[ratio_col], row[low_col], row[high_col]
    if math.isnan(ratio):
        return "-"  # no ratio: the oracle, or a baseline whose regret is not positive
    text = "inf" if math.isinf(ratio) else f"{ratio:.2f}"
    if row["controller"] == row[base_col]:
        text = f"{text} (base)"
    elif high < 1 or low > 1:  # the interval excludes 1
        text += "*"
    if row["diverged_runs"]:
        text += f" ({row['diverged_runs']} div.)"
    return text


def _regime_table(index: dict, systems: list[str], regime: str, shown: list[str],
                  skipped: list[dict], statistic: str) -> list[str]:
    base_col, ratio_col, _, _ = _RATIO_COLUMNS[statistic]
    regret_col = f"regret_vs_oracle_{statistic}"
    lines = [f"| system | J* | base | base {statistic} regret | " + " | ".join(shown) + " |",
             "|---" * (len(shown) + 4) + "|"]
    for system in systems:
        entries = [index.get((system, regime, c)) for c in shown]
        if all(e is None for e in entries):
            if any(s["system"] == system and s["regime"] == regime for s in skipped):
                lines.append(f"| {system} | - | - | - | " + " | ".join(["n/a"] * len(shown))
                             + " |")
            continue
        ratios = [e[ratio_col] if e else math.inf for e in entries]
        lowest = min((r for r in ratios if not math.isnan(r)), default=math.nan)
        texts = []
        for entry, ratio in zip(entries, ratios, strict=True):
            text = _cell_text(entry, statistic)
            texts.append(f"**{text}**" if ratio == lowest and math.isfinite(ratio) else text)
        first = next(e for e in entries if e is not None)
        best = index.get((system, regime, first[base_col]))
        best_regret = "-" if best is None else f"{best[regret_col]:.4g}"
        excluded = f" ({first['excluded_runs']} excl.)" if first["excluded_runs"] else ""
        lines.append(f"| {system}{excluded} | {first['J_star']:.4g} | "
                     f"{first[base_col] or '-'} | {best_regret} | " + " | ".join(texts) + " |")
    return lines


def scoreboard_markdown(rows: list[dict], controllers: list[str], description: str,
                        skipped: list[dict], quick: bool) -> str:
    """Per regime two tables, the ratio of mean regrets and the ratio of median regrets:
    systems as rows, controllers as columns, each entry the controller's regret vs the oracle
    over the best CE baseline's under that statistic; the lowest of a row in bold, ``*`` where
    the paired 95% interval excludes 1."""
    shown = [c for c in controllers if c != "oracle"]
    lines = [f"# Scoreboard: {description}", ""]
    if quick:
        lines += ["**--quick: a smoke size.** It shows that every cell runs; its numbers do not "
                  "say which controller wins.", ""]
    lines += ["Entries: regret vs the oracle (paired, same noise) over the best CE baseline's "
              "under the same statistic (the best in hindsight of `ce` and the `ce-explore` "
              "levels in that row, named in `base` and marked `(base)`; a baseline with a "
              "diverged run counts as infinitely bad); **bold**: the lowest of the row; `*`: "
              "the paired bootstrap 95% interval excludes 1; `div.`: runs that diverged (they "
              "count as infinitely bad); `excl.`: runs left out of every pairing (the oracle "
              "diverged or the reference gain failed); `n/a`: the regime does not apply. The "
              "mean weighs the heavy tail (a few bad runs); the median is the typical run "
              "(docs/benchmarks.md).", ""]
    index = {(r["system"], r["regime"], r["controller"]): r for r in rows}
    regimes = list(dict.fromkeys(r["regime"] for r in rows))
    systems = list(dict.fromkeys(r["system"] for r in rows))
    for regime in regimes:
        lines += [f"## {regime}", ""]
        for statistic in STATISTICS:
            lines += [f"Ratio of {statistic} regrets:", ""]
            lines += _regime_table(index, systems, regime, shown, skipped, statistic)
            lines.append("")
    if skipped:
        lines += ["Left out: " + "; ".join(f"{s['system']} x {s['regime']} ({s['reason']})"
                                          for s in skipped), ""]
    return "\n".join(lines)


def scoreboard_figure(rows: list[dict], controllers: list[str], path: Path,
                      statistic: str = "mean") -> None:
    """Heat map of log10(ratio of ``statistic`` regrets to the best CE baseline's): systems x
    regimes, a panel per controller; diverged-everywhere (inf) cells at the top of the scale
    and marked x."""
    import matplotlib

    from bcr_torch.running.plots import figure_grid
    from bcr_torch.storage.output import atomic_path

    ratio_col = _RATIO_COLUMNS[statistic][1]
    shown = [c for c in controllers if c != "oracle"]
    systems = list(dict.fromkeys(r["system"] for r in rows))
    regimes = list(dict.fromkeys(r["regime"] for r in rows))
    index = {(r["system"], r["regime"], r["controller"]): r[ratio_col] for r in rows}
    limit = 1.5  # |log10 ratio| shown: 30x better to 30x worse
    cols = min(4, len(shown))
    rows_n = math.ceil(len(shown) / cols)
    fig, axes = figure_grid(rows_n, cols, squeeze=False, gridspec_kw={"hspace": 0.75},
                            figsize=(2.2 * cols + 1.6, (0.3 * len(systems) + 1.4) * rows_n))
    cmap = matplotlib.colormaps["RdBu_r"].with_extremes(bad="0.85")  # n/a: grey
    image = None
    for number, (ax, controller) in enumerate(zip(axes.flat, shown, strict=False)):
        grid = np.full((len(systems), len(regimes)), np.nan)
        for i, system in enumerate(systems):
            for j, regime in enumerate(regimes):
                ratio = index.get((system, regime, controller), math.nan)
                if not math.isnan(ratio):
                    grid[i, j] = np.clip(np.log10(ratio) if ratio > 0 else -limit, -limit, limit)
                    if math.isinf(ratio):
                        ax.text(j, i, "x", ha="center", va="center", fontsize=8)
        image = ax.imshow(grid, cmap=cmap, vmin=-limit, vmax=limit, aspect="auto")
        ax.set_title(controller, fontsize=9)
        ax.set_xticks(range(len(regimes)), regimes, rotation=45, ha="right", fontsize=7)
        first_column = number % cols == 0
        ax.set_yticks(range(len(systems)), systems if first_column else [], fontsize=7)
    for ax in list(axes.flat)[len(shown):]:
        ax.axis("off")
    if image is not None:
        fig.colorbar(image, ax=axes, shrink=0.6,
                     label=f"log10({statistic} regret / best CE baseline's)")
    with atomic_path(path) as tmp:  # whole or absent
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")


def write_scoreboard(out: Path, plan: dict, description: str, skipped: list[dict],
                     quick: bool, statistic: str = "mean") -> list[dict]:
    """Write ``scoreboard.csv``, ``scoreboard.md`` and ``scoreboard.png`` (the ratio of
    ``statistic`` regrets) into ``out``."""
    rows = build_scoreboard(out, plan)
    controllers = list(plan["controllers"])
    write_text(out / "scoreboard.csv", _csv(rows))
    write_text(out / "scoreboard.md",
               scoreboard_markdown(rows, controllers, description, skipped, quick))
    if rows:
        scoreboard_figure(rows, controllers, out / "scoreboard.png", statistic)
    return rows
