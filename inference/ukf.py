"""Unscented Kalman filter with scaled sigma points (Julier 2002; Wan & van der Merwe 2000)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bcr_torch.support.checks import int_at_least, number_in

from ._linalg import batched_mv, robust_cholesky, symmetrize
from .base import GaussianFilter
from .errors import InferenceInputError
from .options import BackendOptions

__all__ = ["SIGMA_POINT_PRESETS", "UKFOptions", "UnscentedKalmanFilter"]

#: name -> (alpha, beta, kappa), with lambda = alpha^2 (d + kappa) - d.
SIGMA_POINT_PRESETS: dict[str, tuple[float, float, float]] = {
    # Equal weights 1/(2d+1) for mean and covariance (lambda = 1/2): the paper's "un-weighted
    # average over sigma points", which it found robust on the direct (cost) model.
    "unweighted": (1.0, 0.0, 0.5),
    # Third-degree spherical-radial cubature rule (lambda = 0, centre weight 0).
    "cubature": (1.0, 0.0, 0.0),
    # The common textbook default; its centre weight is about -1e6 for d ~ 10.
    "standard": (1e-3, 2.0, 0.0),
}


def sigma_point_weights(
    d: int, alpha: float, beta: float, kappa: float
) -> tuple[float, torch.Tensor, torch.Tensor]:
    """Spread sqrt(d + lambda) and mean/covariance weights, each `(2d + 1,)` (float64)."""
    lam = alpha**2 * (d + kappa) - d
    if d + lam <= 0:
        raise InferenceInputError(
            f"alpha/kappa: expected d + lambda > 0, got d + lambda = {d + lam} (d={d})"
        )
    w = torch.full((2 * d + 1,), 1.0 / (2.0 * (d + lam)), dtype=torch.float64)
    wm, wc = w.clone(), w.clone()
    wm[0] = lam / (d + lam)
    wc[0] = lam / (d + lam) + (1.0 - alpha**2 + beta)
    return math.sqrt(d + lam), wm, wc


@dataclass(frozen=True)
class UKFOptions(BackendOptions):
    """The UKF's options (``posterior.options.ukf``).

    Attributes:
        preset: "unweighted" (default; equal weights, the paper's choice), "cubature" or
            "standard"; see :data:`SIGMA_POINT_PRESETS`.
        alpha, beta, kappa: finite numbers overriding the preset's values (None: the
            preset's).
        iterations: sigma-point linearisations per update (default 1, the UKF). More is the
            iterated posterior linearisation filter (Garcia-Fernandez, Svensson, Morelande &
            Sarkka 2015): each iteration fits the model by statistical linear regression on
            sigma points of the latest posterior, not of the prior, and updates the prior
            with that fit; an informative observation far out in the prior's tails is then
            linearised where the posterior is.
    """

    preset: str = "unweighted"
    alpha: float | None = None
    beta: float | None = None
    kappa: float | None = None
    iterations: int = 1

    def check(self) -> None:
        if self.preset not in SIGMA_POINT_PRESETS:
            raise InferenceInputError(
                f"preset: expected one of {sorted(SIGMA_POINT_PRESETS)}, got {self.preset!r}"
            )
        for name, value in zip(("alpha", "beta", "kappa"), SIGMA_POINT_PRESETS[self.preset],
                               strict=True):
            given = getattr(self, name)
            self._set(name, value if given is None else
                      number_in(given, name, -math.inf, math.inf, high_open=True))
        int_at_least(self.iterations, "iterations", 1)


class UnscentedKalmanFilter(GaussianFilter):
    """UKF over theta with an additive-noise observation model; options: :class:`UKFOptions`.

    On a :class:`~inference.models.LinearObservation` the update equals the Kalman update to
    round-off for any valid weights (tested to 1e-8).
    """

    name = "ukf"
    Options = UKFOptions

    def __init__(self, model, prior_mean, prior_cov, drift=None, batch_shape=None, options=None,
                 *, kernel=None, **values):
        opts = self._take_options(options, values, kernel)
        self.preset, self.alpha, self.beta, self.kappa = (opts.preset, opts.alpha, opts.beta,
                                                          opts.kappa)
        self.iterations = opts.iterations
        super().__init__(model, prior_mean, prior_cov, drift, batch_shape)
        spread, wm, wc = sigma_point_weights(self.param_dim, self.alpha, self.beta, self.kappa)
        self._spread = spread
        self._wm = wm.to(device=self.device, dtype=self.dtype)
        self._wc = wc.to(device=self.device, dtype=self.dtype)

    def sigma_points(self, mean: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
        """Sigma points `(*batch, 2d + 1, d)` of N(mean `(*batch, d)`, cov `(*batch, d, d)`)."""
        # Row i = column i of L.
        offsets = self._spread * robust_cholesky(cov, kernel=self.kernel).transpose(-1, -2)
        centre = mean.unsqueeze(-2)
        return torch.cat([centre, centre + offsets, centre - offsets], dim=-2)

    def _step(self, state, observation, context, drift_cov):
        mean, cov = state["mean"], state["cov"]
        if drift_cov is not None:
            cov = cov + drift_cov
        if self.iterations > 1:
            return self._iterated_step(mean, cov, observation, context)
        points = self.sigma_points(mean, cov)  # (*b, S, d)
        predicted = self.model.predict(points, context)  # (*b, S, k)
        y_mean = torch.einsum("s,...sk->...k", self._wm, predicted)
        dy = predicted - y_mean.unsqueeze(-2)
        dx = points - mean.unsqueeze(-2)
        weighted_dy = dy * self._wc[:, None]
        r = self.model.noise_covariance(self.dtype, self.device)
        p_yy = symmetrize(dy.transpose(-1, -2) @ weighted_dy + r)  # (*b, k, k)
        p_xy = dx.transpose(-1, -2) @ weighted_dy  # (*b, d, k)
        chol, info = torch.linalg.cholesky_ex(p_yy)
        # A run whose predicted spread is not finite/PD gets NaN here, so the shared commit
        # rejects that run's update (``ok`` False) and the other runs go on untouched.
        chol = torch.where((info == 0)[..., None, None], chol, torch.nan)
        gain = torch.cholesky_solve(p_xy.transpose(-1, -2), chol).transpose(-1, -2)
        shift = batched_mv(gain, observation - y_mean)
        new_cov = cov - gain @ p_yy @ gain.transpose(-1, -2)
        return {"mean": mean + shift, "cov": symmetrize(new_cov)}, shift

    def _iterated_step(self, mean, cov, observation, context):
        """The iterated posterior linearisation update of the predicted N(mean, cov):
        ``iterations`` statistical linear regressions ``y ~ A theta + c + e``, ``e ~ N(0,
        Lambda)``, on sigma points of the latest posterior, each followed by the Kalman update
        of the predicted prior with that fit (the first iteration is the UKF's update)."""
        r = self.model.noise_covariance(self.dtype, self.device)
        post_mean, post_cov = mean, cov
        for _ in range(self.iterations):
            points = self.sigma_points(post_mean, post_cov)
            predicted = self.model.predict(points, context)
            y_mean = torch.einsum("s,...sk->...k", self._wm, predicted)
            dy = (predicted - y_mean.unsqueeze(-2)) * self._wc[:, None]
            dx = points - post_mean.unsqueeze(-2)
            p_xy = dx.transpose(-1, -2) @ dy  # (*b, d, k)
            p_yy = (predicted - y_mean.unsqueeze(-2)).transpose(-1, -2) @ dy
            # A = P_xy^T P_xx^-1 with P_xx = post_cov (the sigma points reproduce it).
            slope = torch.linalg.solve(post_cov, p_xy).transpose(-1, -2)  # (*b, k, d)
            spread = symmetrize(p_yy - slope @ p_xy)  # Lambda, the fit's residual covariance
            a_cov = slope @ cov  # (*b, k, d)
            s_cov = symmetrize(a_cov @ slope.transpose(-1, -2) + spread + r)
            chol, info = torch.linalg.cholesky_ex(s_cov)
            chol = torch.where((info == 0)[..., None, None], chol, torch.nan)
            gain = torch.cholesky_solve(a_cov, chol).transpose(-1, -2)  # (*b, d, k)
            innovation = observation - y_mean - batched_mv(slope, mean - post_mean)
            post_mean = mean + batched_mv(gain, innovation)
            post_cov = symmetrize(cov - gain @ s_cov @ gain.transpose(-1, -2))
        return {"mean": post_mean, "cov": post_cov}, post_mean - mean
