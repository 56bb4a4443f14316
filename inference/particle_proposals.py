"""Proposals of the particle filter, as small objects (as the moves, :mod:`.particle_moves`).

A proposal is the filter's adapted step: it moves the cloud to ``theta_t`` and reweights it
using the new observation, for the runs where that keeps enough particles; the runs it leaves
(and every run under :class:`Bootstrap`) go to the tempered resample-move step.

* :class:`LocallyOptimal`: ``theta_t ~ p(theta_t | theta_{t-1}, y_t)`` exactly, weights
  ``p(y_t | theta_{t-1})``; for a ``LinearObservation`` under a drift.
* :class:`Linearized`: the same for the model linearised at the cloud's mean,
  importance-corrected; for a Gaussian-noise model under a drift (opt-in).
* :class:`Bootstrap`: no adapted step.

A proposal holds no state: it is handed the filter (its model, random stream, scratch
buffers, moves and helpers) at every call.
"""

from __future__ import annotations

import math

import torch

from bcr_torch.support.registry import Registry

from ._linalg import robust_cholesky
from ._workspace import Workspace
from .errors import InferenceInputError
from .models import LinearObservation, ObservationModel

__all__ = ["Bootstrap", "Linearized", "LocallyOptimal", "PROPOSALS", "Proposal"]


