"""Metrics of a closed-loop run: the stationary cost J(K), regret, and summaries over runs.

* ``J(K) = trace(P_K Omega_xi)``, P_K solving ``P = Q + K'RK + (F - GK)' P (F - GK)``: the
  average stage cost of the true plant under the fixed gain K; infinite when rho(F - GK) >= 1.
  Computed in the equivalent form ``trace((Q + K'RK) Sigma)`` with the stationary state
  covariance ``Sigma = Acl Sigma Acl' + Omega_xi``: in the compiled operator
  ``bcr_torch::stationary_cost`` (``csrc/dare.cpp``, n <= 8) where it applies, else in torch
  (a Kronecker linear solve for small n, Smith's doubling beyond).
* regret ``sum_t (c_t - J*)`` with ``J* = J(K*) = trace(X* Omega_xi)``; the regret against the
  oracle ``sum_t (c_t - c_t^oracle)`` (paired: the same noise); the expected regret
  ``sum_t (J(K_t) - J*)``; the log-log slope of the mean regret.

Every per-run number is summarised by :func:`run_stats` (mean, s.e., median, bootstrap CI).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from bcr_torch.bootstrap import bootstrap
from bcr_torch.control import riccati_kernel
from bcr_torch.control.stein import solve_stein_small

BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0  # fixed: the same data give the same interval


def stationary_cost(F: torch.Tensor, G: torch.Tensor, Q: torch.Tensor, R: torch.Tensor,
                    K: torch.Tensor, noise_cov: torch.Tensor, *,
                    kernel: str | None = None) -> torch.Tensor:
    """J(K) `(*batch,)` of ``x' = F x + G u + xi``, ``u = -K x``, ``xi ~ N(0, noise_cov)``.

    Args:
        F: `(*batch, n, n)`; G: `(*batch, n, m)`; Q: `(*batch, n, n)`; R: `(*batch, m, m)`;
        K: `(*batch, m, n)`; noise_cov: `(*batch, n, n)` (leading dims broadcast).
        kernel: ``"auto" | "cpp" | "torch"`` or None for the process default, as in
            :func:`~bcr_torch.control.riccati.solve_dare`.

    Returns:
        The average stage cost, ``inf`` where the closed loop ``F - G K`` is not Schur stable
        (spectral radius >= 1) or not finite.

    The Stein solve runs in the compiled kernel for float64 CPU inputs with n <= 8 and no
    gradients (``kernel``, see :mod:`bcr_torch.control.riccati_kernel`), else in torch; the
    two agree to round-off. Stability: on the torch path from the closed loop's eigenvalues
    (a zero or singular noise would let the Stein series "converge" on an unstable loop); in
    the kernel by the Lyapunov inertia test on the same LU (``P = Acl P Acl' + I`` is
    ``>= I`` exactly when the loop is stable, and has a negative eigenvalue when it is not and
    the system is nonsingular). The kernel leaves the elements it cannot decide cleanly (an
    ill-conditioned system, a loop within round-off of instability) to the torch path, which
    computes them (as a sub-batch) with its own verdict.
    """
    closed = F - G @ K
    if _kernel_applies(kernel, closed, Q, R, K, noise_cov):
        return _stationary_cost_kernel(closed, Q, R, K, noise_cov)
    safe, stable = _stability(closed)
    return _stationary_cost_torch(safe, Q, R, K, noise_cov, stable)


def _stability(closed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(safe, stable)``: the closed loops with the non-finite ones zeroed `(*b, n, n)`, and
    `(*b,)` whether each is finite with spectral radius < 1 (torch's eigenvalues)."""
    finite = torch.isfinite(closed).all(-1).all(-1)
    # eigvals of a matrix with NaN/inf makes LAPACK fail (and hang here): zero those first.
    safe = torch.where(finite[..., None, None], closed, 0.0)
    return safe, finite & (torch.linalg.eigvals(safe).abs().amax(-1) < 1)


def _stationary_cost_torch(safe, Q, R, K, noise_cov, stable) -> torch.Tensor:
    """J on the torch path, for the finite closed loops ``safe`` and their verdict."""
    closed = torch.where(stable[..., None, None], safe, 0.0)  # unstable: any solvable system
    sigma, converged = solve_stein_small(closed, noise_cov)
    stage = Q + K.mT @ R @ K
    value = (stage * sigma).sum((-2, -1))  # trace(stage Sigma), both symmetric
    return torch.where(stable & converged & torch.isfinite(value), value, math.inf)


KERNEL_MAX_STATES = 8  # the compiled operator's fixed-size arrays (csrc/dare.cpp)


