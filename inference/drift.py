"""Drift models: how the parameter random-walks between observations.

``theta_{t+1} = theta_t + omega_t``, ``omega_t ~ N(0, Omega)`` (paper eq. 2). ``Omega`` is either
fixed (:class:`RandomWalkDrift`) or adapted per run by a Robbins-Monro innovation update
(:class:`RobbinsMonroDrift`). A drift is stateless; any per-run state (the adapted ``Omega``)
lives in the filter's state dict so checkpoints and masks treat it like everything else.
"""

from __future__ import annotations

import torch

from bcr_torch.support.checks import number_in

from .errors import InferenceInputError

__all__ = ["Drift", "RandomWalkDrift", "RobbinsMonroDrift"]


def _as_cov(cov, name: str) -> torch.Tensor:
    cov = torch.as_tensor(cov)
    if not cov.is_floating_point():
        cov = cov.to(torch.get_default_dtype())
    if cov.dim() < 2 or cov.shape[-1] != cov.shape[-2]:
        raise InferenceInputError(
            f"{name}: expected shape (d, d) or (*batch, d, d), got {tuple(cov.shape)}"
        )
    if not bool(torch.isfinite(cov).all()):
        raise InferenceInputError(f"{name}: expected finite entries, got non-finite values")
    if not torch.allclose(cov, cov.transpose(-1, -2), atol=1e-10):
        raise InferenceInputError(f"{name}: expected a symmetric matrix, got an asymmetric one")
    lowest = torch.linalg.eigvalsh(cov.to(torch.float64)).min()
    scale = float(cov.abs().max()) if cov.numel() else 0.0
    if float(lowest) < -1e-10 * max(scale, 1.0):
        raise InferenceInputError(
            f"{name}: expected a positive semi-definite matrix, got smallest eigenvalue "
            f"{float(lowest):.3g}"
        )
    return cov


def _check_param_dim(cov: torch.Tensor, name: str, param_dim: int) -> None:
    if cov.shape[-1] != param_dim:
        raise InferenceInputError(
            f"{name}: expected shape (*batch, {param_dim}, {param_dim}), got {tuple(cov.shape)}"
        )


class Drift:
    """Interface. ``state`` is a dict of per-run tensors with leading dims ``batch_shape``."""

    def initial_state(
        self, batch_shape: torch.Size, param_dim: int, dtype: torch.dtype, device: torch.device
    ) -> dict[str, torch.Tensor]:
        """Per-run drift state (may be empty)."""
        return {}

    def covariance(self, state: dict[str, torch.Tensor]) -> torch.Tensor:
        """Omega `(*batch, d, d)` or `(d, d)` for the coming prediction step."""
        raise NotImplementedError

    def adapt(
        self, state: dict[str, torch.Tensor], mean_shift: torch.Tensor | None
    ) -> dict[str, torch.Tensor]:
        """State after an update whose posterior-mean change was ``mean_shift`` `(*batch, d)`
        (None from a filter whose drift does not adapt)."""
        return state

    @property
    def innovation_step(self) -> float | None:
        """alpha where :meth:`adapt` is ``drift_cov <- (1 - alpha) drift_cov + alpha s s^T``
        (a backend's fused step may then apply it itself), else None."""
        return None


class RandomWalkDrift(Drift):
    """Fixed random-walk covariance Omega `(d, d)` or `(*batch, d, d)`, symmetric PSD."""

    def __init__(self, cov: torch.Tensor):
        self.cov = _as_cov(cov, "cov")

    def __repr__(self) -> str:
        return f"RandomWalkDrift(cov of shape {tuple(self.cov.shape)})"

    def initial_state(self, batch_shape, param_dim, dtype, device):
        _check_param_dim(self.cov, "drift.cov", param_dim)
        return {}

    def covariance(self, state):
        return self.cov  # stateless: each filter casts it to its dtype (Filter does)


class RobbinsMonroDrift(Drift):
    """Per-run adapted Omega: ``Omega <- (1 - alpha) Omega + alpha (K nu)(K nu)^T``.

    ``K nu`` (gain times innovation) equals the change of the posterior mean in a Kalman/UKF
    update; the particle filter and SVI use that change too (there it is an approximation of
    the gain-weighted innovation). The paper uses alpha = 0.05.

    Args:
        initial_cov: Omega at t = 0, `(d, d)` or `(*batch, d, d)`, symmetric PSD.
        alpha: step size in (0, 1].
    """

    def __init__(self, initial_cov: torch.Tensor, alpha: float = 0.05):
        self.initial_cov = _as_cov(initial_cov, "initial_cov")
        self.alpha = number_in(alpha, "alpha", 0.0, 1.0)

    def __repr__(self) -> str:
        return f"RobbinsMonroDrift(alpha={self.alpha})"

    def initial_state(self, batch_shape, param_dim, dtype, device):
        _check_param_dim(self.initial_cov, "drift.initial_cov", param_dim)
        cov = self.initial_cov.to(dtype=dtype, device=device)
        return {"drift_cov": cov.expand(*batch_shape, param_dim, param_dim).clone()}

    def covariance(self, state):
        return state["drift_cov"]

    @property
    def innovation_step(self) -> float | None:
        # A subclass that changes adapt() is not plain Robbins-Monro: no fused shortcut.
        return self.alpha if type(self).adapt is RobbinsMonroDrift.adapt else None

    def adapt(self, state, mean_shift):
        cov = state["drift_cov"]
        if cov.dim() == 3 and mean_shift.dim() == 2 and self.alpha < 1.0:
            # One fused op on the usual flat batch (B, d, d) instead of four full passes (beta
            # = 0 at alpha = 1 would make baddbmm ignore cov, NaN included: the general path).
            return {"drift_cov": torch.baddbmm(cov, mean_shift.unsqueeze(-1),
                                               mean_shift.unsqueeze(-2), beta=1.0 - self.alpha,
                                               alpha=self.alpha)}
        outer = mean_shift.unsqueeze(-1) * mean_shift.unsqueeze(-2)
        return {"drift_cov": (1.0 - self.alpha) * cov + self.alpha * outer}
