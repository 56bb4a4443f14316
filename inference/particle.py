"""Batched particle filter: adaptive likelihood tempering, systematic resampling, Liu-West moves.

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

_MOVES = ("auto", "liu-west", "mh")


def _has_quadratic_likelihood(model) -> bool:
    """Does ``model`` override ``quadratic_log_likelihood`` (exact sufficient statistics)?"""
    from inference.models import ObservationModel

    own = type(model).quadratic_log_likelihood
    return own is not ObservationModel.quadratic_log_likelihood


def systematic_resample(weights: torch.Tensor, uniform: torch.Tensor) -> torch.Tensor:
    """Ancestor indices `(*batch, P)` for normalised float64 weights `(*batch, P)`.

    ``uniform`` `(*batch, 1)` is one U[0, 1) draw per run; the positions are
    ``(uniform + j) / P``. The last CDF entry is set to 1 and indices are clamped to P - 1,
    so round-off can never produce index P. Computed by counting rather than a search:
    ``c_i = #{j : (u + j) / P <= cdf_i} = floor(P cdf_i - u) + 1`` and the ancestor of
    position j is ``#{i : c_i <= j}``, a histogram of ``c`` and a cumulative sum (O(P) per
    run; ``searchsorted`` is ~4x slower here). Indices come out sorted.
    """
    num = weights.shape[-1]
    cdf = torch.cumsum(weights, dim=-1)
    cdf[..., -1] = 1.0
    counts = torch.floor(cdf * num - uniform).add_(1.0).clamp_(0, num).to(torch.int64)
    hist = torch.zeros(*weights.shape[:-1], num + 1, dtype=torch.int64, device=weights.device)
    hist.scatter_add_(-1, counts, torch.ones_like(counts))
    return torch.cumsum(hist[..., :num], dim=-1).clamp_(max=num - 1)


def _weighted_mean(particles: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Mean `(*b, d)` of particles `(*b, P, d)` with weights `(*b, P)`."""
    w = weights.to(particles.dtype)
    return (w.unsqueeze(-2) @ particles).squeeze(-2)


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
    """Sequential Monte Carlo over theta, vectorised over runs, with adaptive tempering.

    State: particles `(*batch, P, d)` and float64 log-weights `(*batch, P)`. Each update:

    1. drift: every particle takes a random-walk step ``N(0, Omega)``;
    2. tempered reweighting: the likelihood ``p(y | theta)`` is applied in powers
       ``phi_1 + phi_2 + ... = 1``, each chosen per run (log-space bisection) so that the
       effective sample size after the stage is ``ess_threshold * P``; a run whose whole
       remaining likelihood keeps ESS above that takes it in one stage;
    3. after every intermediate stage (and after the last one if ESS fell below the
       threshold): systematic resampling, then Liu-West rejuvenation, each particle shrunk
       towards the weighted mean, ``a x + (1 - a) mean``, and jittered with
       ``N(0, (1 - a^2) C)``, C the weighted covariance of the cloud before resampling, so
       the cloud keeps its mean and covariance and regains distinct values. The likelihood is
       re-evaluated at the moved particles before the next stage.

    Without tempering one informative observation of a 24-d parameter leaves an ESS of about
    one particle, and a static parameter then degenerates to a handful of values (a plain
    bootstrap filter stalls). ``a = (3 delta - 1) / (2 delta)`` (Liu & West 2001).

    Backend options:
        num_particles: P (default 1000).
        ess_threshold: target ESS fraction of a tempering stage and the resampling trigger
            (default 0.5).
        discount: Liu-West delta in (1/3, 1] (default 0.8); 1 disables rejuvenation.
        tempering: split an informative likelihood into stages (default True); False is the
            classic one-stage SIR filter with Liu-West moves.
        max_stages: cap on the tempering stages per update (default 100); the last one takes
            whatever likelihood is left.
        seed / generator: the filter's own random stream (initial draw, drift noise,
            resampling, jitter); saved in ``state_dict``.

    Gaussian draws for the drift and the jitter are made in float32 and promoted (torch's
    float64 normal sampler is ~5x slower on CPU and these perturbations need no more bits).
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
        tempering: bool = True,
        max_stages: int = 100,
        move: str = "auto",
        mh_steps: int = 2,
        seed: int = 0,
        generator: torch.Generator | None = None,
    ):
        if not isinstance(num_particles, int) or num_particles < 2:
            raise InferenceInputError(f"num_particles: expected an int >= 2, got {num_particles!r}")
        if not 0.0 < float(ess_threshold) < 1.0:
            raise InferenceInputError(f"ess_threshold: expected in (0, 1), got {ess_threshold!r}")
        if not 1.0 / 3.0 < float(discount) <= 1.0:
            raise InferenceInputError(f"discount: expected in (1/3, 1], got {discount!r}")
        if not isinstance(max_stages, int) or max_stages < 1:
            raise InferenceInputError(f"max_stages: expected an int >= 1, got {max_stages!r}")
        if move not in _MOVES:
            raise InferenceInputError(f"move: expected one of {list(_MOVES)}, got {move!r}")
        if not isinstance(mh_steps, int) or mh_steps < 1:
            raise InferenceInputError(f"mh_steps: expected an int >= 1, got {mh_steps!r}")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise InferenceInputError(
                f"generator: expected a torch.Generator or None, got {type(generator).__name__}"
            )
        exact_available = drift is None and _has_quadratic_likelihood(model)
        if move == "mh" and not exact_available:
            raise InferenceInputError(
                "move: 'mh' needs a static parameter (drift=None) and a model with "
                "quadratic_log_likelihood (e.g. LinearObservation); use 'liu-west' or 'auto'"
            )
        self.move = "mh" if move == "mh" or (move == "auto" and exact_available) else "liu-west"
        self.mh_steps = mh_steps
        self.num_particles = num_particles
        self.ess_threshold = float(ess_threshold)
        self.discount = float(discount)
        self.tempering = bool(tempering)
        self.max_stages = max_stages
        self.shrinkage = (3.0 * self.discount - 1.0) / (2.0 * self.discount)
        self.generator = generator if generator is not None else torch.Generator().manual_seed(seed)
        #: tempering stages used by each run in the last update, `(*batch,)` int64.
        self.last_stages = None
        super().__init__(model, prior_mean, prior_cov, drift, batch_shape)

    # ------------------------------------------------------------------ state
    def _randn(self, *shape: int) -> torch.Tensor:
        noise = torch.randn(*shape, generator=self.generator, dtype=torch.float32)
        return noise.to(device=self.device, dtype=self.dtype)

    def _initial_state(self, mean, cov):
        tril = torch.linalg.cholesky(cov)
        noise = torch.randn(
            *mean.shape[:-1], self.num_particles, mean.shape[-1], generator=self.generator,
            dtype=self.dtype,
        ).to(self.device)
        particles = mean.unsqueeze(-2) + noise @ tril.transpose(-1, -2)
        log_weights = torch.full(
            particles.shape[:-1], -math.log(self.num_particles), dtype=torch.float64,
            device=self.device,
        )
        state = {"particles": particles, "log_weights": log_weights}
        if self.move == "mh":
            # Accumulated log-posterior -theta^T A theta / 2 + b^T theta, started at the prior.
            precision = torch.cholesky_inverse(tril)
            state["stat_a"] = precision
            state["stat_b"] = (precision @ mean.unsqueeze(-1)).squeeze(-1)
        return state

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
        return _weighted_mean(self.particles, self.weights)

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
        old_mean = _weighted_mean(particles, log_weights.exp())
        threshold = self.ess_threshold * num
        target = None
        if self.move == "mh":
            a_t, b_t = self.model.quadratic_log_likelihood(observation, context)
            a_t, b_t = a_t.expand(*batch, d, d), b_t.expand(*batch, d)
            target = (state["stat_a"], state["stat_b"], a_t, b_t)
        remaining = torch.ones(batch, dtype=torch.float64, device=self.device)
        stages = torch.zeros(batch, dtype=torch.int64, device=self.device)
        for stage in range(self.max_stages):
            log_lik = self.model.log_likelihood(observation, particles, context)
            log_lik = log_lik.to(torch.float64)
            active = remaining > 0
            if self.tempering and stage + 1 < self.max_stages:
                power = _increment_active(log_weights, log_lik, remaining, active, threshold)
            else:
                power = remaining
            log_weights = torch.log_softmax(log_weights + power.unsqueeze(-1) * log_lik, dim=-1)
            remaining = torch.where(power >= remaining, 0.0, remaining - power)
            stages = stages + active.to(torch.int64)
            ess = 1.0 / torch.exp(torch.logsumexp(2.0 * log_weights, dim=-1))
            resample = active & ((remaining > 0) | (ess < threshold))
            if bool(resample.any()):
                particles, log_weights = self._resample_move_subset(
                    particles, log_weights, resample, target, 1.0 - remaining
                )
            if not bool((remaining > 0).any()):
                break
        self.last_stages = stages
        mean = _weighted_mean(particles, log_weights.exp())
        # The adaptive drift's "K nu" is approximated by the change of the posterior mean.
        new_state = {"particles": particles, "log_weights": log_weights}
        if target is not None:
            new_state["stat_a"] = state["stat_a"] + a_t
            new_state["stat_b"] = state["stat_b"] + b_t
        return new_state, mean - old_mean

    def _resample_move_subset(self, particles, log_weights, resample, target, power):
        """:meth:`_resample_move` computed only on the runs that resample (often a few)."""
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        if bool(resample.all()):
            return self._resample_move(particles, log_weights, resample, target, power)
        flat = resample.reshape(-1)
        rows = flat.nonzero().squeeze(-1)
        flat_particles = particles.reshape(-1, num, d)
        flat_log_w = log_weights.reshape(-1, num)

        def pick(x, trailing):
            return None if x is None else x.reshape(-1, *trailing)[rows]

        sub_target = None
        if target is not None:
            sub_target = tuple(pick(x, x.shape[len(batch):]) for x in target)
        sub_power = None if power is None else pick(power, ())
        moved, moved_log_w = self._resample_move(
            flat_particles[rows], flat_log_w[rows], torch.ones_like(rows, dtype=torch.bool),
            sub_target, sub_power,
        )
        flat_particles = flat_particles.index_copy(0, rows, moved)
        flat_log_w = flat_log_w.index_copy(0, rows, moved_log_w)
        return flat_particles.reshape(particles.shape), flat_log_w.reshape(log_weights.shape)

    def _resample_move(self, particles, log_weights, resample, target=None, power=None):
        """Systematic resampling, then a move, in the runs where ``resample`` `(*b,)`.

        The move is Liu-West jitter, or (``target`` given) ``mh_steps`` Metropolis-Hastings
        steps with an independent Gaussian proposal fitted to the weighted cloud, leaving the
        tempered posterior ``-theta^T (A + power A_t) theta / 2 + (b + power b_t)^T theta``
        invariant.
        """
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        weights = log_weights.exp()
        uniform = torch.rand(*batch, 1, generator=self.generator, dtype=torch.float64)
        ancestors = systematic_resample(weights, uniform.to(self.device))
        # Row gather on the flattened cloud (~2.5x faster than torch.gather over the last dim).
        offsets = torch.arange(0, ancestors.numel(), num, device=ancestors.device)
        flat_index = (ancestors.reshape(-1, num) + offsets.unsqueeze(-1)).reshape(-1)
        chosen = particles.reshape(-1, d).index_select(0, flat_index).reshape(*batch, num, d)
        if target is not None:
            mean, cov = _weighted_moments(particles, weights)
            chosen = self._mh_move(chosen, mean, robust_cholesky(cov), target, power)
        elif self.discount < 1.0:
            mean, cov = _weighted_moments(particles, weights)
            a = self.shrinkage
            jitter_tril = math.sqrt(1.0 - a * a) * robust_cholesky(cov)
            centre = ((1.0 - a) * mean).unsqueeze(-2)
            chosen = torch.baddbmm(
                (a * chosen + centre).reshape(-1, num, d),
                self._randn(*batch, num, d).reshape(-1, num, d),
                jitter_tril.transpose(-1, -2).reshape(-1, d, d),
            ).reshape(*batch, num, d)
        uniform_log_w = torch.full_like(log_weights, -math.log(num))
        if bool(resample.all()):  # the usual call (from _resample_move_subset): no copy
            return chosen, uniform_log_w
        particles = torch.where(resample[..., None, None], chosen, particles)
        return particles, torch.where(resample[..., None], uniform_log_w, log_weights)

    def _mh_move(self, particles, mean, tril, target, power):
        """Independence Metropolis-Hastings with proposal N(mean, tril tril^T), `(*b, P, d)`.

        Works in whitened coordinates ``z = L^-1 (theta - mean)``: with ``M = L^T Prec L``
        and ``g = L^T (lin - Prec mean)`` the log acceptance ratio needs only
        ``g^T z - z^T (M - I) z / 2`` per particle, a d x d quadratic form in float32 on the
        float32 proposal draws. ``M - I`` does not depend on the posterior's scale and is O(1)
        when the proposal fits the target (acceptance ~0.74 per sweep on the d = 24 point
        mass); float32 then perturbs a log ratio by ~1e-6 nats. A particle's new value
        ``mean + L z`` is formed once, after the last sweep, and only where a proposal was
        accepted; particles never accepted keep their exact values.
        """
        stat_a, stat_b, a_t, b_t = target
        p = power.to(particles.dtype)[..., None]
        prec = stat_a + p.unsqueeze(-1) * a_t  # (*b, d, d)
        lin = stat_b + p * b_t  # (*b, d)
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        tril_t = tril.transpose(-1, -2)
        whitened_prec = tril_t @ prec @ tril
        excess = 0.5 * (whitened_prec + whitened_prec.transpose(-1, -2))
        excess = excess - torch.eye(d, dtype=excess.dtype, device=excess.device)
        grad = lin - (prec @ mean.unsqueeze(-1)).squeeze(-1)
        grad = tril_t @ grad.unsqueeze(-1)  # (*b, d, 1)
        forms = torch.cat([excess, grad], dim=-1).to(torch.float32)  # one matmul for both

        def log_ratio(z):  # log pi(mean + L z) - log q(mean + L z) + const, float64 (*b, P)
            product = z @ forms
            quad = (product[..., :d] * z).sum(-1)
            return (product[..., d] - 0.5 * quad).to(torch.float64)

        # Whiten with an explicit L^-T (one d x d triangular solve per run, then one batched
        # matmul); solving for all P particles at once copies the cloud twice and is ~5x slower.
        eye = torch.eye(d, dtype=tril.dtype, device=tril.device).expand_as(tril)
        inv_tril_t = torch.linalg.solve_triangular(tril, eye, upper=False).transpose(-1, -2)
        current = ((particles - mean.unsqueeze(-2)) @ inv_tril_t).to(torch.float32)
        current_log_ratio = log_ratio(current)
        moved = torch.zeros(*batch, num, dtype=torch.bool, device=particles.device)
        for _ in range(self.mh_steps):
            noise = torch.randn(*batch, num, d, generator=self.generator, dtype=torch.float32)
            noise = noise.to(particles.device)
            proposal_log_ratio = log_ratio(noise)
            uniform = torch.rand(*batch, num, generator=self.generator, dtype=torch.float64)
            accept = uniform.to(self.device).log() < proposal_log_ratio - current_log_ratio
            current = torch.where(accept[..., None], noise, current)
            current_log_ratio = torch.where(accept, proposal_log_ratio, current_log_ratio)
            moved = moved | accept
        proposal = mean.unsqueeze(-2) + current.to(particles.dtype) @ tril_t
        return torch.where(moved[..., None], proposal, particles)

    def _sample(self, generator, sample_shape):
        batch, (num, d) = self._batch_shape, self.particles.shape[-2:]
        count = max(1, math.prod(sample_shape))
        flat_weights = self.weights.reshape(-1, num)
        index = torch.multinomial(flat_weights, count, replacement=True, generator=generator)
        flat_particles = self.particles.reshape(-1, num, d)
        draws = torch.gather(flat_particles, 1, index.unsqueeze(-1).expand(-1, count, d))
        draws = draws.transpose(0, 1).reshape(*sample_shape, *batch, d)  # (count, B, d)
        return draws


def _log_ess(log_weights: torch.Tensor, log_lik: torch.Tensor, power: torch.Tensor):
    """log ESS `(*b,)` of weights prop. to exp(log_weights + power log_lik), `(*b, P)`."""
    # One shared shift and one exp: 2 log sum e^a - log sum e^2a (the bisection's hot loop).
    a = torch.addcmul(log_weights, power.unsqueeze(-1), log_lik)
    shifted = (a - a.amax(dim=-1, keepdim=True)).exp_()
    first = shifted.sum(-1)
    second = shifted.square_().sum(-1)
    return 2.0 * first.log() - second.log()


def _increment_active(log_weights, log_lik, remaining, active, threshold):
    """:func:`_tempering_increment` computed only on the ``active`` runs (0 elsewhere)."""
    if bool(active.all()):
        return _tempering_increment(log_weights, log_lik, remaining, threshold)
    num = log_weights.shape[-1]
    rows = active.reshape(-1).nonzero().squeeze(-1)
    sub = _tempering_increment(
        log_weights.reshape(-1, num)[rows], log_lik.reshape(-1, num)[rows],
        remaining.reshape(-1)[rows], threshold,
    )
    power = torch.zeros_like(remaining).reshape(-1).index_copy(0, rows, sub)
    return power.reshape(remaining.shape)


def _tempering_increment(
    log_weights: torch.Tensor,
    log_lik: torch.Tensor,
    remaining: torch.Tensor,
    threshold: float,
    iterations: int = 14,
    smallest: float = 1e-12,
) -> torch.Tensor:
    """Per run, the largest power in (0, remaining] keeping ESS >= threshold, `(*b,)` float64.

    Bisection on log(power) between ``smallest * remaining`` and ``remaining`` (ESS falls
    monotonically with the power); the lower end of the final bracket is returned, so a
    stage never overshoots the threshold by more than the bracket's ratio
    (``(1/smallest)^(2^-iterations)``, 1.002 by default). Runs with nothing left get 0.
    """
    log_threshold = math.log(threshold)
    log_lik = torch.where(torch.isfinite(log_lik), log_lik, torch.finfo(log_lik.dtype).min / 4)
    done = _log_ess(log_weights, log_lik, remaining) >= log_threshold
    if bool((done | (remaining <= 0)).all()):  # every run takes all it has left
        return torch.where(remaining > 0, remaining, 0.0)
    safe = remaining.clamp_min(1e-300)
    low = safe.log() + math.log(smallest)
    high = safe.log()
    for _ in range(iterations):
        mid = 0.5 * (low + high)
        ok = _log_ess(log_weights, log_lik, mid.exp()) >= log_threshold
        low = torch.where(ok, mid, low)
        high = torch.where(ok, high, mid)
    power = torch.where(done, remaining, low.exp())
    return torch.where(remaining > 0, power, 0.0)