def _weighted_mean(particles: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Mean `(*b, d)` of particles `(*b, P, d)` with weights `(*b, P)`."""
    w = weights.to(particles.dtype)
    return (w.unsqueeze(-2) @ particles).squeeze(-2)


def _weighted_moments(
    particles: torch.Tensor, weights: torch.Tensor, scratch: Workspace | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean `(*b, d)` and covariance `(*b, d, d)` of particles `(*b, P, d)`, weights `(*b, P)`;
    ``scratch`` (CPU) holds the cloud-sized temporary."""
    w = weights.to(particles.dtype)
    mean = torch.einsum("...p,...pd->...d", w, particles)
    # One pass and one cloud-sized temporary: sqrt(w) (x - mean), then its Gram matrix
    # (a fresh 19 MB tensor per pass costs more in page faults than the pass itself).
    out = None
    if scratch is not None and particles.device.type == "cpu":
        out = scratch.take("centred cloud", particles.shape, particles.dtype)
    scaled = torch.sub(particles, mean.unsqueeze(-2), out=out).mul_(w.sqrt().unsqueeze(-1))
    cov = scaled.transpose(-1, -2) @ scaled
    return mean, 0.5 * (cov + cov.transpose(-1, -2))


class Proposal:
    """Interface: ``proposal(pf, particles, log_weights, observation, context, drift_cov,
    target, threshold, cloud_shift=True)``.

    Args:
        pf: the :class:`~inference.particle.ParticleFilter` taking the step (its model, dtype,
            device, kernel, random stream, scratch buffers, moves and helpers).
        particles: `(*b, P, d)` the cloud before the step; log_weights: `(*b, P)` float64,
            normalised.
        observation: `(*b, k)`; context: `(*b, c)`.
        drift_cov: Omega `(*b, d, d)`.
        target: the exact tempered posterior (a ``GaussianTarget`` or ``HistoryTarget``) for
            the move after a resampling, or None.
        threshold: the ESS below which a run is resampled (``ess_threshold * P``); a run whose
            ESS would fall below ``pf.ess_floor * threshold`` is left to the tempered step.
        cloud_shift: compute the adaptive drift's shift from the cloud (False: the caller has
            the exact one).

    Returns ``(particles (*b, P, d), log_weights (*b, P), adapted (*b,) bool, resampled (*b,)
    int64, shift (*b, d) or None)``: the runs not ``adapted`` come back unchanged and go to
    the tempered step; ``shift`` is the gain times the innovation of the cloud's predicted
    observation (the Robbins-Monro drift adapts on it), None unless ``pf`` has an adaptive
    drift and ``cloud_shift``.

    ``adapts`` False (:class:`Bootstrap`): the filter skips the call and tempers every run.
    """

    name = "proposal"
    adapts = True

    @classmethod
    def applies(cls, model: ObservationModel, drift) -> bool:
        """Whether this proposal can take a step for ``model`` under ``drift`` (or None)."""
        return True

    @classmethod
    def check(cls, model: ObservationModel, drift) -> None:
        """:class:`InferenceInputError` unless :meth:`applies`."""

    def __repr__(self):
        return f"{type(self).__name__}()"

    def __call__(self, pf, particles, log_weights, observation, context, drift_cov, target,
                 threshold, cloud_shift=True):
        raise NotImplementedError


class Bootstrap(Proposal):
    """No adapted step: the particles drift by ``N(0, Omega)`` and every run takes the tempered
    resample-move step. Applies to any model, with or without a drift."""

    name = "bootstrap"
    adapts = False

    def __call__(self, pf, particles, log_weights, observation, context, drift_cov, target,
                 threshold, cloud_shift=True):
        """Every run left to the tempered step: the cloud unchanged, nothing adapted."""
        batch = particles.shape[:-2]
        none = torch.zeros(batch, dtype=torch.bool, device=particles.device)
        return particles, log_weights, none, none.to(torch.int64), None


class LocallyOptimal(Proposal):
    """The fully adapted step: weights times ``p(y_t | theta_{t-1})``; where the ESS falls
    below ``threshold`` systematic resampling by those weights; then every particle drawn
    from ``p(theta_t | theta_{t-1}, y_t)``; after a resampling, :attr:`pf.move` on the exact
    posterior. Runs whose ESS would fall below ``ess_floor * threshold`` (an observation far
    more informative than the drift, e.g. the first ones from a broad prior) are left to
    the tempered step and come back unchanged.

    Needs a ``LinearObservation`` (``H = model.matrix(context)``) and a drift. ``shift`` is
    ``K (y - H mean)``, the gain times the innovation of the cloud's weighted mean.
    """

    name = "locally-optimal"

    @classmethod
    def applies(cls, model, drift) -> bool:
        return isinstance(model, LinearObservation) and drift is not None

    @classmethod
    def check(cls, model, drift) -> None:
        if not cls.applies(model, drift):
            raise InferenceInputError(
                "proposal: 'locally-optimal' needs a LinearObservation model and a drift "
                "(without drift the proposal cannot move a particle); use 'bootstrap' or 'auto'"
            )

    def __call__(self, pf, particles, log_weights, observation, context, drift_cov, target,
                 threshold, cloud_shift=True):
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        h = pf.model.matrix(context).to(pf.dtype)  # (*b, k, d)
        r = pf.model.noise_covariance(pf.dtype, pf.device)
        h_omega = h @ drift_cov  # (*b, k, d)
        # S = L L^T, (*b, k, k)
        s_tril = robust_cholesky(h_omega @ h.transpose(-1, -2) + r, kernel=pf.kernel)
        gain_t = torch.cholesky_solve(h_omega, s_tril)  # K^T = S^-1 H Omega, (*b, k, d)
        residual = observation.unsqueeze(-2) - particles @ h.transpose(-1, -2)  # (*b, P, k)
        white = torch.linalg.solve_triangular(s_tril, residual.transpose(-1, -2), upper=False)
        log_w = torch.log_softmax(log_weights - 0.5 * white.square().sum(-2).to(torch.float64),
                                  dim=-1)
        shift = None
        if pf._adaptive_drift and cloud_shift:
            # The cloud's own Kalman gain and innovation: C = cov + Omega predicted from the
            # cloud's moments, shift = C H^T (H C H^T + R)^-1 (y - H mean).
            cloud_mean, cloud_cov = _weighted_moments(particles, log_weights.exp())
            cloud_innovation = observation - (h @ cloud_mean.unsqueeze(-1)).squeeze(-1)
            shift = _cloud_gain_shift(pf, cloud_cov, drift_cov, h, r, cloud_innovation)
        ess = 1.0 / torch.exp(torch.logsumexp(2.0 * log_w, dim=-1))
        adapted = ess >= pf.ess_floor * threshold
        resample = adapted & (ess < threshold)
        unchanged = particles  # the input cloud, before any resampling
        fresh = bool(resample.any())
        if fresh:
            flat_index = pf._ancestor_rows(log_w, resample)
            particles = particles.reshape(-1, d).index_select(0, flat_index).reshape(
                *batch, num, d)
            log_w = torch.where(resample[..., None], -math.log(num), log_w)
        moved = self._draw(pf, particles, observation, h, gain_t, drift_cov, fresh)
        if fresh and target is not None:
            moved = self._move_resampled(pf, moved, resample, target)
        if not bool(adapted.all()):
            # ``moved`` is this step's own tensor: the few runs left to the tempered step are
            # copied back into it (a where over the whole cloud cost ~10 ms a late update).
            rows = (~adapted).reshape(-1).nonzero().squeeze(-1)
            flat = moved.reshape(-1, num, d)
            flat.index_copy_(0, rows, unchanged.reshape(-1, num, d).index_select(0, rows))
            log_w = torch.where(adapted[..., None], log_w, log_weights)
        return moved, log_w, adapted, resample.to(torch.int64), shift

    @staticmethod
    def _draw(pf, particles, observation, h, gain_t, drift_cov, fresh):
        """Every particle drawn from ``p(theta_t | theta_{t-1}, y_t)`` `(*b, P, d)`: ``(theta +
        omega) + K (y - H (theta + omega) - v)``, ``omega ~ N(0, Omega)``, ``v ~ N(0, R)``
        (drawn in that order); ``fresh``: ``particles`` is this step's own copy (resampled),
        written in place."""
        batch, (num, d), k = particles.shape[:-2], particles.shape[-2:], h.shape[-2]
        omega_tril = robust_cholesky(drift_cov, kernel=pf.kernel)
        r_tril = pf.model.noise_scale_tril(pf.dtype, pf.device)  # (k, k) or (*b, k, k)
        # Each cloud-sized temporary costs a pass plus its page faults, more than the
        # arithmetic: the drift is added in place where the cloud is already a fresh copy
        # (resampled), and the gain's correction accumulates in place (baddbmm). The runs left
        # to the tempered step get their particles back from ``unchanged`` at the end.
        perturbed = pf._add_drift_noise(particles, omega_tril, in_place=fresh)
        v = pf._correlated_noise(r_tril, *batch, num, k)
        innovation = observation.unsqueeze(-2) - perturbed @ h.transpose(-1, -2) - v
        return perturbed.reshape(-1, num, d).baddbmm_(
            innovation.reshape(-1, num, k), gain_t.expand(*batch, k, d).reshape(-1, k, d),
        ).reshape(perturbed.shape)

    @staticmethod
    def _move_resampled(pf, moved, resample, target):
        """:attr:`pf.move` on the exact posterior for the runs ``resample`` `(*b,)` of the
        step's own cloud ``moved`` `(*b, P, d)` (equal weights), written back into it."""
        batch, (num, d) = moved.shape[:-2], moved.shape[-2:]
        rows = resample.reshape(-1).nonzero().squeeze(-1)
        every = bool(resample.all())
        flat = moved.reshape(-1, num, d)
        if every:
            sub = flat
        else:  # the move's input only (its result is copied back at once): a kept buffer
            out = None if flat.device.type != "cpu" else pf._scratch.take(
                "resampled runs", (len(rows), num, d), flat.dtype)
            sub = torch.index_select(flat, 0, rows, out=out)
        mean, cov = _weighted_moments(sub, torch.full(sub.shape[:-1], 1.0 / num,
                                                      dtype=torch.float64), pf._scratch)
        power = torch.ones(rows.shape, dtype=torch.float64, device=pf.device)
        sub = pf.move(sub, mean, robust_cholesky(cov, kernel=pf.kernel),
                      target.rows(rows, len(batch)), power, pf.generator,
                      **pf._move_out(sub))
        return (sub if every else flat.index_copy_(0, rows, sub)).reshape(moved.shape)


class Linearized(Proposal):
    """The adapted step for a nonlinear model: the locally optimal proposal of the model
    linearised at the cloud's mean (``H`` its Jacobian there, one per run, so the proposal
    covariance is shared), importance-corrected: ``w *= p(y | theta_t) p(theta_t |
    theta_{t-1}) / q(theta_t | theta_{t-1})``. Where the ESS falls below ``threshold``:
    systematic resampling and :class:`~inference.particle_moves.ConditionalRandomWalkMH` on
    each particle's new value given its own previous one. Runs below ``ess_floor *
    threshold`` go to the tempered step.

    Needs a Gaussian-noise model (the default ``observe``) and a drift.
    """

    name = "linearized"

    @classmethod
    def applies(cls, model, drift) -> bool:
        return type(model).observe is ObservationModel.observe and drift is not None

    @classmethod
    def check(cls, model, drift) -> None:
        if not cls.applies(model, drift):
            raise InferenceInputError(
                "proposal: 'linearized' needs a Gaussian-noise model (the default observe) and "
                "a drift; use 'bootstrap' or 'auto'")

    def __call__(self, pf, particles, log_weights, observation, context, drift_cov, target,
                 threshold, cloud_shift=True):
        num = particles.shape[-2]
        weights = log_weights.exp()
        cloud_mean, cloud_cov = _weighted_moments(particles, weights)
        h = pf.model.jacobian(cloud_mean, context).to(pf.dtype)  # (*b, k, d)
        r = pf.model.noise_covariance(pf.dtype, pf.device)
        predicted = pf.model.predict(particles, context)  # (*b, P, k)
        moved, omega_tril, log_ratio = self._draw(pf, particles, observation, predicted, h, r,
                                                  drift_cov)
        increment = pf._log_likelihood(observation, moved, context) + log_ratio
        # A particle whose weight is not a number (an overflow far out in the tails) gets none.
        increment = torch.where(torch.isnan(increment), -math.inf, increment)
        log_w = torch.log_softmax(log_weights + increment, dim=-1)
        ess = 1.0 / torch.exp(torch.logsumexp(2.0 * log_w, dim=-1))
        # Runs with no finite weight left (ess NaN) go to the tempered step.
        adapted = (ess >= pf.ess_floor * threshold) & torch.isfinite(moved).all(-1).all(-1)
        resample = adapted & (ess < threshold)
        if bool(resample.any()):
            moved = self._resample_and_move(pf, particles, moved, log_w, resample, observation,
                                            context, omega_tril)
            log_w = torch.where(resample[..., None], -math.log(num), log_w)
        shift = None
        if pf._adaptive_drift and cloud_shift:  # the RM innovation from the cloud, linearised
            innovation = observation - (weights.to(pf.dtype).unsqueeze(-2)
                                        @ predicted).squeeze(-2)
            shift = _cloud_gain_shift(pf, cloud_cov, drift_cov, h, r, innovation)
        if bool(adapted.all()):  # the usual late update: no copies
            return moved, log_w, adapted, resample.to(torch.int64), shift
        particles = torch.where(adapted[..., None, None], moved, particles)
        log_weights = torch.where(adapted[..., None], log_w, log_weights)
        return particles, log_weights, adapted, resample.to(torch.int64), shift

    @staticmethod
    def _draw(pf, particles, observation, predicted, h, r, drift_cov):
        """The linearised locally optimal draw and its importance correction: ``(moved (*b, P,
        d), omega_tril (*b, d, d), log p(theta_t | theta_{t-1}) - log q(theta_t |
        theta_{t-1}) (*b, P)`` float64, up to constants), the drift's normals drawn before the
        noise's."""
        batch, (num, d), k = particles.shape[:-2], particles.shape[-2:], h.shape[-2]
        h_omega = h @ drift_cov
        s_cov = h_omega @ h.transpose(-1, -2) + r
        s_tril = robust_cholesky(s_cov, kernel=pf.kernel)
        gain_t = torch.cholesky_solve(h_omega, s_tril)  # K^T, (*b, k, d)
        omega_tril = robust_cholesky(drift_cov, kernel=pf.kernel)
        r_tril = pf.model.noise_scale_tril(pf.dtype, pf.device)  # (k, k) or (*b, k, k)
        omega = pf._correlated_noise(omega_tril, *batch, num, d).to(pf.dtype)
        v = pf._correlated_noise(r_tril, *batch, num, k).to(pf.dtype)
        centre = particles + (observation.unsqueeze(-2) - predicted) @ gain_t  # proposal means
        moved = centre + omega - (omega @ h.transpose(-1, -2) + v) @ gain_t
        sigma = drift_cov - gain_t.transpose(-1, -2) @ s_cov @ gain_t
        sigma_tril = robust_cholesky(0.5 * (sigma + sigma.transpose(-1, -2)), kernel=pf.kernel)
        log_ratio = (-0.5 * _white_square(moved - particles, omega_tril)
                     + 0.5 * _white_square(moved - centre, sigma_tril))  # log p/q, up to constants
        return moved, omega_tril, log_ratio

    @staticmethod
    def _resample_and_move(pf, particles, moved, log_w, resample, observation, context,
                           omega_tril):
        """Systematic resampling of the runs ``resample`` `(*b,)` by ``log_w`` `(*b, P)`, then
        :attr:`pf.conditional_move` on each resampled particle's new value given its
        ancestor's previous one (``particles``): the new cloud `(*b, P, d)`."""
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        flat_index = pf._ancestor_rows(log_w, resample)

        def pick(x):
            return x.reshape(-1, d).index_select(0, flat_index).reshape(*batch, num, d)

        previous, chosen = pick(particles), pick(moved)
        rows = resample.reshape(-1).nonzero().squeeze(-1)

        def sub(x):
            return x.reshape(-1, *x.shape[len(batch):])[rows]

        new_mean, new_cov = _weighted_moments(moved, log_w.exp())
        z_rows = sub(context)
        y_rows = sub(observation)

        def log_likelihood(theta):
            return pf._log_likelihood(y_rows, theta, z_rows, rows)

        shifted = pf.conditional_move(
            sub(chosen), sub(previous), sub(omega_tril), log_likelihood,
            robust_cholesky(sub(new_cov), kernel=pf.kernel), pf.generator)
        return chosen.reshape(-1, num, d).index_copy(0, rows, shifted).reshape(*batch, num, d)


def _white_square(x: torch.Tensor, tril: torch.Tensor) -> torch.Tensor:
    """``|L^-1 x|^2`` per particle, `(*b, P)` float64, for x `(*b, P, d)`, L ``tril``."""
    solved = torch.linalg.solve_triangular(tril, x.transpose(-1, -2), upper=False)
    return solved.square().sum(-2).to(torch.float64)


def _cloud_gain_shift(pf, cloud_cov, drift_cov, h, r, innovation):
    """``C H^T (H C H^T + R)^-1 innovation`` `(*b, d)`, C = ``cloud_cov + drift_cov`` the
    cloud's covariance predicted by the drift: the Kalman gain of the cloud's moments times
    the innovation `(*b, k)`."""
    c_h = (cloud_cov + drift_cov) @ h.transpose(-1, -2)  # (*b, d, k)
    c_tril = robust_cholesky(h @ c_h + r, kernel=pf.kernel)
    return (c_h @ torch.cholesky_solve(innovation.unsqueeze(-1), c_tril)).squeeze(-1)


#: Proposals by name, for configs (``proposal = "linearized"``); ``"auto"`` is resolved by the
#: filter (locally optimal where it applies, else bootstrap).
PROPOSALS: Registry[type[Proposal]] = Registry(
    "proposal", InferenceInputError,
    {"locally-optimal": LocallyOptimal, "linearized": Linearized, "bootstrap": Bootstrap})
