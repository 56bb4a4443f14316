"""Batched particle filter with systematic resampling and Liu-West rejuvenation.

Hand-written because Pyro's ``SMCFilter`` keeps one weight vector (it cannot batch
independent runs) and its systematic resampler can return index N in float32.
"""

from __future__ import annotations

import math

import torch

from inference._linalg import robust_cholesky
from inference.base import Filter
from inference.errors import InferenceInputError

__all__ = ["ParticleFilter", "systematic_resample"]


def systematic_resample(weights: torch.Tensor, uniform: torch.Tensor) -> torch.Tensor:
    """Ancestor indices `(*batch, P)` for normalised float64 weights `(*batch, P)`.

    ``uniform`` `(*batch, 1)` is one U[0, 1) draw per run. The last CDF entry is set to 1
    and indices are clamped to P - 1, so round-off can never produce index P.
    """
    num = weights.shape[-1]
    cdf = torch.cumsum(weights, dim=-1)
    cdf[..., -1] = 1.0
    positions = (uniform + torch.arange(num, dtype=weights.dtype, device=weights.device)) / num
    return torch.searchsorted(cdf, positions).clamp_(max=num - 1)


def _weighted_moments(
    particles: torch.Tensor, weights: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean `(*b, d)` and covariance `(*b, d, d)` of particles `(*b, P, d)`, weights `(*b, P)`."""
    w = weights.to(particles.dtype)
    mean = torch.einsum("...p,...pd->...d", w, particles)
    centred = particles - mean.unsqueeze(-2)
    cov = centred.transpose(-1, -2) @ (centred * w.unsqueeze(-1))
    return mean, 0.5 * (cov + cov.transpose(-1, -2))


class ParticleFilter(Filter):
    """Sequential importance resampling over theta, vectorised over runs.

    State: particles `(*batch, P, d)` and float64 log-weights `(*batch, P)`. Each update:
    drift (every particle takes a random-walk step ``N(0, Omega)``), reweight by the model's
    log-likelihood, and, in runs whose effective sample size fell below
    ``ess_threshold * P``, systematic resampling followed by Liu-West rejuvenation: each
    resampled particle is shrunk towards the weighted mean, ``a x + (1 - a) mean``, and jittered
    with ``N(0, (1 - a^2) C)``, C the weighted covariance, which keeps the cloud's mean and
    covariance and restores particle diversity (without it a static parameter degenerates to a
    handful of distinct values). ``a = (3 delta - 1) / (2 delta)`` (Liu & West 2001).

    Backend options:
        num_particles: P (default 1000).
        ess_threshold: resample when ESS < ess_threshold * P (default 0.5).
        discount: Liu-West delta in (1/3, 1] (default 0.8, measured best of 0.8-0.99 on a
            linear-Gaussian check); 1 disables rejuvenation.
        seed / generator: the filter's own random stream (initial draw, drift noise,
            resampling, jitter); saved in ``state_dict``.
    """

    name = "pf"

    def __init__(
        self,
        model,
        prior_mean,
        prior_cov,
        drift=None,
        batch_shape=None,
        num_particles: int = 1000,
        ess_threshold: float = 0.5,
        discount: float = 0.8,
        seed: int = 0,
        generator: torch.Generator | None = None,
    ):
        if not isinstance(num_particles, int) or num_particles < 2:
            raise InferenceInputError(f"num_particles: expected an int >= 2, got {num_particles!r}")
        if not 0.0 <= float(ess_threshold) <= 1.0:
            raise InferenceInputError(f"ess_threshold: expected in [0, 1], got {ess_threshold!r}")
        if not 1.0 / 3.0 < float(discount) <= 1.0:
            raise InferenceInputError(f"discount: expected in (1/3, 1], got {discount!r}")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise InferenceInputError(
                f"generator: expected a torch.Generator or None, got {type(generator).__name__}"
            )
        self.num_particles = num_particles
        self.ess_threshold = float(ess_threshold)
        self.discount = float(discount)
        self.shrinkage = (3.0 * self.discount - 1.0) / (2.0 * self.discount)
        self.generator = generator if generator is not None else torch.Generator().manual_seed(seed)
        super().__init__(model, prior_mean, prior_cov, drift, batch_shape)

    # ------------------------------------------------------------------ state
    def _randn(self, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=self.generator, dtype=self.dtype).to(self.device)

    def _initial_state(self, mean, cov):
        tril = torch.linalg.cholesky(cov)
        noise = self._randn(*mean.shape[:-1], self.num_particles, mean.shape[-1])
        particles = mean.unsqueeze(-2) + noise @ tril.transpose(-1, -2)
        log_weights = torch.full(
            particles.shape[:-1], -math.log(self.num_particles), dtype=torch.float64,
            device=self.device,
        )
        return {"particles": particles, "log_weights": log_weights}

    @property
    def particles(self) -> torch.Tensor:
        """`(*batch, P, d)`."""
        return self._state["particles"]

    @property
    def weights(self) -> torch.Tensor:
        """Normalised float64 weights `(*batch, P)`."""
        return torch.softmax(self._state["log_weights"], dim=-1)

    @property
    def effective_sample_size(self) -> torch.Tensor:
        """1 / sum w^2, `(*batch,)` float64."""
        return 1.0 / (self.weights**2).sum(-1)

    @property
    def mean(self) -> torch.Tensor:
        return _weighted_moments(self.particles, self.weights)[0]

    @property
    def covariance(self) -> torch.Tensor:
        return _weighted_moments(self.particles, self.weights)[1]

    def _extra_state(self):
        return {"generator_state": self.generator.get_state()}

    def _load_extra_state(self, extra):
        self.generator.set_state(extra["generator_state"])

    # ------------------------------------------------------------------ algorithm
    def _step(self, state, observation, context, drift_cov):
        particles, log_weights = state["particles"], state["log_weights"]
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        if drift_cov is not None:
            tril = robust_cholesky(drift_cov.expand(*batch, d, d))
            particles = particles + self._randn(*batch, num, d) @ tril.transpose(-1, -2)
        old_mean = _weighted_moments(particles, log_weights.exp())[0]
        log_lik = self.model.log_likelihood(observation, particles, context).to(torch.float64)
        log_weights = torch.log_softmax(log_weights + log_lik, dim=-1)
        weights = log_weights.exp()
        mean, cov = _weighted_moments(particles, weights)
        ess = 1.0 / (weights**2).sum(-1)
        resample = ess < self.ess_threshold * num  # (*batch,)
        if bool(resample.any()):
            uniform = torch.rand(*batch, 1, generator=self.generator, dtype=torch.float64)
            ancestors = systematic_resample(weights, uniform.to(self.device))
            chosen = torch.gather(particles, -2, ancestors.unsqueeze(-1).expand(*batch, num, d))
            if self.discount < 1.0:
                a = self.shrinkage
                jitter_tril = math.sqrt(1.0 - a * a) * robust_cholesky(cov)
                jitter = self._randn(*batch, num, d) @ jitter_tril.transpose(-1, -2)
                chosen = a * chosen + (1.0 - a) * mean.unsqueeze(-2) + jitter
            particles = torch.where(resample[..., None, None], chosen, particles)
            uniform_log_w = torch.full_like(log_weights, -math.log(num))
            log_weights = torch.where(resample[..., None], uniform_log_w, log_weights)
        # The adaptive drift's "K nu" is approximated by the change of the posterior mean.
        return {"particles": particles, "log_weights": log_weights}, mean - old_mean

    def _sample(self, generator, sample_shape):
        batch, (num, d) = self._batch_shape, self.particles.shape[-2:]
        count = max(1, math.prod(sample_shape))
        flat_weights = self.weights.reshape(-1, num)
        index = torch.multinomial(flat_weights, count, replacement=True, generator=generator)
        flat_particles = self.particles.reshape(-1, num, d)
        draws = torch.gather(flat_particles, 1, index.unsqueeze(-1).expand(-1, count, d))
        draws = draws.transpose(0, 1).reshape(*sample_shape, *batch, d)  # (count, B, d)
        return draws
