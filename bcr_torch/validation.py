"""Input checks shared by the control code. Each failure names the argument and what it got."""

from __future__ import annotations

import numpy as np
import torch

from bcr_torch.errors import InputError

# The one home of these checks and their wording; their error is an InputError.
from bcr_torch.support.checks import int_at_least, number_in  # noqa: F401 - re-exported

# The dtypes the solves take (Cholesky, eigh and the Riccati kernels have no half precision).
FLOAT_DTYPES = (torch.float32, torch.float64)


def check_float_dtype(dtype: torch.dtype, name: str) -> None:
    """Refuse a dtype other than float32 and float64, naming ``name``."""
    if dtype not in FLOAT_DTYPES:
        raise InputError(f"{name}: expected dtype torch.float32 or torch.float64, got {dtype} "
                         "(the Cholesky and Riccati solves have no half precision)")


def as_tensor(value, name: str) -> torch.Tensor:
    """A floating tensor as it is; a numpy array or a (nested) list or tuple of numbers as a
    float64 tensor (the API boundary takes array-likes); anything else raises ``TypeError``
    naming ``name``, numbers that do not form an array an ``InputError``."""
    if isinstance(value, torch.Tensor):
        return check_tensor(value, name)
    if not isinstance(value, (np.ndarray, list, tuple)):
        raise TypeError(f"{name} must be a torch.Tensor, numpy array or nested list of "
                        f"numbers, got {type(value).__name__}")
    try:
        array = np.asarray(value)
        if array.dtype.kind not in "biuf":  # bool, integers, floats; not complex or objects
            raise TypeError
        array = array.astype(np.float64)
    except (TypeError, ValueError):
        text = repr(value)
        raise InputError(f"{name} must be real numbers in rows of equal length, got "
                         f"{text[:80] + ('...' if len(text) > 80 else '')}") from None
    return torch.from_numpy(array)


def check_tensor(value, name: str) -> torch.Tensor:
    """Return ``value`` if it is a floating tensor, else raise ``TypeError`` naming ``name``."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {value.dtype}")
    return value


def check_matrix(value: torch.Tensor, name: str, rows: int | None, cols: int | None,
                 labels: tuple[str, str] = ("r", "c")) -> None:
    """Check that ``value`` is ``(*batch, rows, cols)``; ``None`` leaves a size free and the
    message shows the matching label instead."""
    want = (f"(*batch, {rows if rows is not None else labels[0]}, "
            f"{cols if cols is not None else labels[1]})")
    if value.dim() < 2:
        raise InputError(f"{name} must have shape {want}, got {tuple(value.shape)}")
    r, c = value.shape[-2:]
    if (rows is not None and r != rows) or (cols is not None and c != cols):
        raise InputError(f"{name} must have shape {want}, got {tuple(value.shape)}")


def check_finite(value: torch.Tensor, name: str) -> None:
    if not torch.isfinite(value).all():
        raise InputError(f"{name} has non-finite entries (nan or inf)")


def check_all_finite(tensors: dict[str, torch.Tensor | None]) -> None:
    """One fused finiteness check of several tensors (one sync); on failure, name the first
    culprit as :func:`check_finite` does. ``None`` entries are skipped."""
    present = {k: v for k, v in tensors.items() if v is not None}
    if bool(torch.isfinite(torch.cat([v.detach().reshape(-1) for v in present.values()])).all()):
        return
    for name, t in present.items():
        check_finite(t, name)


def check_step_shapes(x, u, noise, n: int, m: int) -> None:
    """x `(*batch, n)`, u `(*batch, m)` and noise `(*batch, n)`, or an error naming the first
    that is not (a torch error would name neither the argument nor the plant's sizes)."""
    for name, value, size in (("x", x, n), ("u", u, m), ("noise", noise, n)):
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
        if value.dim() == 0 or value.shape[-1] != size:
            raise InputError(f"{name}: expected shape (*batch, {size}) for this plant (n = {n}, "
                             f"m = {m}), got {tuple(value.shape)}")


def broadcast_batch(names_and_tensors: dict[str, torch.Tensor], core_dims: int = 2) -> torch.Size:
    """Broadcast the leading dims of several tensors; raise naming them if they do not broadcast."""
    shapes = {k: v.shape[: v.dim() - core_dims] for k, v in names_and_tensors.items()}
    distinct = {s for s in shapes.values() if len(s)}
    if len(distinct) <= 1:  # one batch shape (or none): nothing to broadcast
        return next(iter(distinct), torch.Size())
    try:  # numpy's: torch.broadcast_shapes imports sympy (~0.5 s) on first use
        return torch.Size(np.broadcast_shapes(*shapes.values()))
    except ValueError:
        desc = ", ".join(f"{k} {tuple(s)}" for k, s in shapes.items())
        raise InputError(f"batch shapes do not broadcast: {desc}") from None


def _round_off_tol(M: torch.Tensor) -> torch.Tensor:
    """Per-element tolerance ``100 * n * eps * max(1, ||M||)``, scaled so large matrices pass."""
    n = M.shape[-1]
    scale = torch.linalg.matrix_norm(M, ord="fro").clamp_min(1.0)
    return 100 * n * torch.finfo(M.dtype).eps * scale


def check_symmetric(M: torch.Tensor, name: str) -> None:
    asym = torch.linalg.matrix_norm(M - M.mT, ord="fro")
    bad = asym > _round_off_tol(M)
    if bad.any():
        raise InputError(f"{name} must be symmetric; largest asymmetry ||{name} - {name}^T|| = "
                         f"{asym.max().item():.3g}")


def check_psd(M: torch.Tensor, name: str, strict: bool) -> None:
    """Symmetric positive (semi-)definite up to round-off scaled by the matrix norm.

    Decided by one batched Cholesky of ``sym(M) -+ tol I`` (it exists iff the smallest
    eigenvalue is above ``+tol`` for strict, ``-tol`` otherwise), several times cheaper than
    an eigenvalue solve; the eigenvalues are computed only for the message of a failure.
    """
    check_symmetric(M, name)
    tol = _round_off_tol(M)
    S = 0.5 * (M + M.mT)
    eye = torch.eye(M.shape[-1], dtype=M.dtype, device=M.device)
    _, info = torch.linalg.cholesky_ex(S + (-tol if strict else tol)[..., None, None] * eye)
    if bool((info != 0).any()):
        low = torch.linalg.eigvalsh(S).min(dim=-1).values
        kind = "positive definite" if strict else "positive semi-definite"
        raise InputError(f"{name} must be {kind}; smallest eigenvalue {low.min().item():.3g}")
