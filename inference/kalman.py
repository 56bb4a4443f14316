"""Exact Kalman filter for :class:`~inference.models.LinearObservation` models."""

from __future__ import annotations

import torch

from . import _kalman_kernel
from ._linalg import batched_mv, symmetrize
from .base import GaussianFilter
from .drift import RandomWalkDrift, RobbinsMonroDrift
from .errors import InferenceInputError
from .models import KroneckerObservation, LinearObservation

__all__ = ["KalmanFilter"]


class KalmanFilter(GaussianFilter):
    """Exact posterior of a random-walk parameter under a linear-Gaussian observation.

    The covariance update is the symmetric downdate ``P - W^T W`` with ``W = L^-1 H P``,
    ``S = L L^T`` (equal to ``P - K S K^T``), then symmetrised: it stays symmetric positive
    definite over long runs (tested over 10^4 steps by default, 10^5 with ``-m slow``).
    Same constructor and protocol as every :class:`~inference.base.Filter`; ``model``
    must be a :class:`~inference.models.LinearObservation`. A
    :class:`~inference.models.KroneckerObservation` takes a structured path that never
    builds H (same numbers to round-off); in float64 on the CPU that path runs as one
    compiled kernel (:mod:`inference._kalman_kernel`, ``kernel``), with this pure-torch step
    as the fallback.
    """

    name = "kalman"

    def __init__(self, model, prior_mean, prior_cov, drift=None, batch_shape=None, options=None,
                 *, kernel=None, **values):
        self._take_options(options, values, kernel)  # no options of its own
        if not isinstance(model, LinearObservation):
            raise InferenceInputError(
                f"model: KalmanFilter needs a LinearObservation, got {type(model).__name__} "
                "(use 'ukf', 'pf' or 'svi' for nonlinear models)"
            )
        super().__init__(model, prior_mean, prior_cov, drift, batch_shape)

    def compiled_operands(self):
        """The operands of a fused closed-loop step that runs this filter's compiled step
        (``bcr_torch.running.compiled_step``): ``(mean (B, d), cov (B, d, d), drift_cov (d, d)
        or (B, d, d) or None, alpha (the Robbins-Monro step) or None, noise_cov (k, k) or
        (B, k, k))``, contiguous; None where the compiled Kronecker step would not run (a
        float32 or non-Kronecker filter, ``kernel="torch"``, a flat batch other than one
        dimension, or a drift other than the library's random walk or Robbins-Monro)."""
        mean, cov = self._state["mean"], self._state["cov"]
        if mean.dim() != 2 or not _kalman_kernel.applies(
                self.kernel, mean, cov, fits=isinstance(self.model, KroneckerObservation)):
            return None
        if self.drift is not None and type(self.drift) not in (RandomWalkDrift,
                                                               RobbinsMonroDrift):
            return None  # a drift of its own: its adapt must run
        # The exact types above: Robbins-Monro's alpha is its own, the random walk's None.
        alpha = None if self.drift is None else self.drift.innovation_step
        keys = self._drift_keys()
        drift_cov = None if self.drift is None else self._drift_covariance(
            {key: self._state[key] for key in keys})
        noise = self.model.noise_covariance(self.dtype, self.device)
        return (mean.contiguous(), cov.contiguous(),
                None if drift_cov is None else drift_cov.contiguous(), alpha,
                noise.contiguous())

    def commit_compiled(self, mean: torch.Tensor, cov: torch.Tensor,
                        drift_cov: torch.Tensor | None, ok: torch.Tensor) -> None:
        """Take the state a fused step computed from :meth:`compiled_operands`: the new
        mean `(B, d)`, cov `(B, d, d)`, adapted drift `(B, d, d)` (None where the drift is not
        adapted) and ``ok`` `(B,)` (a run whose update was not finite kept its old state in
        those tensors, as :meth:`update` keeps it)."""
        state = {"mean": mean, "cov": cov}
        if drift_cov is not None:
            state["drift_cov"] = drift_cov
        self._state = state
        self.ok = ok
        self._after_commit()

    def _step(self, state, observation, context, drift_cov):
        mean, cov = state["mean"], state["cov"]
        if _kalman_kernel.applies(self.kernel, mean, cov,
                                  fits=isinstance(self.model, KroneckerObservation)):
            r = self.model.noise_covariance(self.dtype, self.device)
            # A Robbins-Monro drift is adapted inside the kernel (one pass less over the
            # (B, d, d) drift covariances), and the kernel tests its outputs' finiteness.
            alpha = None if self.drift is None else self.drift.innovation_step
            if alpha is not None and "drift_cov" not in state:
                alpha = None
            new_mean, new_cov, shift, drift, finite = _kalman_kernel.kron_step(
                mean, cov, drift_cov, r, context.to(self.dtype), observation, alpha)
            new_state = {"mean": new_mean, "cov": new_cov}
            if drift is not None:
                new_state["drift_cov"] = drift
            return new_state, shift, finite
        owned = drift_cov is not None  # cov is then a temporary of ours: downdate it in place
        if owned:
            cov = cov + drift_cov
        r = self.model.noise_covariance(self.dtype, self.device)
        if isinstance(self.model, KroneckerObservation):
            # H = kron(I_k, z^T): H P, H P H^T and H mean from P's rows weighted by z.
            z = context.to(self.dtype)
            hp, hph = self.model.project(cov, z)
            innovation = observation - self.model.predict_mean(mean, z)
        else:
            h = self.model.matrix(context).to(self.dtype)  # (*b, k, d)
            hp = h @ cov  # (*b, k, d); P is symmetric so (P H^T)^T = H P
            hph = hp @ h.transpose(-1, -2)
            innovation = observation - batched_mv(h, mean)
        # S = L L^T, (*b, k, k). cholesky_ex: a run whose S is not numerically positive
        # definite (an extreme context, a blown-up drift) gets NaN, so the commit in
        # Filter.update rejects that run alone and flags ok[run]; the others are untouched.
        chol, info = torch.linalg.cholesky_ex(hph + r)
        chol = torch.where((info != 0)[..., None, None], torch.nan, chol)
        # One triangular solve gives the whitened gain factor W = L^-1 H P and the whitened
        # innovation; then K nu = W^T L^-1 nu and K S K^T = W^T W (a symmetric rank-k downdate,
        # no d x d x d product, four batched matmuls in all).
        rhs = torch.cat([hp, innovation.unsqueeze(-1)], dim=-1)  # (*b, k, d + 1)
        solved = torch.linalg.solve_triangular(chol, rhs, upper=False)
        white, white_nu = solved[..., :-1], solved[..., -1:]
        shift = (white_nu.transpose(-1, -2) @ white).squeeze(-2)
        # P - W^T W. This update is memory-bound (each pass over the (B, d, d) covariances
        # costs more than all the small products together): fused, and in place where P is
        # our own temporary.
        wtw = (white.transpose(-1, -2), white)
        if cov.dim() != 3:
            new_cov = cov - wtw[0] @ wtw[1]
        elif owned:
            new_cov = cov.baddbmm_(*wtw, alpha=-1)
        else:
            new_cov = torch.baddbmm(cov, *wtw, alpha=-1)
        return {"mean": mean + shift, "cov": symmetrize(new_cov)}, shift
