"""Input checks shared by the control code. Each failure names the argument and what it got."""

from __future__ import annotations

import torch

from bcr_torch.errors import InputError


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


def broadcast_batch(names_and_tensors: dict[str, torch.Tensor], core_dims: int = 2) -> torch.Size:
    """Broadcast the leading dims of several tensors; raise naming them if they do not broadcast."""
    shapes = {k: v.shape[: v.dim() - core_dims] for k, v in names_and_tensors.items()}
    try:
        return torch.broadcast_shapes(*shapes.values())
    except RuntimeError:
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
    """Symmetric positive (semi-)definite up to round-off scaled by the matrix norm."""
    check_symmetric(M, name)
    low = torch.linalg.eigvalsh(0.5 * (M + M.mT)).min(dim=-1).values
    tol = _round_off_tol(M)
    bad = (low <= tol) if strict else (low < -tol)
    if bad.any():
        kind = "positive definite" if strict else "positive semi-definite"
        raise InputError(f"{name} must be {kind}; smallest eigenvalue {low.min().item():.3g}")
