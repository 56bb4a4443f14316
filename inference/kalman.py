"""Exact Kalman filter for :class:`~inference.models.LinearObservation` models."""

from __future__ import annotations

import torch

from inference._linalg import batched_mv, symmetrize
from inference.base import GaussianFilter
from inference.errors import InferenceInputError
from inference.models import LinearObservation

__all__ = ["KalmanFilter"]


class KalmanFilter(GaussianFilter):
    """Exact posterior of a random-walk parameter under a linear-Gaussian observation.

    The covariance update is in Joseph form, ``P = (I - K H) P (I - K H)^T + K R K^T``, then
    symmetrised: it stays symmetric positive semi-definite over long runs (tested over 10^5
    steps). Same constructor and protocol as every :class:`~inference.base.Filter`; ``model``
    must be a :class:`~inference.models.LinearObservation`.
    """

    name = "kalman"

    def __init__(self, model, prior_mean, prior_cov, drift=None, batch_shape=None):
        if not isinstance(model, LinearObservation):
            raise InferenceInputError(
                f"model: KalmanFilter needs a LinearObservation, got {type(model).__name__} "
                "(use 'ukf', 'pf' or 'svi' for nonlinear models)"
            )
        super().__init__(model, prior_mean, prior_cov, drift, batch_shape)

    def _step(self, state, observation, context, drift_cov):
        mean, cov = state["mean"], state["cov"]
        if drift_cov is not None:
            cov = cov + drift_cov
        h = self.model.matrix(context).to(self.dtype)  # (*b, k, d)
        r = self.model.noise_covariance(self.dtype, self.device)
        h_t = h.transpose(-1, -2).contiguous()  # batched matmul is slow on transposed views
        hp = h @ cov  # (*b, k, d); P is symmetric so (P H^T)^T = H P
        innovation_cov = symmetrize(h @ hp.transpose(-1, -2) + r)  # (*b, k, k)
        s_inv = torch.cholesky_inverse(torch.linalg.cholesky(innovation_cov))
        gain = hp.transpose(-1, -2) @ s_inv  # (*b, d, k) = P H^T S^-1
        gain_t = gain.transpose(-1, -2).contiguous()
        innovation = observation - batched_mv(h, mean)
        shift = batched_mv(gain, innovation)
        # Joseph form (I - K H) P (I - K H)^T + K R K^T, multiplied through the thin
        # (d, k) factors so no d x d x d product is needed.
        a_p = cov - gain @ hp  # (I - K H) P
        new_cov = a_p - (a_p @ h_t) @ gain_t + (gain @ r) @ gain_t
        return {"mean": mean + shift, "cov": symmetrize(new_cov)}, shift
