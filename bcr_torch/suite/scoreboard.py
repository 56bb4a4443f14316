"""The suite's scoreboard: per (system, regime, controller) the paired regret against the oracle
and its ratio to the best certainty-equivalence baseline of that cell, from the cells' files.

Written into the suite folder: ``scoreboard.csv`` (one row per system, regime and controller),
``scoreboard.md`` (a table per regime: systems x controllers) and ``scoreboard.png`` (a heat map
of log10 of the ratio: systems x regimes, one panel per controller). The runs of every seed are
pooled, paired by (seed, run): every controller of a cell saw the same plants and noise.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from bcr_torch.analysis.scoring import as_scores, best_baseline, mean_ci, paired_ratio
from bcr_torch.storage.output import write_text

__all__ = ["COLUMNS", "build_scoreboard", "write_scoreboard"]

COLUMNS = ("system", "regime", "controller", "runs", "diverged_runs", "J_star",
           "regret_vs_oracle_mean", "regret_vs_oracle_sem", "regret_vs_oracle_median",
           "regret_vs_oracle_ci95_low", "regret_vs_oracle_ci95_high", "best_ce_baseline",
           "ratio_to_best_ce", "ratio_ci95_low", "ratio_ci95_high", "expected_regret_mean",
           "unstable_steps", "wall_seconds")


def _read_runs(folder: Path) -> dict[str, dict[str, np.ndarray]] | None:
    """``runs.csv`` of a finished cell as {controller: {column: (R,) array}}, or None."""
    path = folder / "runs.csv"
    if not (path.is_file() and (folder / "results.json").is_file()):
        return None
    table: dict[str, dict[str, list]] = {}
    with open(path, newline="") as handle:
        for row in csv.DictReader(handle):
            entry = table.setdefault(row["controller"], {})
            for key, value in row.items():
                if key != "controller":
                    entry.setdefault(key, []).append(float(value) if value != "" else math.nan)
    return {k: {c: np.asarray(v) for c, v in cols.items()} for k, cols in table.items()}


def build_scoreboard(out: Path, plan: dict) -> list[dict]:
    """The scoreboard rows from the cells of ``plan`` (``sweep.json``) under ``out/cells``;
    a (system, regime) whose cells have not finished is left out."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for cell in plan["cells"]:
        settings = dict(tuple(s) for s in cell["settings"])
        groups.setdefault((settings["system"], settings["regime"]), []).append(cell)
    rows = []
    for (system, regime), cells in groups.items():
        pooled: dict[str, dict[str, list]] = {}
        J, unstable, seconds = [], {}, {}
        for cell in cells:
            folder = Path(out) / "cells" / cell["id"]
            runs = _read_runs(folder)
            if runs is None:
                continue
            results = json.loads((folder / "results.json").read_text())
            reference = results.get("reference") or {}
            J.extend(np.atleast_1d(np.asarray(reference.get("J_star"), dtype=float)).tolist())
            for key, columns in runs.items():
                entry = pooled.setdefault(key, {})
                for column, values in columns.items():
                    entry.setdefault(column, []).append(values)
                summary = results["controllers"].get(key, {})
                unstable[key] = unstable.get(key, 0) + (summary.get("unstable_steps") or 0)
                spent = (results.get("wall_seconds_by_controller") or {}).get(key)
                seconds[key] = seconds.get(key, 0.0) + (spent or 0.0)
        if not pooled:
            continue
        columns = {k: {c: np.concatenate(v) for c, v in cols.items()} for k, cols in pooled.items()}
        scores = {k: as_scores(c["regret_vs_oracle"]) for k, c in columns.items()
                  if k != "oracle"}
        best = best_baseline(scores)
        for key, c in columns.items():
            regret = c["regret_vs_oracle"]
            finite = regret[np.isfinite(regret)]
            low, high = mean_ci(finite)
            ratio = (math.nan, math.nan, math.nan)
            if key != "oracle" and best is not None:
                ratio = paired_ratio(scores[key], scores[best])
            expected = c["expected_regret"][np.isfinite(c["expected_regret"])]
            rows.append({
                "system": system, "regime": regime, "controller": key,
                "runs": int(len(regret)), "diverged_runs": int(np.nansum(c["diverged"])),
                "J_star": float(np.nanmean(J)) if J else math.nan,
                "regret_vs_oracle_mean": float(finite.mean()) if len(finite) else math.nan,
                "regret_vs_oracle_sem": (float(finite.std(ddof=1) / np.sqrt(len(finite)))
                                         if len(finite) > 1 else math.nan),
                "regret_vs_oracle_median": float(np.median(finite)) if len(finite) else math.nan,
                "regret_vs_oracle_ci95_low": low, "regret_vs_oracle_ci95_high": high,
                "best_ce_baseline": best or "",
                "ratio_to_best_ce": ratio[0], "ratio_ci95_low": ratio[1],
                "ratio_ci95_high": ratio[2],
                "expected_regret_mean": float(expected.mean()) if len(expected) else math.nan,
                "unstable_steps": int(unstable.get(key, 0)),
                "wall_seconds": float(seconds.get(key, 0.0)),
            })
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


