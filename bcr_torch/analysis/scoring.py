"""Scoring controllers against the best certainty-equivalence baseline, paired by run.

One home for the comparison ``bcr bench regimes`` and ``bcr suite`` print: per-run regrets on
common random numbers, a diverged run counted as infinitely bad, the best baseline chosen in
hindsight, and the ratio of means with a paired percentile bootstrap interval.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["BASELINES", "BOOTSTRAP", "as_scores", "best_baseline", "mean_ci", "paired_ratio"]

BASELINES = ("ce", "ce-explore")  # certainty equivalence, and with exploration noise
BOOTSTRAP = 2000  # resamples of the runs for every interval


def as_scores(regrets: np.ndarray) -> np.ndarray:
    """`(R,)` per-run regrets with NaN where a run diverged -> the same with +inf there."""
    regrets = np.asarray(regrets, dtype=float)
    return np.where(np.isfinite(regrets), regrets, np.inf)


def best_baseline(scores: dict[str, np.ndarray], baselines=BASELINES) -> str | None:
    """The baseline (a key of ``scores``, labels starting with a name of ``baselines``) with
    the lowest mean score; a baseline that lost any run has mean inf. None if there is none."""
    candidates = [k for k in scores if any(k == b or k.startswith(b + " ") for b in baselines)]
    if not candidates:
        return None
    return min(candidates, key=lambda k: float(np.mean(scores[k])))


def paired_ratio(a: np.ndarray, b: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """Ratio of means ``a.mean() / b.mean()`` over paired runs `(R,)` and its percentile
    bootstrap 95% interval; an infinite run makes a resample's mean inf (inf / inf counts as
    inf: the controller is not shown to be better). Undefined (NaN) where the baseline's mean
    is not positive; a resample whose baseline mean is not positive counts as inf."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if not b.mean() > 0:  # a ratio to a baseline that did not lose to the oracle means nothing
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), size=(BOOTSTRAP, len(a)))
    with np.errstate(invalid="ignore", divide="ignore"):
        base = b[idx].mean(1)
        ratios = np.where(base > 0, a[idx].mean(1) / np.where(base > 0, base, 1.0), np.inf)
        ratios = np.nan_to_num(ratios, nan=np.inf, posinf=np.inf)
        ratio = np.nan_to_num(a.mean() / b.mean(), nan=np.inf, posinf=np.inf)
    # Order statistics, not interpolation: between two infinite resamples it would give NaN.
    low, high = np.percentile(ratios, [2.5, 97.5], method="inverted_cdf")
    return float(ratio), float(low), float(high)


def mean_ci(values: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap 95% interval of the mean of ``values`` `(R,)` (NaN for R < 2)."""
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(BOOTSTRAP, len(values)))].mean(1)
    low, high = np.percentile(means, [2.5, 97.5], method="inverted_cdf")
    return float(low), float(high)
