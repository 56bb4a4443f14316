"""The compiled CPU kernel of the Kalman filter's Kronecker step: build, cache, load, choose.

``csrc/kalman.cpp`` registers the torch operator ``inference_kalman::kron_step``
(``torch.library``): the whole :class:`~inference.kalman.KalmanFilter` step for a
:class:`~inference.models.KroneckerObservation` (predict with the drift covariance, H P, S and
the innovation from P's rows weighted by z, Cholesky of S, the symmetric downdate,
symmetrise), fused per run. It is compiled on first use and cached by
:mod:`inference._cpp_build` (``torch.utils.cpp_extension``, a C++ compiler and ninja; cache in
``$XDG_CACHE_HOME/bcr-torch`` or ``~/.cache/bcr-torch``, ``BCR_TORCH_CACHE`` overrides).

It applies to float64 CPU filters with a KroneckerObservation; everything else (float32
included) runs the pure-torch step. ``BCR_KALMAN_BACKEND`` chooses: ``auto`` (default: the
kernel where it applies, else torch), ``torch`` (never the kernel), ``cpp`` (the kernel where
it applies, raising if it cannot be built). When the torch path runs because of the variable
or a failed build, one warning says so, once per process.
"""

from __future__ import annotations

from pathlib import Path

import torch

from inference import _cpp_build
from inference.errors import InferenceInputError

SOURCE = Path(__file__).parent / "csrc" / "kalman.cpp"
NAME = "inference_kalman"

KERNEL = _cpp_build.CompiledKernel(
    NAME, SOURCE, "kalman", "BCR_KALMAN_BACKEND", "Kalman kernel",
    "the Kalman filter runs its pure-torch step", "inference", InferenceInputError)
cache_dir, load, backend, available = (KERNEL.cache_dir, KERNEL.load, KERNEL.backend,
                                       KERNEL.available)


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
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One fused Kalman step for ``y = Theta z + xi``, ``theta = vec(Theta)`` row-major.

    Args:
        mean: `(*b, d)`; cov: `(*b, d, d)`; drift_cov: `(d, d)`, `(*b, d, d)` or None;
        noise_cov: `(k, k)` or `(*b, k, k)`; z: `(*b, c)`; y: `(*b, k)`, d = k c; float64
        on the CPU.

    Returns:
        ``(new mean (*b, d), new cov (*b, d, d), mean shift (*b, d))``; a run whose S is not
        numerically positive definite is NaN in all three.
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
    )
    new_mean, new_cov, shift = torch.ops.inference_kalman.kron_step(*args)
    return new_mean.view(*batch, d), new_cov.view(*batch, d, d), shift.view(*batch, d)
