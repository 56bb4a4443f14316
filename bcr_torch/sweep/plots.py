"""Sweep figures (``bcr plot DIR`` on a sweep folder): each metric against a swept value.

One PNG per metric. The x axis is the first grid key whose values are all numbers (else the
first key, as categories); every combination of the other keys gets its own panel; each
controller is a line of means over seeds with its 95% interval as a band.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

from bcr_torch.errors import InputError
from bcr_torch.running.plots import color_of, figure_grid, name_of, save_figure

__all__ = ["is_sweep_folder", "plot_sweep"]

TITLES = {"gain_error_mean": "gain error |L - L*| (mean over runs)",
          "gain_error_median": "gain error (median over runs)",
          "regret_mean": "regret vs J* (mean over runs)",
          "regret_vs_oracle_mean": "regret vs the oracle (mean over runs)",
          "cost_mean": "cost per step (mean over runs)",
          "diverged_runs": "diverged runs",
          "success_rate": "swing-up success rate",
          "episode_cost_mean": "swing-up episode cost (mean over runs)"}


def is_sweep_folder(folder: str | Path) -> bool:
    return (Path(folder) / "sweep.json").is_file()


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def plot_sweep(folder: str | Path) -> list[Path]:
    """Write ``sweep_METRIC.png`` for each metric of ``folder/summary.json``; return paths."""
    folder = Path(folder)
    try:
        plan = json.loads((folder / "sweep.json").read_text())
        summary = json.loads((folder / "summary.json").read_text())
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{folder} is not a finished sweep folder ({error.filename} "
                                "is missing)") from None
    except (ValueError, KeyError) as error:
        raise InputError(f"{folder} holds an unreadable sweep.json or summary.json "
                         f"({error})") from None
    if not summary["groups"]:
        return []
    axes = plan["axes"]
    numeric = [a for a in axes if all(_is_number(v) for v in a["values"])]
    x_axis = numeric[0] if numeric else (axes[0] if axes else None)
    others = [a for a in axes if a is not x_axis]
    panels = list(itertools.product(*[a["labels"] for a in others])) or [()]
    written = []
    for metric in summary["metrics"]:
        if metric not in TITLES:
            continue
        columns = min(len(panels), 3)
        rows = math.ceil(len(panels) / columns)
        fig, grid = figure_grid(rows, columns, figsize=(4.6 * columns, 3.6 * rows),
                                squeeze=False, sharey=True)
        for ax, panel in zip(grid.flat, panels, strict=False):
            fixed = {a["key"]: label for a, label in zip(others, panel, strict=True)}
            _panel(ax, summary, metric, x_axis, fixed)
            ax.set_title(", ".join(f"{k}={v}" for k, v in fixed.items()) or summary["experiment"],
                         fontsize=9)
        for ax in list(grid.flat)[len(panels):]:
            ax.set_visible(False)
        grid[0][0].set_ylabel(TITLES[metric])
        grid[0][0].legend(fontsize=8)
        fig.suptitle(f"{summary['experiment']} sweep: mean over seeds, 95% CI band", fontsize=10)
        written.append(save_figure(fig, folder / f"sweep_{metric}.png"))
    return written


def _panel(ax, summary: dict, metric: str, x_axis, fixed: dict) -> None:
    groups = [g for g in summary["groups"]
              if all(g["settings"].get(k) == v for k, v in fixed.items())]
    if x_axis is None:
        xs, ticks = [0.0], ["all"]
    elif _is_number(x_axis["values"][0]):
        xs = [float(g["values"][x_axis["key"]]) for g in groups]
        ticks = None
    else:
        order = x_axis["labels"]
        xs = [float(order.index(g["settings"][x_axis["key"]])) for g in groups]
        ticks = [g["settings"][x_axis["key"]] for g in groups]
    for key in summary["controllers"]:
        points = sorted((x, g["controllers"][key][metric]) for x, g in zip(xs, groups,
                                                                           strict=True))
        x = [p[0] for p in points if p[1]["mean"] is not None]
        mean = [p[1]["mean"] for p in points if p[1]["mean"] is not None]
        band = [(p[0], *p[1]["ci95"]) for p in points if p[1]["ci95"]]
        color = color_of(key)
        ax.plot(x, mean, "o-", color=color, label=name_of(key), ms=4)
        if band:
            ax.fill_between([b[0] for b in band], [b[1] for b in band], [b[2] for b in band],
                            color=color, alpha=0.2, lw=0)
    if ticks is not None:
        ax.set_xticks(xs, ticks)
    elif xs and min(xs) > 0 and max(xs) / min(xs) >= 10:
        ax.set_xscale("log")
    if x_axis is not None:
        ax.set_xlabel(x_axis["key"])
    ax.grid(alpha=0.3)