def _kernel_applies(kernel, closed, Q, R, K, noise_cov) -> bool:
    """Float64 CPU inputs with n <= 8 and m <= 16, no gradients."""
    fits = closed.shape[-1] <= KERNEL_MAX_STATES and K.shape[-2] <= riccati_kernel.MAX_SIZE
    return riccati_kernel.applies(kernel, closed, Q, R, K, noise_cov, fits=fits)


def _stationary_cost_kernel(closed, Q, R, K, noise_cov) -> torch.Tensor:
    """J by ``bcr_torch::stationary_cost``: operands `(1 or N, r, c)` (a shared matrix is
    not copied per element), the result `(*batch,)` with ``batch`` their broadcast shape.

    The elements the kernel flags (an ill-conditioned system or an inconclusive stability
    test: a loop within round-off of instability, where J is decided by round-off) are
    computed on the torch path instead, with its verdict."""
    lead = closed.shape[:-2]
    shapes = {t.shape[:-2] for t in (Q, R, K, noise_cov)} - {lead, ()}
    # numpy's: torch.broadcast_shapes imports sympy (~0.5 s) on first use
    batch = torch.Size(np.broadcast_shapes(lead, *shapes)) if shapes else lead
    N = math.prod(batch)

    def flat(t):
        core = t.shape[-2:]
        if t.shape[:-2] != batch and math.prod(t.shape[:-2]) != 1:
            t = t.expand(*batch, *core)
        if math.prod(t.shape[:-2]) != 1 and t.stride(0) == 0 and t.dim() == 3:
            t = t[:1]  # an expanded (stride-0) batch is one shared matrix
        return t.reshape(-1, *core).contiguous()

    return _kernel_on_flat([flat(t) for t in (closed, Q, R, K, noise_cov)], N).reshape(batch)


def _kernel_on_flat(operands: list[torch.Tensor], N: int) -> torch.Tensor:
    """`(N,)` J of the flat operands ``closed, Q, R, K, noise_cov``, each a contiguous
    float64 `(1 or N, r, c)`; the elements the kernel flags go to the torch path."""
    value, ill = torch.ops.bcr_torch.stationary_cost(*operands, N)
    if bool(ill.any()):
        i = ill.nonzero()[:, 0]
        picked = [t.expand(N, *t.shape[-2:])[i] for t in operands]
        safe, stable = _stability(picked[0])
        value[i] = _stationary_cost_torch(safe, *picked[1:], stable)
    return value


