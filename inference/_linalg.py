"""Small batched linear-algebra helpers shared by the backends."""

from __future__ import annotations

import torch

from . import _kalman_kernel

__all__ = ["symmetrize", "cholesky_ex", "robust_cholesky", "is_positive_definite", "batched_mv"]


def symmetrize(a: torch.Tensor) -> torch.Tensor:
    """(A + A^T) / 2 for `(*batch, d, d)`; keeps round-off from breaking symmetry."""
    return torch.add(a, a.transpose(-1, -2)).mul_(0.5)  # the same numbers, one temporary less


def is_positive_definite(a: torch.Tensor) -> bool:
    """True when every matrix of a symmetric `(*batch, d, d)` tensor is positive definite."""
    if not bool(torch.isfinite(a).all()):
        return False
    if not torch.allclose(a, a.transpose(-1, -2), rtol=1e-5, atol=1e-8 * float(a.abs().max())):
        return False
    _, info = torch.linalg.cholesky_ex(a)
    return bool((info == 0).all())


def cholesky_ex(a: torch.Tensor, kernel: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.linalg.cholesky_ex(a)`` for symmetric `(*batch, d, d)`: ``(L, info (*batch,))``.

    float64 CPU matrices without gradients go through the compiled factorisation
    (:func:`inference._kalman_kernel.cholesky`, the same numbers to round-off, faster on
    batches of small matrices), except that a matrix without a factor gets LAPACK's
    partial factor and info; the rest, or ``kernel="torch"``, through torch (``kernel``: as
    every filter takes it, None for the process default).
    """
    if _kalman_kernel.applies(kernel, a, fits=a.dim() >= 2):
        factor, info = _kalman_kernel.cholesky(a)
        bad = info != 0
        if bool(bad.any()):
            # A matrix without a factor gets LAPACK's partial factor (what robust_cholesky
            # returns when no jitter helps; it depends on the elimination order); only those
            # matrices, so that the others do not depend on their neighbours.
            factor[bad], info[bad] = torch.linalg.cholesky_ex(a[bad])
        return factor, info
    return torch.linalg.cholesky_ex(a)


def robust_cholesky(a: torch.Tensor, max_tries: int = 6,
                    kernel: str | None = None) -> torch.Tensor:
    """Lower Cholesky factor `(*batch, d, d)` of a symmetric PSD `(*batch, d, d)`.

    Matrices that round-off made slightly indefinite get a growing diagonal jitter
    (1e-12, 1e-10, ... times their mean diagonal); only those matrices are touched.
    ``kernel``: as :func:`cholesky_ex`.
    """
    factor, info = cholesky_ex(a, kernel)
    if bool((info == 0).all()):
        return factor
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    scale = a.diagonal(dim1=-2, dim2=-1).abs().mean(-1).clamp_min(1e-300)[..., None, None]
    jitter = 1e-12
    for _ in range(max_tries):
        bad = (info != 0)[..., None, None]
        retry, retry_info = cholesky_ex(a + jitter * scale * eye, kernel)
        factor = torch.where(bad, retry, factor)
        info = torch.where(info != 0, retry_info, info)
        if bool((info == 0).all()):
            return factor
        jitter *= 100.0
    return factor


def batched_mv(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """A v for A `(*batch, n, d)` and v `(*batch, d)` -> `(*batch, n)`."""
    return (a @ v.unsqueeze(-1)).squeeze(-1)