def _cell_text(row: dict | None) -> str:
    if row is None:
        return "n/a"
    ratio, low, high = row["ratio_to_best_ce"], row["ratio_ci95_low"], row["ratio_ci95_high"]
    if math.isnan(ratio):
        return "-"  # no ratio: the oracle, or a baseline whose mean regret is not positive
    text = "inf" if math.isinf(ratio) else f"{ratio:.2f}"
    if row["controller"] == row["best_ce_baseline"]:
        text = f"{text} (base)"
    elif high < 1 or low > 1:  # the interval excludes 1
        text += "*"
    if row["diverged_runs"]:
        text += f" ({row['diverged_runs']} div.)"
    return text


def scoreboard_markdown(rows: list[dict], controllers: list[str], description: str,
                        skipped: list[dict], quick: bool) -> str:
    """One table per regime: systems as rows, controllers as columns, each entry the ratio of
    mean regret vs the oracle to the best CE baseline's; the lowest of a row in bold, ``*``
    where the paired 95% interval excludes 1."""
    shown = [c for c in controllers if c != "oracle"]
    lines = [f"# Scoreboard: {description}", ""]
    if quick:
        lines += ["**--quick: a smoke size.** It shows that every cell runs; its numbers do not "
                  "say which controller wins.", ""]
    lines += ["Entries: mean regret vs the oracle (paired, same noise) over the best CE "
              "baseline's (the better of `ce` and `ce-explore` in that row, marked `base`); "
              "**bold**: the lowest of the row; `*`: the paired bootstrap 95% interval excludes "
              "1; `div.`: runs that diverged (they count as infinitely bad); `n/a`: the regime "
              "does not apply.", ""]
    index = {(r["system"], r["regime"], r["controller"]): r for r in rows}
    regimes = list(dict.fromkeys(r["regime"] for r in rows))
    systems = list(dict.fromkeys(r["system"] for r in rows))
    for regime in regimes:
        lines += [f"## {regime}", "", "| system | J* | best CE regret | " + " | ".join(shown)
                  + " |", "|---" * (len(shown) + 3) + "|"]
        for system in systems:
            entries = [index.get((system, regime, c)) for c in shown]
            if all(e is None for e in entries):
                if any(s["system"] == system and s["regime"] == regime for s in skipped):
                    lines.append(f"| {system} | - | - | " + " | ".join(["n/a"] * len(shown))
                                 + " |")
                continue
            ratios = [e["ratio_to_best_ce"] if e else math.inf for e in entries]
            lowest = min((r for r in ratios if not math.isnan(r)), default=math.nan)
            texts = []
            for entry, ratio in zip(entries, ratios, strict=True):
                text = _cell_text(entry)
                texts.append(f"**{text}**" if ratio == lowest and math.isfinite(ratio) else text)
            first = next(e for e in entries if e is not None)
            best = index.get((system, regime, first["best_ce_baseline"]))
            best_regret = "-" if best is None else f"{best['regret_vs_oracle_mean']:.4g}"
            lines.append(f"| {system} | {first['J_star']:.4g} | {best_regret} | "
                         + " | ".join(texts) + " |")
        lines.append("")
    if skipped:
        lines += ["Left out: " + "; ".join(f"{s['system']} x {s['regime']} ({s['reason']})"
                                          for s in skipped), ""]
    return "\n".join(lines)


def scoreboard_figure(rows: list[dict], controllers: list[str], path: Path) -> None:
    """Heat map of log10(ratio to the best CE baseline): systems x regimes, a panel per
    controller; diverged-everywhere (inf) cells at the top of the scale and marked x."""
    import matplotlib

    from bcr_torch.running.plots import figure_grid
    from bcr_torch.storage.output import atomic_path

    shown = [c for c in controllers if c != "oracle"]
    systems = list(dict.fromkeys(r["system"] for r in rows))
    regimes = list(dict.fromkeys(r["regime"] for r in rows))
    index = {(r["system"], r["regime"], r["controller"]): r["ratio_to_best_ce"] for r in rows}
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
        fig.colorbar(image, ax=axes, shrink=0.6, label="log10(regret / best CE baseline's)")
    with atomic_path(path) as tmp:  # whole or absent
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")


def write_scoreboard(out: Path, plan: dict, description: str, skipped: list[dict],
                     quick: bool) -> list[dict]:
    """Write ``scoreboard.csv``, ``scoreboard.md`` and ``scoreboard.png`` into ``out``."""
    rows = build_scoreboard(out, plan)
    controllers = list(plan["controllers"])
    write_text(out / "scoreboard.csv", _csv(rows))
    write_text(out / "scoreboard.md",
               scoreboard_markdown(rows, controllers, description, skipped, quick))
    if rows:
        scoreboard_figure(rows, controllers, out / "scoreboard.png")
    return rows