class GainCost:
    """J(K) of B fixed plants for gain after gain (the per-step J(L_t) of a run):
    :func:`stationary_cost` with the plants' operands checked and flattened once.

    Args:
        F: `(n, n)` or `(B, n, n)`; G: `(n, m)` or `(B, n, m)`; Q: `(n, n)` or `(B, n, n)`;
            R: `(m, m)` or `(B, m, m)`; noise_cov: `(n, n)` or `(B, n, n)`; num_plants: B.

    Calling it with K `(B, m, n)` gives `(B,)`; with ``index`` `(k,)` (the plants whose
    gain changed) and K `(k, m, n)` gives `(k,)`. The same numbers as
    :func:`stationary_cost` on the expanded operands (differentiable where gradients are
    wanted, through that function), the kernel choice the process default at construction.
    """

    def __init__(self, F, G, Q, R, noise_cov, num_plants: int):
        B = num_plants
        n, m = G.shape[-2:]
        plants = (F, G, Q, R, noise_cov)
        self.full = [t.expand(B, *t.shape[-2:]) for t in plants]
        probe = torch.empty(1, m, n, dtype=F.dtype)
        with torch.no_grad():  # gradients are decided at each call
            self.kernel = _kernel_applies(None, F, Q, R, probe, noise_cov) and all(
                t.dim() in (2, 3) and t.is_cpu and t.dtype is torch.float64 for t in plants)
        self.plant_grad = any(t.requires_grad for t in plants)
        # (1 or B, r, c) contiguous: a shared matrix stays one matrix
        self.flat = [(t if t.dim() == 3 else t[None]).contiguous() for t in (F, G, Q, R,
                                                                             noise_cov)]

    def __call__(self, K: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        grad = torch.is_grad_enabled() and (self.plant_grad or K.requires_grad)
        if not self.kernel or grad or K.dtype is not torch.float64:
            full = self.full if index is None else [t[index] for t in self.full]
            F, G, Q, R, noise = full
            return stationary_cost(F, G, Q, R, K, noise)
        flat = self.flat if index is None else [t if t.shape[0] == 1 else t[index]
                                                 for t in self.flat]
        F, G, Q, R, noise = flat
        closed = F - G @ K
        return _kernel_on_flat([closed, Q, R, K.contiguous(), noise], K.shape[0])


def run_stats(values, valid=None, among=None) -> dict:
    """Summary of one number per run.

    Args:
        values: `(B,)` per-run values; valid: `(B,)` bool, the runs that count (e.g. not
            diverged); non-finite values count as invalid too.
        among: `(B,)` bool, the runs that exist for this summary at all (e.g. those with a
            reference gain); the others are left out of ``median_all`` too. None: all.

    Returns:
        ``{"mean", "sem", "median", "ci95": [lo, hi], "median_ci95": [lo, hi], "runs",
        "median_all"}`` over the valid runs; ``ci95`` is a BCa bootstrap interval of the mean,
        ``median_ci95`` a percentile bootstrap interval of the median (2000 resamples, fixed
        seed); ``median_all`` is the median over all runs with the invalid ones counted as
        +inf (infinitely bad), finite while fewer than half of the runs are invalid.
    """
    values = np.asarray(values, dtype=np.float64)
    valid = np.ones(values.shape, bool) if valid is None else np.asarray(valid, bool)
    if among is not None:
        among = np.asarray(among, bool)
        values, valid = values[among], valid[among]
    valid = valid & np.isfinite(values)
    kept = values[valid]
    k = kept.size
    nan = math.nan
    mean = float(kept.mean()) if k else nan
    sem = float(kept.std(ddof=1) / math.sqrt(k)) if k > 1 else nan
    median = float(np.median(kept)) if k else nan
    counted = np.where(valid, values, np.inf)
    median_all = float(np.median(counted)) if counted.size else nan
    return {"mean": mean, "sem": sem, "median": median,
            "ci95": _bootstrap_ci(kept, np.mean, "BCa"),
            "median_ci95": _bootstrap_ci(kept, np.median, "percentile"),
            "runs": int(k), "median_all": median_all}


def _bootstrap_ci(kept: np.ndarray, statistic, method: str) -> list[float]:
    if kept.size < 2:
        return [math.nan, math.nan]
    if np.ptp(kept) == 0:  # every run the same: the interval is that point
        return [float(kept[0]), float(kept[0])]
    res = bootstrap(kept, statistic, method=method, n_resamples=BOOTSTRAP_RESAMPLES,
                    rng=np.random.default_rng(BOOTSTRAP_SEED))
    return [res.low, res.high]


def loglog_slope(curve: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Least-squares slope of ``log curve`` against ``log t``.

    Args:
        curve: `(..., P)` values at the step counts ``t`` `(P,)` (P >= 2).

    Returns:
        `(...)` slopes; NaN where the curve is not positive at every point (a regret that
        is not positive has no log).
    """
    t = np.asarray(t, np.float64)
    positive = (curve > 0).all(-1)
    logy = np.log(np.where(curve > 0, curve, 1.0))
    logt = np.log(t) - np.log(t).mean()
    slope = (logy * logt).sum(-1) / (logt * logt).sum()
    return np.where(positive, slope, math.nan)


def regret_slope(regret_curves: np.ndarray, max_points: int = 256) -> dict:
    """Log-log slope of the mean cumulative regret over runs (sqrt(T) regret gives 0.5).

    Args:
        regret_curves: `(B, T)` cumulative regret of the runs that count; the fit uses the
            second half of the steps, at ``max_points`` evenly spaced steps at most.

    Returns:
        ``{"mean": slope of the mean curve, "median": slope of the median curve, "sem":
        bootstrap standard error, "ci95": percentile bootstrap interval (runs resampled),
        "runs"}``.
    """
    B, T = regret_curves.shape
    nan = math.nan
    if B == 0 or T < 4:
        return {"mean": nan, "sem": nan, "median": nan, "ci95": [nan, nan], "runs": int(B)}
    steps = np.unique(np.linspace(T // 2, T - 1, min(max_points, T - T // 2)).astype(int))
    t, curves = steps + 1.0, regret_curves[:, steps]  # curve[:, i] is the regret after i+1 steps
    mean = float(loglog_slope(curves.mean(0), t))
    median = float(loglog_slope(np.median(curves, 0), t))
    sem, ci = nan, [nan, nan]
    if B > 1 and math.isfinite(mean):
        def slope_of_resample(index, axis=-1):
            return loglog_slope(curves[index].mean(-2), t)

        res = bootstrap(np.arange(B), slope_of_resample, method="percentile",
                        n_resamples=BOOTSTRAP_RESAMPLES, batch=200,
                        rng=np.random.default_rng(BOOTSTRAP_SEED))
        sem, ci = res.standard_error, [res.low, res.high]
    return {"mean": mean, "sem": sem, "median": median, "ci95": ci, "runs": int(B)}
