"""Batched particle filter: the locally optimal proposal, adaptive likelihood tempering,
systematic resampling and rejuvenation moves (:mod:`inference.particle_moves`).

Hand-written because Pyro's ``SMCFilter`` keeps one weight vector (it cannot batch
independent runs) and its systematic resampler can return index N in float32.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bcr_torch.support.checks import generator_or_none, int_at_least, number_in, one_of

from ._linalg import robust_cholesky
from ._workspace import Workspace
from .base import Filter, temper
from .errors import InferenceInputError
from .history import HistoryTarget, initial_history, uses_history
from .models import has_quadratic_likelihood
from .options import BackendOptions, own_generator
from .particle_moves import (
    MOVES,
    ConditionalRandomWalkMH,
    ExactGaussianMH,
    GaussianTarget,
    HistoryMH,
    LiuWest,
    Move,
)

__all__ = ["ParticleFilter", "ParticleOptions", "systematic_resample"]


def systematic_resample(weights: torch.Tensor, uniform: torch.Tensor) -> torch.Tensor:
    """Ancestor indices `(*batch, P)` for normalised float64 weights `(*batch, P)`.

    ``uniform`` `(*batch, 1)` is one U[0, 1) draw per run; the positions are
    ``(uniform + j) / P``. The last CDF entry is set to 1 and indices are clamped to P - 1,
    so round-off can never produce index P. Computed by counting rather than a search:
    ``c_i = #{j : (u + j) / P <= cdf_i} = floor(P cdf_i - u) + 1`` and the ancestor of
    position j is ``#{i : c_i <= j}``, a histogram of ``c`` and a cumulative sum (O(P) per
    run; faster than ``searchsorted`` here). Indices come out sorted.
    """
    num = weights.shape[-1]
    cdf = torch.cumsum(weights, dim=-1)
    cdf[..., -1] = 1.0
    # NaN weights (a run whose likelihood broke down) give valid indices here; the run's NaN
    # log-weights then make the filter reject its update and flag it in ``ok``.
    positions = torch.nan_to_num(cdf * num - uniform, nan=0.0)
    counts = torch.floor(positions).add_(1.0).clamp_(0, num).to(torch.int64)
    hist = torch.zeros(*weights.shape[:-1], num + 1, dtype=torch.int64, device=weights.device)
    hist.scatter_add_(-1, counts, torch.ones_like(counts))
    return torch.cumsum(hist[..., :num], dim=-1).clamp_(max=num - 1)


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


@dataclass(frozen=True)
class ParticleOptions(BackendOptions):
    """The particle filter's options (``posterior.options.pf``).

    Attributes:
        num_particles: P (default 1000).
        ess_threshold: the resampling trigger and the ESS target of a tempering stage, as a
            fraction of P, in (0, 1) (default 0.5).
        proposal: ``"auto"`` (locally optimal where available, else bootstrap),
            ``"locally-optimal"``, ``"linearized"`` or ``"bootstrap"``.
        ess_floor: below ``ess_floor * ess_threshold * P`` after the adapted step's weights
            a run takes the tempered step instead, in (0, 1] (default 0.1).
        move: ``"auto"`` (``"exact-mh"`` where the model's likelihood is quadratic, else
            ``"liu-west"``), a name of :data:`~inference.particle_moves.MOVES`, or a
            :class:`~inference.particle_moves.Move` object.
        mh_steps: sweeps of the exact MH move (default 2); discount: Liu-West delta in
            (1/3, 1] (default 0.8). Used when ``move`` is given by name.
        tempering: split an informative likelihood into stages (default True).
        max_stages: cap on the tempering stages per update (default 100); a run that needs
            all of them (a gross outlier) has its update rejected and ``ok`` set False.
        seed / generator: the filter's own random stream (``generator`` wins over ``seed``);
            saved in ``state_dict``. ``seed=None`` (the default) is "not set": a filter made
            directly uses :data:`~inference.options.DEFAULT_SEED` (0) and never torch's
            global generator; in an experiment
            :meth:`~bcr_torch.controllers.posterior.PosteriorSpec.build` passes a seed drawn
            from the controller's own stream (a different one for every experiment seed and
            controller) unless ``posterior.options.pf.seed`` is set, which then wins.
    """

    num_particles: int = 1000
    ess_threshold: float = 0.5
    proposal: str = "auto"
    move: str | Move = "auto"
    mh_steps: int = 2
    discount: float = 0.8
    tempering: bool = True
    max_stages: int = 100
    ess_floor: float = 0.1
    seed: int | None = None
    generator: torch.Generator | None = None

    def check(self) -> None:
        int_at_least(self.num_particles, "num_particles", 2)
        self._set("ess_threshold", number_in(self.ess_threshold, "ess_threshold", 0.0, 1.0,
                                             high_open=True))
        int_at_least(self.max_stages, "max_stages", 1)
        self._set("ess_floor", number_in(self.ess_floor, "ess_floor", 0.0, 1.0))
        # Checked here, whatever the move, so a bad value never waits for a run that uses it.
        self._set("discount", number_in(self.discount, "discount", 1.0 / 3.0, 1.0,
                                        low_text="1/3"))
        generator_or_none(self.generator)
        if self.seed is not None:
            int_at_least(self.seed, "seed", 0)
        one_of(self.proposal, "proposal", _PROPOSALS)
        self._set("tempering", bool(self.tempering))


class ParticleFilter(Filter):
    """Sequential Monte Carlo over theta, vectorised over runs.

    State: particles `(*batch, P, d)`, float64 log-weights `(*batch, P)`, the resampling count
    per run and, where the model's log-likelihood is quadratic in theta (a
    ``LinearObservation``), the exact posterior's information-form statistics. Each update
    chooses per run between two steps that target the same posterior:

    1. **locally optimal (fully adapted) proposal** (``proposal="locally-optimal"``, the
       default for a ``LinearObservation`` under a drift): each particle moves by
       ``theta_t ~ p(theta_t | theta_{t-1}, y_t)``, a Gaussian with covariance
       ``Omega - K S K^T`` shared by the run's particles (``S = H Omega H^T + R``,
       ``K = Omega H^T S^-1``: one Cholesky of S per run and step), and is weighted by
       ``p(y_t | theta_{t-1}) = N(y_t; H theta_{t-1}, S)``; the draw is
       ``(theta + omega) + K (y - H (theta + omega) - v)``, ``omega ~ N(0, Omega)``,
       ``v ~ N(0, R)``, which has exactly that mean and covariance and never factorises the
       (possibly singular) ``Omega - K S K^T``. A run takes this step when the new weights
       keep ESS >= ``ess_floor * ess_threshold * P`` (below ``ess_threshold * P`` it is
       resampled first and rejuvenated by the exact MH move afterwards).
       ``proposal="linearized"`` (opt-in, for Gaussian-noise nonlinear models under a
       drift) does the same for the model linearised at the cloud's mean, importance-
       corrected, with :class:`~inference.particle_moves.ConditionalRandomWalkMH` after a
       resampling; with a small drift that move barely moves and the cloud degenerates, so
       it is not the default (docs/inference.md);
    2. otherwise **tempered resample-move** (and always for ``proposal="bootstrap"``): the
       particles drift by ``N(0, Omega)`` and the likelihood is applied in powers
       ``phi_1 + phi_2 + ... = 1``, each chosen per run (log-space bisection) so that ESS
       after the stage is ``ess_threshold * P``; after every intermediate stage (and after
       the last if ESS fell below the threshold) systematic resampling and a :class:`Move`
       (``ExactGaussianMH`` on the exact tempered posterior where the model allows it, else
       ``LiuWest``).

    The exact tempered posterior of the linear case, with or without drift, is
    ``p(theta_t | y_{1:t-1}) p(y_t | theta_t)^phi``: its prior part is the accumulated
    statistics ``A = P^-1``, ``b = P^-1 m`` widened by the drift (``P + Omega``), one d x d
    Cholesky per run and step. The likelihood is evaluated in closed form for Gaussian
    models (no Pyro trace in the loop); a model that overrides ``observe`` (a non-Gaussian
    likelihood) goes through its Pyro trace.

    Options: :class:`ParticleOptions`.

    Diagnostics (per run): :attr:`effective_sample_size`, :attr:`resample_count` (cumulative
    resampling events) and :attr:`last_stages` (tempering stages of the last update, 0 for a
    fully adapted step).

    Gaussian draws for the drift, the proposals and the jitter are made in float32 and
    promoted (torch's float64 normal sampler is much slower on CPU and these perturbations
    need no more bits).
    """

    name = "pf"
    Options = ParticleOptions

    def __init__(self, model, prior_mean, prior_cov, drift=None, batch_shape=None, options=None,
                 *, kernel=None, **values):
        from .models import LinearObservation, ObservationModel

        opts = self._take_options(options, values, kernel)
        num_particles, ess_threshold, proposal = (opts.num_particles, opts.ess_threshold,
                                                  opts.proposal)
        move, mh_steps, discount = opts.move, opts.mh_steps, opts.discount
        self.ess_floor = opts.ess_floor
        exact = has_quadratic_likelihood(model)
        # A static parameter of a model with feature statistics: the moves target the exact
        # full-history posterior (inference/history.py).
        self.history = uses_history(model, drift)
        self.move = _make_move(move, exact, mh_steps, discount, self.history)
        self.conditional_move = ConditionalRandomWalkMH(mh_steps)
        optimal = isinstance(model, LinearObservation) and drift is not None
        gaussian = type(model).observe is ObservationModel.observe
        linearizable = gaussian and drift is not None
        if proposal == "locally-optimal" and not optimal:
            raise InferenceInputError(
                "proposal: 'locally-optimal' needs a LinearObservation model and a drift "
                "(without drift the proposal cannot move a particle); use 'bootstrap' or 'auto'"
            )
        if proposal == "linearized" and not linearizable:
            raise InferenceInputError(
                "proposal: 'linearized' needs a Gaussian-noise model (the default observe) and "
                "a drift; use 'bootstrap' or 'auto'")
        if proposal == "auto":
            # The linearised proposal is opt-in: with a small drift its conditional MH barely
            # moves and the cloud degenerates (docs/inference.md has the measurements).
            proposal = "locally-optimal" if optimal else "bootstrap"
        self.proposal = proposal
        from .drift import Drift

        # Only an adaptive drift (Robbins-Monro) needs the innovation of each step.
        self._adaptive_drift = drift is not None and type(drift).adapt is not Drift.adapt
        self.exact = exact
        self.num_particles = num_particles
        self.ess_threshold = float(ess_threshold)
        self.tempering = opts.tempering
        self.max_stages = opts.max_stages
        self.generator = own_generator(opts.generator, opts.seed)
        #: tempering stages used by each run in the last update, `(*batch,)` int64.
        self.last_stages = None
        self._pending_stages = None
        self._scratch = Workspace()  # the step's cloud-sized temporaries, kept between updates
        super().__init__(model, prior_mean, prior_cov, drift, batch_shape)

    def _commit_step(self, observation, context, mask) -> None:
        # The base class promises that an update which raises leaves the filter as it was: the
        # random stream and the diagnostics included (the step draws as it goes).
        saved = self.generator.get_state()
        self._pending_stages = None
        try:
            super()._commit_step(observation, context, mask)
        except BaseException:
            self.generator.set_state(saved)
            raise

    def _after_commit(self) -> None:
        super()._after_commit()
        if self._pending_stages is not None:
            self.last_stages = self._pending_stages

    # ------------------------------------------------------------------ state
    def _correlated_noise(self, tril: torch.Tensor, *shape: int) -> torch.Tensor:
        """Draws ``L e`` `(*shape, d)`, e standard normal, for the factor ``tril`` `(*b, d, d)`
        or `(d, d)`: made and returned in float32 (the normals and their product with the
        factor); :meth:`_add_drift_noise` widens it exactly into a kept float64 buffer.
        These perturbations need no more bits (docs/inference.md: the accuracy is unchanged),
        and the product is the largest matrix product of a step, a full pass over the cloud."""
        noise = torch.randn(*shape, generator=self.generator, dtype=torch.float32)
        return noise.to(self.device) @ tril.to(torch.float32).transpose(-1, -2)

    def _drift_noise_into_scratch(self, tril: torch.Tensor, shape) -> torch.Tensor:
        """:meth:`_correlated_noise` `(*shape)` (the same draws and numbers) in the filter's
        scratch buffers: only for a perturbation added at once (it is overwritten next time).
        CPU only: elsewhere the draws are made on the CPU and moved, as before."""
        if self.device.type != "cpu" or tril.dim() != 3 or len(shape) != 3:
            return self._correlated_noise(tril, *shape)
        noise = torch.randn(shape, generator=self.generator, dtype=torch.float32,
                            out=self._scratch.take("drift normals", shape, torch.float32))
        return torch.matmul(noise, tril.to(torch.float32).transpose(-1, -2),
                            out=self._scratch.take("drift noise", shape, torch.float32))

    def _add_drift_noise(self, particles, tril, in_place: bool) -> torch.Tensor:
        """``particles + L e`` `(*b, P, d)` in the filter's dtype, e standard normal (drawn as
        :meth:`_correlated_noise`), the float32 perturbation widened exactly; written into
        ``particles`` where ``in_place`` (one cloud-sized temporary fewer: each costs its page
        faults, more than the pass that fills it)."""
        noise = self._drift_noise_into_scratch(tril, particles.shape)
        if noise.dtype != particles.dtype and noise.device.type == "cpu":
            # A mixed-dtype add widens its float32 operand into a fresh cloud-sized tensor
            # (torch's type promotion); widened into a kept buffer instead, the same numbers.
            noise = self._scratch.take("drift noise, widened", noise.shape,
                                       particles.dtype).copy_(noise)
        return particles.add_(noise) if in_place else particles + noise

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
        state = {"particles": particles, "log_weights": log_weights,
                 "resample_count": torch.zeros(mean.shape[:-1], dtype=torch.int64,
                                               device=self.device)}
        if self.history:
            state.update(initial_history(self.model, mean, cov))
        if self.exact:
            # The exact posterior -theta^T A theta / 2 + b^T theta, started at the prior.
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
    def resample_count(self) -> torch.Tensor:
        """Resampling events per run since the start, `(*batch,)` int64."""
        return self._state["resample_count"]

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
    def _closed_form_likelihood(self) -> bool:
        """Whether :meth:`_log_likelihood` is the closed-form Gaussian one (the model keeps
        the default ``observe``), which takes a subset of the runs by ``rows``."""
        from .models import ObservationModel

        return type(self.model).observe is ObservationModel.observe

    def _log_likelihood(self, observation, particles, context, rows=None):
        """log p(y | theta) up to a constant, `(*b, P)` float64, closed form if Gaussian;
        ``rows`` picks the flattened runs whose noise factors apply (a subset of the runs)."""
        if not self._closed_form_likelihood():
            return self.model.log_likelihood(observation, particles, context).to(torch.float64)
        residual = observation.unsqueeze(-2) - self.model.predict(particles, context)
        inv_tril = self._noise_inverse_tril()
        if rows is not None and inv_tril.dim() > 2:
            flat = inv_tril.expand(*self._batch_shape, *inv_tril.shape[-2:])
            inv_tril = flat.reshape(-1, *inv_tril.shape[-2:])[rows]
        white = residual @ inv_tril.transpose(-1, -2)
        return (-0.5 * white.square().sum(-1)).to(torch.float64)

    def _noise_inverse_tril(self):
        """L_R^-1, `(k, k)` or `(*b, k, k)`: its batch dims line up with those of `(*b, P, k)`
        rows in a matmul (the particle dim is the matrix row dim)."""
        tril = self.model.noise_scale_tril(self.dtype, self.device)
        eye = torch.eye(tril.shape[-1], dtype=tril.dtype, device=tril.device)
        return torch.linalg.solve_triangular(tril, eye.expand_as(tril), upper=False)

    def _predicted_target_prior(self, state, drift_cov):
        """``(A, b, mean)`` of ``p(theta_t | y_{1:t-1})``: the statistics widened by the drift,
        and the exact posterior mean `(*b, d)` they carry (the drift moves no mean) where an
        adaptive drift needs it, else None."""
        stat_a, stat_b = state["stat_a"], state["stat_b"]
        if drift_cov is None:
            return stat_a, stat_b, None
        tril = robust_cholesky(stat_a, kernel=self.kernel)
        cov = torch.cholesky_inverse(tril)
        mean = torch.cholesky_solve(stat_b.unsqueeze(-1), tril)
        widened = robust_cholesky(0.5 * (cov + cov.transpose(-1, -2)) + drift_cov,
                                  kernel=self.kernel)
        precision = torch.cholesky_inverse(widened)
        return (0.5 * (precision + precision.transpose(-1, -2)), (precision @ mean).squeeze(-1),
                mean.squeeze(-1) if self._adaptive_drift else None)

    def _step(self, state, observation, context, drift_cov):
        particles, log_weights = state["particles"], state["log_weights"]
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        threshold = self.ess_threshold * num
        target, exact_mean = None, None
        if self.exact:
            prior_a, prior_b, exact_mean = self._predicted_target_prior(state, drift_cov)
            a_t, b_t = self.model.quadratic_log_likelihood(observation, context)
            target = GaussianTarget(prior_a, prior_b, a_t.expand(*batch, d, d),
                                    b_t.expand(*batch, d))
        elif self.history:
            target = HistoryTarget.from_state(
                self.model, state, *self.model.feature_log_likelihood(observation, context))
        remaining = torch.ones(batch, dtype=torch.float64, device=self.device)
        innovation_shift = None
        if self.proposal in ("locally-optimal", "linearized"):
            adapt = self._locally_optimal if self.proposal == "locally-optimal" \
                else self._linearized
            particles, log_weights, adapted, resampled, innovation_shift = adapt(
                particles, log_weights, observation, context, drift_cov.expand(*batch, d, d),
                target, threshold, cloud_shift=exact_mean is None)
            remaining = torch.where(adapted, 0.0, remaining)
        else:
            resampled = torch.zeros(batch, dtype=torch.int64, device=self.device)
        tempered = remaining > 0
        stages = torch.zeros(batch, dtype=torch.int64, device=self.device)
        resamples = resampled
        whole_batch = bool(tempered.all()) or not self._closed_form_likelihood()
        if bool(tempered.any()) and whole_batch:
            # Every run tempers, or the model has its own likelihood, which may hold per-run
            # parameters that a sub-batch of runs would not match: the stages run over the
            # whole batch, any adapted runs idle.
            if drift_cov is not None:
                tril = robust_cholesky(drift_cov.expand(*batch, d, d), kernel=self.kernel)
                drifted = self._add_drift_noise(particles, tril, in_place=False)
                particles = drifted if bool(tempered.all()) else torch.where(
                    tempered[..., None, None], drifted, particles)
            particles, log_weights, stages, extra = self._tempered_stages(
                particles, log_weights, observation, context, target, threshold,
                owned=particles is not state["particles"], remaining=remaining)
            resamples = resamples + extra
        elif bool(tempered.any()):
            # Only the runs the adapted step left (often one or two late in a run) are
            # tempered: the stages' passes over the cloud are made for them alone (the
            # closed-form likelihood picks their noise factors by ``rows``).
            rows = tempered.reshape(-1).nonzero().squeeze(-1)

            def pick(x):  # the tempered runs of `(*batch, ...)`, flattened: `(rows, ...)`
                return x.reshape(-1, *x.shape[len(batch):])[rows]

            sub = pick(particles)  # a fresh copy, written in place below
            if drift_cov is not None:
                tril = robust_cholesky(pick(drift_cov.expand(*batch, d, d)), kernel=self.kernel)
                sub = self._add_drift_noise(sub, tril, in_place=True)
            sub_target = None if target is None else target.rows(rows, len(batch))
            sub, sub_log_w, sub_stages, extra = self._tempered_stages(
                sub, pick(log_weights), pick(observation), pick(context), sub_target,
                threshold, owned=True, rows=rows)
            owned = particles is not state["particles"]
            flat = particles.reshape(-1, num, d)
            particles = (flat.index_copy_ if owned else flat.index_copy)(0, rows, sub).reshape(
                particles.shape)
            log_weights = log_weights.reshape(-1, num).index_copy(0, rows, sub_log_w).reshape(
                log_weights.shape)
            stages = stages.reshape(-1).index_copy(0, rows, sub_stages).reshape(batch)
            resamples = resamples + torch.zeros_like(stages).reshape(-1).index_copy(
                0, rows, extra).reshape(batch)
        self._pending_stages = stages  # reported once the update is committed
        if self.tempering and self.max_stages > 1:
            # A run that needed every stage took an observation far outside what its cloud
            # predicts (a gross outlier): its update is rejected (NaN) and flagged in ``ok``
            # rather than ending silently on a collapsed cloud.
            exhausted = stages >= self.max_stages
            log_weights = torch.where(exhausted[..., None], torch.nan, log_weights)
        new_state = {"particles": particles, "log_weights": log_weights,
                     "resample_count": state["resample_count"] + resamples}
        if isinstance(target, HistoryTarget):
            new_state.update(target.updated())
        elif target is not None:
            new_state["stat_a"] = target.prior_precision + target.lik_precision
            new_state["stat_b"] = target.prior_linear + target.lik_linear
        # The adaptive drift's "K nu". Where the exact statistics are carried (a quadratic
        # likelihood), the exact change of the posterior mean, K nu itself: the drift then
        # adapts as the Kalman filter's would, and the cloud's Monte Carlo error never feeds
        # back into Omega. Otherwise the gain times the innovation of the cloud's predicted
        # observation where the proposal has a gain, else the change of the cloud's mean
        # (which also carries the Monte Carlo noise of the step).
        if not self._adaptive_drift:
            shift = None  # nothing adapts on it: no pass over the cloud for it
        elif exact_mean is not None:
            tril = robust_cholesky(new_state["stat_a"], kernel=self.kernel)
            shift = torch.cholesky_solve(new_state["stat_b"].unsqueeze(-1),
                                         tril).squeeze(-1) - exact_mean
        elif innovation_shift is not None:
            shift = innovation_shift
        else:
            shift = (_weighted_mean(particles, log_weights.exp())
                     - _weighted_mean(state["particles"], state["log_weights"].exp()))
        return new_state, shift

    def _tempered_stages(self, particles, log_weights, observation, context, target,
                         threshold, owned, rows=None, remaining=None):
        """The tempered resample-move step for the runs given (all of them, or the flattened
        runs ``rows``) from the power of the likelihood still to apply, ``remaining`` `(*b,)`
        (1 where None; a run at 0 is left as it is): stages of powers chosen so that ESS after
        each is ``threshold``, each followed by systematic resampling and :attr:`move` where
        needed. ``owned``: ``particles`` is this step's own temporary.

        Returns ``(particles (*b, P, d), log_weights (*b, P), stages (*b,), resamples (*b,))``.
        """
        batch = particles.shape[:-2]
        if remaining is None:
            remaining = torch.ones(batch, dtype=torch.float64, device=self.device)
        stages = torch.zeros(batch, dtype=torch.int64, device=self.device)
        resamples = torch.zeros(batch, dtype=torch.int64, device=self.device)
        for stage in range(self.max_stages):
            if not bool((remaining > 0).any()):
                break
            log_lik = self._log_likelihood(observation, particles, context, rows)
            log_lik = torch.where(torch.isnan(log_lik), -math.inf, log_lik)
            active = remaining > 0
            if self.tempering and stage + 1 < self.max_stages:
                power = _increment_active(log_weights, log_lik, remaining, active, threshold)
            else:
                power = remaining
            step_log_w = torch.log_softmax(log_weights + power.unsqueeze(-1) * log_lik, dim=-1)
            log_weights = torch.where(active[..., None], step_log_w, log_weights)
            remaining = torch.where(power >= remaining, 0.0, remaining - power)
            stages = stages + active.to(torch.int64)
            ess = 1.0 / torch.exp(torch.logsumexp(2.0 * log_weights, dim=-1))
            resample = active & ((remaining > 0) | (ess < threshold))
            if bool(resample.any()):
                resamples = resamples + resample.to(torch.int64)
                particles, log_weights = self._resample_move_subset(
                    particles, log_weights, resample, target, 1.0 - remaining, owned=owned)
                owned = True
        return particles, log_weights, stages, resamples

    def _locally_optimal(self, particles, log_weights, observation, context, drift_cov, target,
                         threshold, cloud_shift=True):
        """The fully adapted step: weights times ``p(y_t | theta_{t-1})``; where the ESS falls
        below ``threshold`` systematic resampling by those weights; then every particle drawn
        from ``p(theta_t | theta_{t-1}, y_t)``; after a resampling, :attr:`move` on the exact
        posterior. Runs whose ESS would fall below ``ess_floor * threshold`` (an observation far
        more informative than the drift, e.g. the first ones from a broad prior) are left to
        the tempered step and come back unchanged.

        Returns ``(particles (*b, P, d), log_weights (*b, P), adapted (*b,), resampled (*b,),
        shift (*b, d))``, ``shift = K (y - H mean)`` the gain times the innovation of the
        cloud's weighted mean (for every run: the Robbins-Monro drift adapts on it), or None
        unless ``cloud_shift`` (the caller has the exact one).
        """
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        h = self.model.matrix(context).to(self.dtype)  # (*b, k, d)
        k = h.shape[-2]
        r = self.model.noise_covariance(self.dtype, self.device)
        h_omega = h @ drift_cov  # (*b, k, d)
        # S = L L^T, (*b, k, k)
        s_tril = robust_cholesky(h_omega @ h.transpose(-1, -2) + r, kernel=self.kernel)
        gain_t = torch.cholesky_solve(h_omega, s_tril)  # K^T = S^-1 H Omega, (*b, k, d)
        residual = observation.unsqueeze(-2) - particles @ h.transpose(-1, -2)  # (*b, P, k)
        white = torch.linalg.solve_triangular(s_tril, residual.transpose(-1, -2), upper=False)
        log_w = torch.log_softmax(log_weights - 0.5 * white.square().sum(-2).to(torch.float64),
                                  dim=-1)
        shift = None
        if self._adaptive_drift and cloud_shift:
            # The cloud's own Kalman gain and innovation: C = cov + Omega predicted from the
            # cloud's moments, shift = C H^T (H C H^T + R)^-1 (y - H mean).
            cloud_mean, cloud_cov = _weighted_moments(particles, log_weights.exp())
            c_h = (cloud_cov + drift_cov) @ h.transpose(-1, -2)  # (*b, d, k)
            c_tril = robust_cholesky(h @ c_h + r, kernel=self.kernel)
            cloud_innovation = observation - (h @ cloud_mean.unsqueeze(-1)).squeeze(-1)
            shift = (c_h @ torch.cholesky_solve(cloud_innovation.unsqueeze(-1),
                                                c_tril)).squeeze(-1)
        ess = 1.0 / torch.exp(torch.logsumexp(2.0 * log_w, dim=-1))
        adapted = ess >= self.ess_floor * threshold
        resample = adapted & (ess < threshold)
        unchanged = particles  # the input cloud, before any resampling
        if bool(resample.any()):
            flat_index = self._ancestor_rows(log_w, resample)
            particles = particles.reshape(-1, d).index_select(0, flat_index).reshape(
                *batch, num, d)
            log_w = torch.where(resample[..., None], -math.log(num), log_w)
        omega_tril = robust_cholesky(drift_cov, kernel=self.kernel)
        r_tril = self.model.noise_scale_tril(self.dtype, self.device)  # (k, k) or (*b, k, k)
        # Each cloud-sized temporary costs a pass plus its page faults, more than the
        # arithmetic: the drift is added in place where the cloud is already a fresh copy
        # (resampled), and the gain's correction accumulates in place (baddbmm). The runs left
        # to the tempered step get their particles back from ``unchanged`` at the end.
        fresh = bool(resample.any())
        perturbed = self._add_drift_noise(particles, omega_tril, in_place=fresh)
        v = self._correlated_noise(r_tril, *batch, num, k)
        innovation = observation.unsqueeze(-2) - perturbed @ h.transpose(-1, -2) - v
        moved = perturbed.reshape(-1, num, d).baddbmm_(
            innovation.reshape(-1, num, k), gain_t.expand(*batch, k, d).reshape(-1, k, d),
        ).reshape(perturbed.shape)
        if fresh and target is not None:
            rows = resample.reshape(-1).nonzero().squeeze(-1)
            every = bool(resample.all())
            flat = moved.reshape(-1, num, d)
            if every:
                sub = flat
            else:  # the move's input only (its result is copied back at once): a kept buffer
                out = None if flat.device.type != "cpu" else self._scratch.take(
                    "resampled runs", (len(rows), num, d), flat.dtype)
                sub = torch.index_select(flat, 0, rows, out=out)
            mean, cov = _weighted_moments(sub, torch.full(sub.shape[:-1], 1.0 / num,
                                                          dtype=torch.float64), self._scratch)
            power = torch.ones(rows.shape, dtype=torch.float64, device=self.device)
            sub = self.move(sub, mean, robust_cholesky(cov, kernel=self.kernel),
                            target.rows(rows, len(batch)), power, self.generator,
                            **self._move_out(sub))
            moved = (sub if every else flat.index_copy_(0, rows, sub)).reshape(moved.shape)
        if not bool(adapted.all()):
            # ``moved`` is this step's own tensor: the few runs left to the tempered step are
            # copied back into it (a where over the whole cloud cost ~10 ms a late update).
            rows = (~adapted).reshape(-1).nonzero().squeeze(-1)
            flat = moved.reshape(-1, num, d)
            flat.index_copy_(0, rows, unchanged.reshape(-1, num, d).index_select(0, rows))
            log_w = torch.where(adapted[..., None], log_w, log_weights)
        return moved, log_w, adapted, resample.to(torch.int64), shift

    def _linearized(self, particles, log_weights, observation, context, drift_cov, target,
                    threshold, cloud_shift=True):
        """The adapted step for a nonlinear model: the locally optimal proposal of the model
        linearised at the cloud's mean (``H`` its Jacobian there, one per run, so the proposal
        covariance is shared), importance-corrected: ``w *= p(y | theta_t) p(theta_t |
        theta_{t-1}) / q(theta_t | theta_{t-1})``. Where the ESS falls below ``threshold``:
        systematic resampling and :class:`ConditionalRandomWalkMH` on each particle's new
        value given its own previous one. Runs below ``ess_floor * threshold`` go to the
        tempered step. Same returns as :meth:`_locally_optimal`."""
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        weights = log_weights.exp()
        cloud_mean, cloud_cov = _weighted_moments(particles, weights)
        h = self.model.jacobian(cloud_mean, context).to(self.dtype)  # (*b, k, d)
        k = h.shape[-2]
        r = self.model.noise_covariance(self.dtype, self.device)
        h_omega = h @ drift_cov
        s_cov = h_omega @ h.transpose(-1, -2) + r
        s_tril = robust_cholesky(s_cov, kernel=self.kernel)
        gain_t = torch.cholesky_solve(h_omega, s_tril)  # K^T, (*b, k, d)
        predicted = self.model.predict(particles, context)  # (*b, P, k)
        omega_tril = robust_cholesky(drift_cov, kernel=self.kernel)
        r_tril = self.model.noise_scale_tril(self.dtype, self.device)  # (k, k) or (*b, k, k)
        omega = self._correlated_noise(omega_tril, *batch, num, d).to(self.dtype)
        v = self._correlated_noise(r_tril, *batch, num, k).to(self.dtype)
        centre = particles + (observation.unsqueeze(-2) - predicted) @ gain_t  # proposal means
        moved = centre + omega - (omega @ h.transpose(-1, -2) + v) @ gain_t
        sigma = drift_cov - gain_t.transpose(-1, -2) @ s_cov @ gain_t
        sigma_tril = robust_cholesky(0.5 * (sigma + sigma.transpose(-1, -2)), kernel=self.kernel)

        def white_sq(x, tril):  # |L^-1 x|^2 per particle, x (*b, P, d)
            solved = torch.linalg.solve_triangular(tril, x.transpose(-1, -2), upper=False)
            return solved.square().sum(-2).to(torch.float64)

        log_ratio = (-0.5 * white_sq(moved - particles, omega_tril)
                     + 0.5 * white_sq(moved - centre, sigma_tril))  # log p/q, up to constants
        increment = self._log_likelihood(observation, moved, context) + log_ratio
        # A particle whose weight is not a number (an overflow far out in the tails) gets none.
        increment = torch.where(torch.isnan(increment), -math.inf, increment)
        log_w = torch.log_softmax(log_weights + increment, dim=-1)
        ess = 1.0 / torch.exp(torch.logsumexp(2.0 * log_w, dim=-1))
        # Runs with no finite weight left (ess NaN) go to the tempered step.
        adapted = (ess >= self.ess_floor * threshold) & torch.isfinite(moved).all(-1).all(-1)
        resample = adapted & (ess < threshold)
        if bool(resample.any()):
            flat_index = self._ancestor_rows(log_w, resample)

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
                return self._log_likelihood(y_rows, theta, z_rows, rows)

            shifted = self.conditional_move(
                sub(chosen), sub(previous), sub(omega_tril), log_likelihood,
                robust_cholesky(sub(new_cov), kernel=self.kernel), self.generator)
            moved = chosen.reshape(-1, num, d).index_copy(0, rows, shifted).reshape(
                *batch, num, d)
            log_w = torch.where(resample[..., None], -math.log(num), log_w)
        shift = None
        if self._adaptive_drift and cloud_shift:  # the RM innovation from the cloud, linearised
            c_h = (cloud_cov + drift_cov) @ h.transpose(-1, -2)
            c_tril = robust_cholesky(h @ c_h + r, kernel=self.kernel)
            innovation = observation - (weights.to(self.dtype).unsqueeze(-2)
                                        @ predicted).squeeze(-2)
            shift = (c_h @ torch.cholesky_solve(innovation.unsqueeze(-1), c_tril)).squeeze(-1)
        if bool(adapted.all()):  # the usual late update: no copies
            return moved, log_w, adapted, resample.to(torch.int64), shift
        particles = torch.where(adapted[..., None, None], moved, particles)
        log_weights = torch.where(adapted[..., None], log_w, log_weights)
        return particles, log_weights, adapted, resample.to(torch.int64), shift

    def _ancestor_rows(self, log_weights, resample):
        """Rows of the flattened cloud `(*b * P,)` after systematic resampling of the runs
        ``resample`` `(*b,)` (the others keep their own particles, in order)."""
        batch, num = log_weights.shape[:-1], log_weights.shape[-1]
        uniform = torch.rand(*batch, 1, generator=self.generator, dtype=torch.float64)
        ancestors = systematic_resample(log_weights.exp(), uniform.to(self.device))
        ancestors = torch.where(resample[..., None], ancestors,
                                torch.arange(num, device=self.device))
        offsets = torch.arange(0, ancestors.numel(), num, device=ancestors.device)
        return (ancestors.reshape(-1, num) + offsets.unsqueeze(-1)).reshape(-1)

    def _move_out(self, particles) -> dict:
        """``{"out": particles}`` for a move that writes its result into the step's own copy,
        else no argument: :attr:`Move.writes_out` as declared by the class that defines the
        move's ``__call__`` (a subclass that overrides it without declaring gets none)."""
        owner = next((cls for cls in type(self.move).__mro__ if "__call__" in vars(cls)), None)
        writes = owner is not None and vars(owner).get("writes_out", False)
        return {"out": particles} if writes else {}

    def _resample_move_subset(self, particles, log_weights, resample, target, power,
                              owned=False):
        """:meth:`_resample_move` computed only on the runs that resample (often a few);
        ``owned``: ``particles`` is this step's own temporary, written in place."""
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        if bool(resample.all()):
            return self._resample_move(particles, log_weights, target, power)
        rows = resample.reshape(-1).nonzero().squeeze(-1)
        flat_particles = particles.reshape(-1, num, d)
        flat_log_w = log_weights.reshape(-1, num)
        sub_target = None if target is None else target.rows(rows, len(batch))
        moved, moved_log_w = self._resample_move(
            flat_particles[rows], flat_log_w[rows], sub_target, power.reshape(-1)[rows],
        )
        flat_particles = (flat_particles.index_copy_ if owned else flat_particles.index_copy)(
            0, rows, moved)
        flat_log_w = flat_log_w.index_copy(0, rows, moved_log_w)
        return flat_particles.reshape(particles.shape), flat_log_w.reshape(log_weights.shape)

    def _resample_move(self, particles, log_weights, target, power):
        """Systematic resampling, then :attr:`move`, for every run given."""
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        weights = log_weights.exp()
        uniform = torch.rand(*batch, 1, generator=self.generator, dtype=torch.float64)
        ancestors = systematic_resample(weights, uniform.to(self.device))
        # Row gather on the flattened cloud (~2.5x faster than torch.gather over the last dim).
        offsets = torch.arange(0, ancestors.numel(), num, device=ancestors.device)
        flat_index = (ancestors.reshape(-1, num) + offsets.unsqueeze(-1)).reshape(-1)
        chosen = particles.reshape(-1, d).index_select(0, flat_index).reshape(*batch, num, d)
        mean, cov = _weighted_moments(particles, weights, self._scratch)
        chosen = self.move(chosen, mean, robust_cholesky(cov, kernel=self.kernel), target, power,
                           self.generator, **self._move_out(chosen))
        return chosen, torch.full_like(log_weights, -math.log(num))

    def _sample(self, generator, sample_shape, temperature=1.0):
        batch, (num, d) = self._batch_shape, self.particles.shape[-2:]
        count = max(1, math.prod(sample_shape))
        flat_weights = self.weights.reshape(-1, num)
        index = torch.multinomial(flat_weights, count, replacement=True, generator=generator)
        flat_particles = self.particles.reshape(-1, num, d)
        draws = torch.gather(flat_particles, 1, index.unsqueeze(-1).expand(-1, count, d))
        draws = draws.transpose(0, 1).reshape(*sample_shape, *batch, d)  # (count, B, d)
        # Shrink towards the cloud's mean: covariance T times the cloud's.
        return temper(draws, self.mean, temperature)


