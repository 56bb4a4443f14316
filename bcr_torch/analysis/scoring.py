"""The one statistic behind every ratio and interval the library prints: the paired bootstrap.

Every controller of a comparison ran on the same plants and noise (common random numbers), so
its runs are compared *paired*, run by run. Conventions for a per-run score (regret, gain
error, ...), `(R,)` arrays:

* ``+inf`` where the controller diverged: it lost that run, and counts as infinitely bad;
* ``NaN`` where the run cannot be compared at all (the oracle diverged there, or the reference
  gain L* failed): such a run is left out of *every* controller's pairing and counted in
  ``excluded_runs``, never scored +inf for all.

:func:`as_scores` turns a column of regrets with a diverged and an excluded mask into that
form; :func:`paired_ratio` gives the ratio of means (or of medians) of two score columns with
its percentile bootstrap 95% interval, the runs resampled together; :func:`best_baseline` picks
the strongest baseline in hindsight. ``bcr run``'s summary, the sweep aggregates, ``bcr suite``
and ``bcr bench regimes`` all call these.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from bcr_torch.errors import InputError

__all__ = ["BASELINES", "BOOTSTRAP", "STATISTICS", "PairedRatio", "as_scores", "best_baseline",
           "compare", "is_baseline", "mean_ci", "paired_ratio"]

BASELINES = ("ce", "ce-explore")  # certainty equivalence, and with exploration noise
BOOTSTRAP = 2000  # resamples of the runs for every interval
STATISTICS = ("mean", "median")


def as_scores(regrets, diverged=None, excluded=None) -> np.ndarray:
    """`(R,)` per-run scores in the module's convention.

    Args:
        regrets: `(R,)` per-run values; NaN where undefined.
        diverged: `(R,)` bool, runs the controller lost (+inf). None: a NaN regret that is
            not excluded counts as lost (the older reading of a blank value).
        excluded: `(R,)` bool, runs that cannot be compared (NaN). None: none.
    """
    regrets = np.asarray(regrets, dtype=float)
    lost = ~np.isfinite(regrets) if diverged is None else (
        np.asarray(diverged, dtype=bool) | ~np.isfinite(regrets))
    scores = np.where(lost, np.inf, regrets)
    if excluded is not None:
        scores = np.where(np.asarray(excluded, dtype=bool), np.nan, scores)
    return scores


def _statistic(name: str):
    if name not in STATISTICS:
        raise InputError(f"statistic must be one of {', '.join(STATISTICS)}; got {name!r}")
    return np.mean if name == "mean" else np.median


@dataclass(frozen=True)
class PairedRatio:
    """``ratio = stat(a) / stat(b)`` over the runs both can be compared on, with its percentile
    bootstrap 95% interval [low, high]; ``runs`` paired runs used, ``excluded_runs`` left out.
    NaN where undefined (the baseline's statistic is not positive, or no run is left)."""

    ratio: float
    low: float
    high: float
    statistic: str
    runs: int
    excluded_runs: int

    def __iter__(self):  # ratio, low, high = paired_ratio(...)
        return iter((self.ratio, self.low, self.high))

    @property
    def excludes_one(self) -> bool:
        """Whether the interval lies wholly on one side of 1 (the direction is resolved)."""
        return self.high < 1 or self.low > 1

    def as_dict(self) -> dict:
        return {"ratio": self.ratio, "ci95": [self.low, self.high], "statistic": self.statistic,
                "runs": self.runs, "excluded_runs": self.excluded_runs}


def paired_ratio(a, b, statistic: str = "mean", seed: int = 0) -> PairedRatio:
    """Ratio of ``statistic`` (mean or median) of ``a`` to that of ``b``, paired runs `(R,)`.

    Runs where either is NaN are left out of both (counted in ``excluded_runs``). An infinite
    run makes a resample's mean inf (and its median, once half the runs are inf); inf / inf
    counts as inf (the controller is not shown to be better). A resample whose baseline
    statistic is not positive counts as inf. Unpacks as ``ratio, low, high``.
    """
    stat = _statistic(statistic)
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 1:
        raise InputError(f"a and b must be (R,) arrays of one length, got {a.shape} and "
                         f"{b.shape}")
    keep = ~(np.isnan(a) | np.isnan(b))
    excluded = int((~keep).sum())
    a, b = a[keep], b[keep]
    undefined = PairedRatio(math.nan, math.nan, math.nan, statistic, len(a), excluded)
    if not len(a):
        return undefined
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        base_value = stat(b)
        if not base_value > 0:  # a ratio to a baseline that did not lose to the oracle: none
            return undefined
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, len(a), size=(BOOTSTRAP, len(a)))
        base = stat(b[idx], axis=1)
        top = stat(a[idx], axis=1)
        ratios = np.where(base > 0, top / np.where(base > 0, base, 1.0), np.inf)
        ratios = np.nan_to_num(ratios, nan=np.inf, posinf=np.inf)
        ratio = float(np.nan_to_num(stat(a) / base_value, nan=np.inf, posinf=np.inf))
    # Order statistics, not interpolation: between two infinite resamples it would give NaN.
    low, high = np.percentile(ratios, [2.5, 97.5], method="inverted_cdf")
    return PairedRatio(ratio, float(low), float(high), statistic, len(a), excluded)


def compare(a, b, seed: int = 0) -> dict[str, PairedRatio]:
    """``{"mean": paired_ratio(a, b, "mean"), "median": paired_ratio(a, b, "median")}``."""
    return {name: paired_ratio(a, b, name, seed) for name in STATISTICS}


_LEVEL = re.compile(r"^(?P<key>[^()\s]+)(\((?P<params>.*)\))?$")


def is_baseline(label: str, baselines=BASELINES) -> bool:
    """Whether ``label`` (a controller key, possibly with parameters: ``ce-explore(sigma0=
    0.3)``) names one of ``baselines``."""
    match = _LEVEL.match(label)
    return bool(match) and match["key"] in baselines


def best_baseline(scores: dict[str, np.ndarray], baselines=BASELINES,
                  statistic: str = "mean") -> str | None:
    """The strongest baseline in hindsight: among the labels of ``scores`` that name one of
    ``baselines`` (with any parameters), the one with the lowest ``statistic`` (mean or median)
    of its scores over the runs every controller can be compared on; a baseline that lost any
    of them counts as infinitely bad under either statistic. None if there is none; ties go
    to the first in ``scores``' order."""
    stat = _statistic(statistic)
    candidates = [k for k in scores if is_baseline(k, baselines)]
    if not candidates:
        return None
    comparable = np.logical_and.reduce([~np.isnan(np.asarray(v, dtype=float))
                                        for v in scores.values()])

    def value(key):
        values = np.asarray(scores[key], dtype=float)[comparable]
        if not len(values) or np.isinf(values).any():
            return math.inf
        return float(stat(values))

    return min(candidates, key=value)


def mean_ci(values, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap 95% interval of the mean of the finite ``values`` `(R,)` (NaN for
    fewer than 2)."""
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    if len(values) < 2:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(BOOTSTRAP, len(values)))].mean(1)
    low, high = np.percentile(means, [2.5, 97.5], method="inverted_cdf")
    return float(low), float(high)
