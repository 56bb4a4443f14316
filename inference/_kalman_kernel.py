"""The compiled CPU kernel of the Kalman filter's Kronecker step: build, cache, load, choose.

``csrc/kalman.cpp`` registers three torch operators (``torch.library``):

* ``inference_kalman::kron_step``: the whole :class:`~inference.kalman.KalmanFilter` step for
  a :class:`~inference.models.KroneckerObservation` (predict with the drift covariance, H P,
  S and the innovation from P's rows weighted by z, Cholesky of S, the symmetric downdate,
  symmetrise, optionally the Robbins-Monro drift adaptation, and the per-run finiteness test
  of the commit), fused per run;
* ``inference_kalman::cholesky``: a batch of small Cholesky factorisations
  (:func:`inference._linalg.robust_cholesky` uses it where it applies);
* ``inference_kalman::gaussian_draw``: ``mean + cholesky(cov) z``, one draw per run
  (:meth:`inference.base.GaussianFilter.sample`).

They are compiled on first use and cached by :mod:`bcr_torch.support.cpp_build`
(``torch.utils.cpp_extension``, a C++ compiler and ninja; cache in ``$XDG_CACHE_HOME/bcr-torch``
or ``~/.cache/bcr-torch``, ``BCR_TORCH_CACHE`` overrides).

``kron_step`` applies to float64 CPU filters with a KroneckerObservation, the other two to
float64 CPU matrices without gradients; everything else (float32 included) runs the
pure-torch path. Each filter takes ``kernel="auto" | "cpp" | "torch"`` (see
:class:`~bcr_torch.support.cpp_build.CompiledKernel`); None (the default) takes the process default,
``BCR_KALMAN_BACKEND`` read once on first use (``auto`` when unset; the CLI checks it at start).
When the torch path runs because of the variable or a failed build, one warning says so, once
per process.
"""

from __future__ import annotations

from pathlib import Path

import torch

from bcr_torch.support import cpp_build as _cpp_build

from .errors import InferenceInputError

SOURCE = Path(__file__).parent / "csrc" / "kalman.cpp"
HEADER = SOURCE.parent / "kalman_core.h"  # the per-run arithmetic, shared with the loop kernel
NAME = "inference_kalman"

KERNEL = _cpp_build.CompiledKernel(
    NAME, SOURCE, "kalman", "BCR_KALMAN_BACKEND", "Kalman kernel",
    "the Kalman filter and the Cholesky factorisations run on torch", "inference",
    InferenceInputError, headers=(HEADER,))
cache_dir, load, applies = KERNEL.cache_dir, KERNEL.load, KERNEL.applies


def _batched(t: torch.Tensor, batch: torch.Size, n: int, shape: tuple[int, ...]) -> torch.Tensor:
    """``t`` `(*b, *shape)` or `(*shape)` as a contiguous `(1 or n, *shape)` operand."""
    if t.dim() == len(shape):
        return t.reshape(1, *shape).contiguous()
    return t.expand(*batch, *shape).reshape(n, *shape).contiguous()


def kron_step(
    mean: torch.Tensor,
    cov: torch.Tensor,
    drift_cov: torch.Tensor | None,
    noise_cov: torch.Tensor,
    z: torch.Tensor,
    y: torch.Tensor,
    alpha: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """One fused Kalman step for ``y = Theta z + xi``, ``theta = vec(Theta)`` row-major.

    Args:
        mean: `(*b, d)`; cov: `(*b, d, d)`; drift_cov: `(d, d)`, `(*b, d, d)` or None;
        noise_cov: `(k, k)` or `(*b, k, k)`; z: `(*b, c)`; y: `(*b, k)`, d = k c; float64
        on the CPU.
        alpha: the Robbins-Monro step of an adapted drift covariance (needs ``drift_cov``),
            or None to leave the drift alone.

    Returns:
        ``(new mean (*b, d), new cov (*b, d, d), mean shift (*b, d), adapted drift
        (1 - alpha) Omega + alpha s s^T (*b, d, d) or None, finite (*b,) bool)``: a run whose
        S is not numerically positive definite is NaN in its mean, cov and shift; ``finite``
        is False where any of the run's outputs is not finite.
    """
    batch, d, k, c = mean.shape[:-1], mean.shape[-1], y.shape[-1], z.shape[-1]
    n = batch.numel()
    args = (
        mean.reshape(n, d).contiguous(),
        cov.expand(*batch, d, d).reshape(n, d, d).contiguous(),
        None if drift_cov is None else _batched(drift_cov, batch, n, (d, d)),
        _batched(noise_cov, batch, n, (k, k)),
        z.expand(*batch, c).reshape(n, c).contiguous(),
        y.expand(*batch, k).reshape(n, k).contiguous(),
        None if alpha is None else float(alpha),
    )
    new_mean, new_cov, shift, drift, finite = torch.ops.inference_kalman.kron_step(*args)
    drift = None if alpha is None else drift.view(*batch, d, d)
    return (new_mean.view(*batch, d), new_cov.view(*batch, d, d), shift.view(*batch, d), drift,
            finite.view(batch))


def cholesky(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.linalg.cholesky_ex(a)`` for float64 CPU `(*b, d, d)`, compiled.

    Returns:
        ``(L (*b, d, d) lower, zeros above the diagonal; info (*b,) int32)``: info is 0 where
        the factor exists, else j + 1 for the first pivot j that is not positive, as in
        cholesky_ex (L is then incomplete, and not LAPACK's partial factor).
    """
    batch, d = a.shape[:-2], a.shape[-1]
    factor, info = torch.ops.inference_kalman.cholesky(a.reshape(batch.numel(), d, d)
                                                       .contiguous())
    return factor.view(*batch, d, d), info.view(batch)


def gaussian_draw(mean: torch.Tensor, cov: torch.Tensor,
                  z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``mean + L z`` with ``L = cholesky(cov)``, one draw per run, compiled (the factor stays
    in the run's scratch memory).

    Args:
        mean: `(*b, d)`; cov: `(*b, d, d)` symmetric; z: `(*b, d)` standard normals; float64
            on the CPU.

    Returns:
        ``(w (*b, d), info (*b,) int32)``: info as :func:`cholesky`; w is NaN where info != 0.
    """
    batch, d = mean.shape[:-1], mean.shape[-1]
    n = batch.numel()
    w, info = torch.ops.inference_kalman.gaussian_draw(
        mean.reshape(n, d).contiguous(), cov.reshape(n, d, d).contiguous(),
        z.reshape(n, d).contiguous())
    return w.view(*batch, d), info.view(batch)
