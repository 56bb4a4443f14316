"""Batched particle filter: the adapted proposals (:mod:`inference.particle_proposals`),
adaptive likelihood tempering, systematic resampling and rejuvenation moves
(:mod:`inference.particle_moves`).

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
from .particle_proposals import (
    PROPOSALS,
    LocallyOptimal,
    Proposal,
    _weighted_mean,
    _weighted_moments,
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

    The adapted steps are :class:`~inference.particle_proposals.Proposal` objects
    (:data:`~inference.particle_proposals.PROPOSALS`): :attr:`proposal` is the resolved name,
    ``_proposal`` the object that takes the step.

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
        opts = self._take_options(options, values, kernel)
        num_particles, ess_threshold = opts.num_particles, opts.ess_threshold
        move, mh_steps, discount = opts.move, opts.mh_steps, opts.discount
        self.ess_floor = opts.ess_floor
        exact = has_quadratic_likelihood(model)
        # A static parameter of a model with feature statistics: the moves target the exact
        # full-history posterior (inference/history.py).
        self.history = uses_history(model, drift)
        self.move = _make_move(move, exact, mh_steps, discount, self.history)
        self.conditional_move = ConditionalRandomWalkMH(mh_steps)
        #: the resolved proposal's name (``"auto"`` resolved) and its strategy object.
        self.proposal = _resolve_proposal(opts.proposal, model, drift)
        self._proposal: Proposal = PROPOSALS[self.proposal]()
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
        """The adapted step of :attr:`_proposal` for the runs it takes, the tempered
        resample-move step for the others (every run under the bootstrap proposal)."""
        particles, log_weights = state["particles"], state["log_weights"]
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        threshold = self.ess_threshold * num
        target, exact_mean = self._step_target(state, observation, context, drift_cov)
        remaining = torch.ones(batch, dtype=torch.float64, device=self.device)
        innovation_shift = None
        if self._proposal.adapts:
            particles, log_weights, adapted, resampled, innovation_shift = self._proposal(
                self, particles, log_weights, observation, context, drift_cov.expand(*batch, d, d),
                target, threshold, cloud_shift=exact_mean is None)
            remaining = torch.where(adapted, 0.0, remaining)
        else:
            resampled = torch.zeros(batch, dtype=torch.int64, device=self.device)
        particles, log_weights, stages, extra = self._temper_the_rest(
            state["particles"], particles, log_weights, observation, context, drift_cov, target,
            threshold, remaining)
        resamples = resampled if extra is None else resampled + extra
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
        return new_state, self._mean_shift(state, new_state, exact_mean, innovation_shift)

    def _step_target(self, state, observation, context, drift_cov):
        """``(target, exact_mean)``: the exact tempered posterior of the step for the moves (a
        :class:`GaussianTarget` where the likelihood is quadratic, a :class:`HistoryTarget`
        for a static feature model, else None) and the exact predicted mean `(*b, d)` where an
        adaptive drift needs it (:meth:`_predicted_target_prior`), else None."""
        batch, d = state["particles"].shape[:-2], state["particles"].shape[-1]
        if self.exact:
            prior_a, prior_b, exact_mean = self._predicted_target_prior(state, drift_cov)
            a_t, b_t = self.model.quadratic_log_likelihood(observation, context)
            return GaussianTarget(prior_a, prior_b, a_t.expand(*batch, d, d),
                                  b_t.expand(*batch, d)), exact_mean
        if self.history:
            return HistoryTarget.from_state(
                self.model, state, *self.model.feature_log_likelihood(observation, context)), None
        return None, None

    def _temper_the_rest(self, original, particles, log_weights, observation, context,
                         drift_cov, target, threshold, remaining):
        """The tempered step for the runs with likelihood ``remaining`` `(*b,)` > 0 (those the
        adapted step left, or all): drift, then :meth:`_tempered_stages`. ``original`` is the
        state's cloud (never written in place; ``particles`` may be the step's own copy).

        Returns ``(particles, log_weights, stages (*b,), resamples (*b,) or None)``."""
        batch = particles.shape[:-2]
        tempered = remaining > 0
        stages = torch.zeros(batch, dtype=torch.int64, device=self.device)
        whole_batch = bool(tempered.all()) or not self._closed_form_likelihood()
        if not bool(tempered.any()):
            return particles, log_weights, stages, None
        if whole_batch:
            # Every run tempers, or the model has its own likelihood, which may hold per-run
            # parameters that a sub-batch of runs would not match: the stages run over the
            # whole batch, any adapted runs idle.
            return self._temper_whole_batch(original, particles, log_weights, observation,
                                            context, drift_cov, target, threshold, remaining)
        return self._temper_runs(original, particles, log_weights, observation, context,
                                 drift_cov, target, threshold, tempered, stages)

    def _temper_whole_batch(self, original, particles, log_weights, observation, context,
                            drift_cov, target, threshold, remaining):
        """:meth:`_temper_the_rest` over the whole batch (the runs at ``remaining`` 0 idle)."""
        batch, d = particles.shape[:-2], particles.shape[-1]
        tempered = remaining > 0
        if drift_cov is not None:
            tril = robust_cholesky(drift_cov.expand(*batch, d, d), kernel=self.kernel)
            drifted = self._add_drift_noise(particles, tril, in_place=False)
            particles = drifted if bool(tempered.all()) else torch.where(
                tempered[..., None, None], drifted, particles)
        return self._tempered_stages(
            particles, log_weights, observation, context, target, threshold,
            owned=particles is not original, remaining=remaining)

    def _temper_runs(self, original, particles, log_weights, observation, context, drift_cov,
                     target, threshold, tempered, stages):
        """:meth:`_temper_the_rest` for the runs ``tempered`` `(*b,)` alone, their results
        copied back into the batch; ``stages`` `(*b,)` zeros."""
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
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
        owned = particles is not original
        flat = particles.reshape(-1, num, d)
        particles = (flat.index_copy_ if owned else flat.index_copy)(0, rows, sub).reshape(
            particles.shape)
        log_weights = log_weights.reshape(-1, num).index_copy(0, rows, sub_log_w).reshape(
            log_weights.shape)
        stages = stages.reshape(-1).index_copy(0, rows, sub_stages).reshape(batch)
        resamples = torch.zeros_like(stages).reshape(-1).index_copy(0, rows, extra).reshape(
            batch)
        return particles, log_weights, stages, resamples

    def _mean_shift(self, state, new_state, exact_mean, innovation_shift):
        """The adaptive drift's "K nu" `(*b, d)`, or None without an adaptive drift."""
        # The adaptive drift's "K nu". Where the exact statistics are carried (a quadratic
        # likelihood), the exact change of the posterior mean, K nu itself: the drift then
        # adapts as the Kalman filter's would, and the cloud's Monte Carlo error never feeds
        # back into Omega. Otherwise the gain times the innovation of the cloud's predicted
        # observation where the proposal has a gain, else the change of the cloud's mean
        # (which also carries the Monte Carlo noise of the step).
        if not self._adaptive_drift:
            return None  # nothing adapts on it: no pass over the cloud for it
        if exact_mean is not None:
            tril = robust_cholesky(new_state["stat_a"], kernel=self.kernel)
            return torch.cholesky_solve(new_state["stat_b"].unsqueeze(-1),
                                        tril).squeeze(-1) - exact_mean
        if innovation_shift is not None:
            return innovation_shift
        return (_weighted_mean(new_state["particles"], new_state["log_weights"].exp())
                - _weighted_mean(state["particles"], state["log_weights"].exp()))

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


_PROPOSALS = ("auto", *PROPOSALS)  # "auto", "locally-optimal", "linearized", "bootstrap"


def _resolve_proposal(name: str, model, drift) -> str:
    """The proposal's name for the ``proposal`` option: ``"auto"`` resolved, a named one
    checked against the model and drift (:meth:`Proposal.check`)."""
    if name == "auto":
        # The linearised proposal is opt-in: with a small drift its conditional MH barely
        # moves and the cloud degenerates (docs/inference.md has the measurements).
        return "locally-optimal" if LocallyOptimal.applies(model, drift) else "bootstrap"
    PROPOSALS.lookup(name).check(model, drift)
    return name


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
