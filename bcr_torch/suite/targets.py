"""The targets of a controller that claims to need no knowledge of the regime (``bcr suite``
prints them for :data:`~bcr_torch.controllers.registry.REGIME_FREE`), read off a scoreboard.

Per cell (system x regime) and statistic (mean, median), against the best CE baseline in
hindsight under that statistic:

* a primed regime: the ratio at most :data:`PRIMED_LIMIT`;
* an unprimed regime: at most :data:`UNPRIMED_LIMIT` where any controller of the scoreboard
  reaches it (where none does, the cell sets no target);
* every regime: no diverged run where the best baseline has none.

Whether a regime is primed is its own declaration (:attr:`~bcr_torch.suite.regimes.Regime.primed`);
a cell of a regime the library does not know (an old scoreboard) sets no target. A controller
is named by its key: its labels (``ofu-auto(num_samples=8)``) are checked each on its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bcr_torch.analysis.scoring import STATISTICS
from bcr_torch.suite.regimes import REGIMES

__all__ = ["PRIMED_LIMIT", "UNPRIMED_LIMIT", "TargetCheck", "check_targets", "overall_text",
           "targets_text"]

PRIMED_LIMIT = 1.1
UNPRIMED_LIMIT = 0.5
# (baseline, ratio, interval low, interval high) columns of a scoreboard row, per statistic
_COLUMNS = {"mean": ("best_ce_baseline", "ratio_to_best_ce", "ratio_ci95_low",
                     "ratio_ci95_high"),
            "median": ("best_ce_baseline_median", "median_ratio_to_best_ce",
                       "median_ratio_ci95_low", "median_ratio_ci95_high")}


@dataclass(frozen=True)
class TargetCheck:
    """One cell's verdict under one statistic. ``limit`` is None where the cell sets no ratio
    target (unprimed, and no controller reaches the limit); ``diverged_alone``: the
    controller lost a run where the best baseline lost none."""

    system: str
    regime: str
    statistic: str
    primed: bool
    ratio: float
    low: float
    high: float
    limit: float | None
    diverged_alone: bool

    @property
    def met(self) -> bool:
        within = self.limit is None or (not math.isnan(self.ratio) and self.ratio <= self.limit)
        return within and not self.diverged_alone


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def check_targets(rows: list[dict], controller: str) -> list[TargetCheck]:
    """The checks of ``controller`` (a label as in the rows) over scoreboard ``rows`` (as
    :func:`~bcr_torch.suite.scoreboard.build_scoreboard` gives them); cells without the
    controller, and cells without a ratio and without a lone diverged run, are left out."""
    cells: dict[tuple[str, str], dict[str, dict]] = {}
    for row in rows:
        cells.setdefault((row["system"], row["regime"]), {})[row["controller"]] = row
    checks = []
    for (system, regime), by_controller in cells.items():
        row = by_controller.get(controller)
        if row is None or regime not in REGIMES:
            continue
        primed = REGIMES[regime].primed
        for statistic in STATISTICS:
            base_col, ratio_col, low_col, high_col = _COLUMNS[statistic]
            ratio = _number(row[ratio_col])
            base = by_controller.get(row[base_col])
            diverged_alone = (int(row["diverged_runs"]) > 0 and base is not None
                              and int(base["diverged_runs"]) == 0)
            if math.isnan(ratio) and not diverged_alone:
                continue  # no ratio (the baseline's regret <= 0): nothing to hold it to
            if primed:
                limit = PRIMED_LIMIT
            else:
                reached = [_number(r[ratio_col]) for k, r in by_controller.items()
                           if k != "oracle"]
                limit = UNPRIMED_LIMIT if any(r <= UNPRIMED_LIMIT for r in reached) else None
            checks.append(TargetCheck(system, regime, statistic, primed, ratio,
                                      _number(row[low_col]), _number(row[high_col]), limit,
                                      diverged_alone))
    return checks


def targets_text(checks: list[TargetCheck], controller: str) -> list[str]:
    """Lines: per statistic how many primed and unprimed cells meet their target, and every
    miss with its ratio, interval and limit."""
    lines = [f"targets of {controller} (primed cells <= {PRIMED_LIMIT}x the best CE baseline; "
             f"unprimed <= {UNPRIMED_LIMIT}x where any controller reaches it; no diverged run "
             "where the baseline has none):"]
    for statistic in STATISTICS:
        mine = [c for c in checks if c.statistic == statistic]
        primed = [c for c in mine if c.primed]
        unprimed = [c for c in mine if not c.primed and c.limit is not None]
        diverged = [c for c in mine if c.diverged_alone]
        lines.append(f"  ratio of {statistic}s: primed {sum(c.met for c in primed)} of "
                     f"{len(primed)} met, unprimed {sum(c.met for c in unprimed)} of "
                     f"{len(unprimed)} met ({sum(1 for c in mine if not c.primed) - len(unprimed)}"
                     f" unprimed cells set no target), {len(diverged)} cells with a diverged run"
                     " the baseline did not have")
        for c in mine:
            if not c.met:
                limit = "no ratio target" if c.limit is None else f"target <= {c.limit}"
                why = "; a diverged run the baseline did not have" if c.diverged_alone else ""
                lines.append(f"    missed: {c.system} x {c.regime}: {c.ratio:.3g} "
                             f"[{c.low:.3g}, {c.high:.3g}] ({limit}{why})")
    return lines


UNBOUNDED = 1e9  # the value an infinite ratio (a diverged entry) takes in the geometric mean


def overall_text(rows: list[dict], controllers: list[str]) -> list[str]:
    """Lines, one per controller and statistic, over every cell with a ratio (targets or
    not): the geometric mean of the ratio to the best CE baseline (an infinite ratio counted
    as :data:`UNBOUNDED`), how many cells are at most 1x, above 2x and above 10x, and (where
    the rows have ``wall_seconds``) the controller's simulation seconds summed over the cells."""
    lines = ["all cells (geometric mean of the ratio, an infinite one counted as "
             f"{UNBOUNDED:g}; cells <= 1x / > 2x / > 10x; simulation seconds):"]
    for controller in controllers:
        for statistic in STATISTICS:
            ratio_col = _COLUMNS[statistic][1]
            ratios = [_number(r[ratio_col]) for r in rows if r["controller"] == controller]
            ratios = [min(max(r, 1 / UNBOUNDED), UNBOUNDED) for r in ratios if not math.isnan(r)]
            if not ratios:
                continue
            geomean = math.exp(sum(math.log(r) for r in ratios) / len(ratios))
            seconds = [_number(r.get("wall_seconds")) for r in rows
                        if r["controller"] == controller]
            timing = (f"; {sum(seconds):.0f} s" if seconds and not any(map(math.isnan, seconds))
                      else "")
            lines.append(f"  {controller} by {statistic}: {geomean:.3g} over {len(ratios)} cells; "
                         f"{sum(r <= 1 for r in ratios)} / {sum(r > 2 for r in ratios)} / "
                         f"{sum(r > 10 for r in ratios)}{timing}")
    return lines
