"""Bootstrap confidence intervals of a one-sample statistic: percentile and BCa.

Written by hand although ``scipy.stats.bootstrap`` does the same, because importing
``scipy.stats`` costs 1.2-1.5 s, more than every summary of a ``bcr run`` takes, and a run
needs nothing else from it. The algorithm is scipy's step for step (Efron & Tibshirani 1993,
14.3 and 15.4): the same resampling draws from the generator (``integers(0, n, (size, n))``
per batch), the same jackknife acceleration and bias correction, linear quantiles; the tests
hold both to the same intervals on the same generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

METHODS = ("percentile", "BCa")
_STANDARD_NORMAL = NormalDist()


@dataclass(frozen=True)
class BootstrapResult:
    """``low``, ``high``: the interval (NaN where it cannot be computed, e.g. every resample
    on one side of the estimate); ``standard_error``: the sd of the resampled statistic."""

    low: float
    high: float
    standard_error: float


def bootstrap(sample: np.ndarray, statistic, *, method: str, n_resamples: int,
              rng: np.random.Generator, confidence: float = 0.95,
              batch: int | None = None) -> BootstrapResult:
    """Two-sided bootstrap interval of ``statistic`` over the 1-D ``sample``.

    Args:
        sample: `(n,)` observations (n >= 2; else ValueError, as for a bad ``method`` or
            ``n_resamples``).
        statistic: ``statistic(x, axis=-1)`` reducing the last axis, e.g. ``np.mean``;
            called on `(size, n)` resamples and, for BCa, `(n, n - 1)` jackknife samples.
        method: ``"percentile"`` or ``"BCa"`` (bias-corrected and accelerated).
        n_resamples: number of bootstrap resamples.
        rng: the generator the resampling indices come from.
        confidence: the interval's coverage.
        batch: resamples per call of ``statistic`` (None: all at once); the draws are the
            same either way only up to how the generator splits them, as in scipy.

    Returns:
        :class:`BootstrapResult`.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    sample = np.asarray(sample)
    n = sample.shape[-1] if sample.ndim else 0
    if sample.ndim != 1 or n < 2:
        raise ValueError(f"sample must be 1-D with at least 2 values, got shape {sample.shape}")
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, int) or n_resamples < 1:
        raise ValueError(f"n_resamples must be an integer >= 1, got {n_resamples!r}")
    size = batch or n_resamples
    draws = []
    for start in range(0, n_resamples, size):
        index = rng.integers(0, n, (min(size, n_resamples - start), n), dtype=np.int64)
        draws.append(statistic(sample[..., index], axis=-1))
    theta_b = np.concatenate(draws, axis=-1)
    alpha = (1 - confidence) / 2
    levels = (_bca_levels(sample, statistic, alpha, theta_b) if method == "BCa"
              else (alpha, 1 - alpha))
    low, high = (float(np.quantile(theta_b, level)) if math.isfinite(level) else math.nan
                 for level in levels)
    return BootstrapResult(low, high, float(np.std(theta_b, ddof=1)))


def _bca_levels(sample, statistic, alpha, theta_b) -> tuple[float, float]:
    """The BCa interval's two quantile levels of the bootstrap distribution ``theta_b``."""
    theta_hat = float(statistic(sample, axis=-1))
    below = np.count_nonzero(theta_b < theta_hat) + np.count_nonzero(theta_b <= theta_hat)
    z0 = _ndtri(below / (2 * theta_b.shape[-1]))
    n = sample.shape[-1]
    keep = ~np.eye(n, dtype=bool)  # row i leaves out observation i
    jackknife = statistic(np.broadcast_to(sample, (n, n))[keep].reshape(n, n - 1), axis=-1)
    u = (n - 1) * (jackknife.mean() - jackknife)
    with np.errstate(invalid="ignore", divide="ignore"):
        accel = (np.sum(u**3) / n**3) / 6 / (np.sum(u**2) / n**2) ** 1.5
    z_alpha = _ndtri(alpha)
    levels = []
    for z in (z_alpha, -z_alpha):
        shifted = z0 + z
        with np.errstate(invalid="ignore", divide="ignore"):
            levels.append(_ndtr(z0 + shifted / (1 - accel * shifted)))
    return levels[0], levels[1]


def _ndtri(p: float) -> float:
    """The standard normal quantile, +-inf at 0 and 1 (as scipy.special.ndtri)."""
    if p <= 0:
        return -math.inf
    if p >= 1:
        return math.inf
    return _STANDARD_NORMAL.inv_cdf(p)


def _ndtr(x: float) -> float:
    """The standard normal cdf; NaN stays NaN."""
    return 0.5 * math.erfc(-float(x) / math.sqrt(2))