_PROPOSALS = ("auto", "locally-optimal", "linearized", "bootstrap")


def _make_move(move, exact: bool, mh_steps: int, discount: float, history: bool = False
               ) -> Move:
    """The move object for the ``move`` option (a name or a :class:`Move`)."""
    if isinstance(move, Move):
        if move.needs_target and not (exact or history):
            raise InferenceInputError(
                f"move: {move!r} needs a model with quadratic_log_likelihood (e.g. "
                "LinearObservation); use LiuWest for this model"
            )
        # A move's target is a GaussianTarget (quadratic likelihood) or, for a static
        # parameter of a feature model, a HistoryTarget: only HistoryMH takes the latter.
        if move.needs_target and history != isinstance(move, HistoryMH):
            wanted = "HistoryMH ('history-mh')" if history else "ExactGaussianMH ('exact-mh')"
            raise InferenceInputError(
                f"move: {move!r} does not take this model's target; use {wanted} or LiuWest")
        return move
    aliases = {"mh": "exact-mh"}  # the name of earlier versions
    name = aliases.get(move, move)
    if name == "auto":
        name = "exact-mh" if exact else "history-mh" if history else "liu-west"
    if name not in MOVES:
        raise InferenceInputError(
            f"move: expected 'auto', one of {list(MOVES)} or a Move object, got {move!r}"
        )
    if name == "exact-mh" and not exact:
        raise InferenceInputError(
            "move: 'exact-mh' needs a model with quadratic_log_likelihood (e.g. "
            "LinearObservation); use 'liu-west' or 'auto'"
        )
    if name == "history-mh" and not history:
        raise InferenceInputError(
            "move: 'history-mh' needs a model with feature_log_likelihood and no drift (a "
            "static parameter); use 'liu-west' or 'auto'")
    if name == "history-mh":
        return HistoryMH(mh_steps)
    return ExactGaussianMH(mh_steps) if name == "exact-mh" else LiuWest(discount)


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
