"""Indirect (model-based) adaptive controllers: a posterior over w = vec([F G]) (section 3.1).

All of them learn the same way (eq. 2 and 3: drift, Gaussian likelihood of x_{t+1}); they differ
only in how they turn the posterior into a gain:

* :class:`CertaintyEquivalent` (``ce``): the posterior mean, as if it were the truth.
* :class:`ExploringCertaintyEquivalent` (``ce-explore``): CE plus Gaussian input exploration
  with a std decaying like ``t^(-1/4)`` (Mania, Tu & Recht 2019; Simchowitz & Foster 2020).
* :class:`BayesianControlRule` (``bcr``): one posterior sample per run and step, and the LQR
  gain tailored to it (the paper's Theorem 1).
* :class:`ThompsonSampling` (``ts``): a new sample only when the posterior has sharpened
  enough, on a :class:`LazySchedule` (Abeille & Lazaric 2018).
* :class:`OptimisticSampling` (``ofu``): optimism by sampling, re-chosen on the same schedule.

The sampling controllers take a ``temperature`` T: their draws have the posterior covariance
times T (1: the posterior, the paper's rule; 0: the posterior mean, so ``bcr`` at T = 0 is
``ce``). :mod:`bcr_torch.controllers.bayes_lqr` holds the gain that minimises the posterior
expected cost.
"""

from __future__ import annotations

import functools
import math

import torch

from bcr_torch.control.riccati import solve_dare, solve_dare_trusted
from bcr_torch.controllers.base import PosteriorController, feedback
from bcr_torch.controllers.posterior import PosteriorSpec
from bcr_torch.errors import InputError
from bcr_torch.systems.observation_models import indirect_observation_model, unpack_dynamics
from bcr_torch.validation import int_at_least, number_in

INFORMATION = "information"  # the annealed temperature (see IndirectController)
# Doubling steps of the controllers' solves (the compiled closed-loop step passes the same):
# 50 cover closed loops within 1e-12 of the unit circle; more would only prolong the failure
# of unstabilizable models (the prior mean G = 0 is one).
GAIN_MAX_ITER = 50


class IndirectController(PosteriorController):
    """Shared learning part: a filter over w `(B, n(n+m))` (layout: row-major ``[F G]``).

    Args:
        posterior: backend, prior and drift of w.
        noise_floor: variance added to the diagonal of Omega_xi in the likelihood. The point
            mass's Omega_xi is singular (noiseless position rows) and eq. 3 needs its inverse;
            a small floor keeps the noiseless rows highly informative but finite.
        max_resamples: for the sampling controllers, how often a sampled model without a
            stabilizing solution is redrawn (for the failing runs only) before the previous
            gain is kept and the step counted in ``failed_solves``.
        temperature: for the sampling controllers, T >= 0 scales the covariance of the draws
            (:meth:`inference.Filter.sample`); ``"information"`` anneals it per run as
            ``T_t = min(1, (det Cov_t / det Cov_0)^(1/d))``, the geometric mean of how far each
            posterior variance has shrunk from the prior's (1 at the prior, towards 0 as
            the data pile up, with no constant to set).
    """

    def __init__(self, posterior: PosteriorSpec, noise_floor: float = 1e-6,
                 max_resamples: int = 3, temperature: float | str = 1.0):
        if temperature != INFORMATION and (
                isinstance(temperature, bool) or not isinstance(temperature, (int, float))
                or not 0 <= temperature < math.inf):
            raise InputError(f"temperature must be a finite number >= 0 or "
                             f"{INFORMATION!r}, got {temperature!r}")
        self.posterior = posterior
        # Checked here: a NaN floor would surface at start as a bad noise_cov, a NaN count as
        # a TypeError in the first sampled step.
        self.noise_floor = number_in(noise_floor, "noise_floor", 0.0, math.inf, low_open=False,
                                     high_open=True)
        self.max_resamples = int_at_least(max_resamples, "max_resamples", 0)
        self.temperature = temperature if temperature == INFORMATION else float(temperature)
        self.schedule: LazySchedule | None = None  # a lazy controller's (see _renew_lazily)

    def _start(self):
        task = self.task
        n, m = task.state_dim, task.control_dim
        noise = task.plant.noise_cov + self.noise_floor * torch.eye(n, dtype=task.dtype)
        self.model = indirect_observation_model(n, m, noise)
        # A matrix prior mean is the nominal model [F0 G0]: check its shape here, where n and m
        # are known (the filter alone would accept any matrix with n(n+m) entries).
        self.posterior.prior_mean_vector(n * (n + m), task.dtype, (n, n + m))
        self.posterior.prior_std_vector(n * (n + m), task.dtype, (n, n + m))
        self.filter = self.posterior.build(self.model, task.num_runs, task.dtype,
                                           self.generator)
        self.steps = 0  # act calls after priming: the clock of exploration and schedules
        if self.schedule is not None:
            self.schedule.start(task.num_runs, task.dtype)
        self._prior_logdet = precision_logdet(self.filter.covariance)

    def observe(self, x, u, x_next, cost, alive):
        self._learn(x_next, torch.cat([x, u], dim=-1), alive)

    def act(self, x):
        self._update_gain()
        self.steps += 1
        return feedback(self.gain, x), self.gain

    def _update_gain(self) -> None:
        """Set ``self.gain`` `(B, m, n)` for this step (and count failures / new models)."""
        raise NotImplementedError

    def compiled_draw(self) -> tuple[float, bool] | None:
        """How this controller picks its model, for the compiled closed-loop step
        (:mod:`bcr_torch.running.compiled_step`): ``(T, draws)`` where every step's gain is the
        LQR gain of one posterior draw at a fixed temperature T, renewed for every run
        (``draws``: the step consumes the controller's normals, as
        :meth:`inference.Filter.sample` does, and redraws where a model has no stabilising
        solution; without, it keeps the run's previous gain there); None where the step is of
        another kind (a lazy schedule, exploration, an annealed temperature, a subclass)."""
        return None

    def adopt_compiled_gain(self, gain: torch.Tensor, solved: torch.Tensor) -> None:
        """A compiled step's gains `(B, m, n)`, ``solved`` `(B,)` where the run's model had a
        stabilising solution (elsewhere the gain is the run's previous one, counted in
        ``failed_solves``): the bookkeeping of :meth:`act`."""
        self.gain = gain
        if bool(solved.all()):
            self.new_models += 1
        else:
            self.failed_solves += (~solved).long()
            self.new_models += solved.long()
        self.steps += 1

    def _cost_matrices(self, index: torch.Tensor | None):
        Q, R = self.task.Q, self.task.R
        if index is not None:
            Q = Q[index] if Q.dim() == 3 else Q
            R = R[index] if R.dim() == 3 else R
        return Q, R

    def _gains(self, w: torch.Tensor, index: torch.Tensor | None = None):
        """LQR solution for dynamics w `(*S, k, d)`, k the runs picked by ``index`` (all runs
        when None)."""
        F, G = unpack_dynamics(w, self.task.state_dim, self.task.control_dim)
        Q, R = self._cost_matrices(index)
        if w.dim() == 2:  # one model per run: the lean entry (the task's Q, R were checked)
            return solve_dare_trusted(F, G, Q, R, max_iter=GAIN_MAX_ITER)
        return solve_dare(F, G, Q, R, validate=False, max_iter=GAIN_MAX_ITER)

    def draw_temperature(self) -> float | torch.Tensor:
        """The temperature of this step's draws: a number, or `(B,)` for ``"information"``."""
        if self.temperature != INFORMATION:
            return self.temperature
        d = self.filter.param_dim
        shrink = torch.exp(-(precision_logdet(self.filter.covariance) - self._prior_logdet) / d)
        return torch.nan_to_num(shrink, nan=1.0).clamp(max=1.0)  # NaN: a degenerate cloud

    def _sampled_gains(self, index: torch.Tensor | None = None):
        """Gains of posterior samples for the runs ``index`` (all when None), redrawing up to
        ``max_resamples`` times where a sample has no stabilizing solution.

        Returns ``(K (k, m, n), ok (k,))``. Every draw covers all runs (one generator stream
        whatever the schedule) and is used only where needed.
        """
        def draw():
            w = self.filter.sample(self.generator, temperature=self.draw_temperature())
            return self._gains(w if index is None else w[index], index)

        sol = draw()
        gain, ok = sol.K, sol.ok
        for _ in range(self.max_resamples):
            if bool(ok.all()):
                break
            retry = draw()
            fix = ~ok & retry.ok
            gain = torch.where(fix[:, None, None], retry.K, gain)
            ok = ok | fix
        return gain, ok

    def _renew_lazily(self, schedule: LazySchedule, new_gains) -> None:
        """Renew the gains of the runs ``schedule`` says are due with ``new_gains(index) ->
        (K (k, m, n), ok (k,))``; a due run without a new gain keeps its old one (counted)
        and is due again next step."""
        logdet = precision_logdet(self.filter.covariance)
        due = schedule.due(logdet)
        if bool(due.any()):
            index = due.nonzero()[:, 0]
            gain, ok = new_gains(index)
            adopt = torch.zeros_like(due)
            adopt[index] = ok
            full = self.gain.clone()
            full[index] = gain
            self.gain = torch.where(adopt[:, None, None], full, self.gain)
            self.failed_solves += (due & ~adopt).long()
            self.new_models += adopt.long()
            schedule.renewed(adopt, logdet)
        schedule.tick()

    def _extra_state(self):
        state = {**super()._extra_state(), "steps": self.steps,
                 "prior_logdet": self._prior_logdet.clone()}
        if self.schedule is not None:
            state["schedule"] = self.schedule.state_dict()
        return state

    def _load_extra_state(self, state):
        super()._load_extra_state(state)
        self.steps = state["steps"]
        self._prior_logdet = state["prior_logdet"].clone()
        if self.schedule is not None:
            self.schedule.load_state_dict(state["schedule"])


class CertaintyEquivalent(IndirectController):
    """Gain of the posterior mean. Where the mean model has no stabilizing solution (e.g. the
    prior mean G = 0 makes it unstabilizable if F looks unstable), the previous gain is kept
    (zero at the start) and the step is counted in ``failed_solves``.

    Args:
        lazy: renew the gain only when the :class:`LazySchedule` says so (``max_period``) instead
            of every step (Abeille & Lazaric 2018's schedule, without the sampling).
    """

    key = "ce"

    def __init__(self, posterior: PosteriorSpec, noise_floor: float = 1e-6,
                 lazy: bool = False, max_period: int = 100):
        super().__init__(posterior, noise_floor)
        if not isinstance(lazy, bool):
            raise InputError(f"lazy must be True or False, got {lazy!r}")
        self.schedule = LazySchedule(max_period) if lazy else None

    def _update_gain(self):
        if self.schedule is not None:
            self._renew_lazily(self.schedule, self._mean_gains)
            return
        sol = self._gains(self.filter.mean)
        self.gain = torch.where(sol.ok[:, None, None], sol.K, self.gain)
        self.failed_solves += (~sol.ok).long()
        self.new_models += sol.ok.long()

    def _mean_gains(self, index):
        sol = self._gains(self.filter.mean[index], index)
        return sol.K, sol.ok

    def compiled_draw(self):
        # The mean, no random numbers; a subclass may change what a step does: not it.
        if type(self) is not CertaintyEquivalent or self.schedule is not None:
            return None
        return 0.0, False


# How ce-explore's sigma0 is read: "noise" in units of the process noise's scale (the root of
# the mean eigenvalue of its covariance, sqrt(tr W / n)), so one level means the same on every
# system and at every noise level; "absolute" in the input's own units.
EXPLORE_SCALES = ("noise", "absolute")


def noise_scale(noise_cov: torch.Tensor) -> torch.Tensor:
    """``sqrt(tr W / n)`` of a noise covariance `(..., n, n)`: shape `(...)`."""
    return noise_cov.diagonal(dim1=-2, dim2=-1).mean(-1).sqrt()


class ExploringCertaintyEquivalent(CertaintyEquivalent):
    """CE plus input exploration: ``u = -L x + e``, ``e ~ N(0, sigma_t^2 I)`` with
    ``sigma_t = sigma0 * s * (1 + t / tau)^(-1/4)``, t the steps after priming (Mania et al.
    2019; Simchowitz & Foster 2020: a variance decaying like 1/sqrt(t) gives sqrt(T) regret).

    Args:
        sigma0: exploration std at t = 0, in units of ``s``; tau: time scale of the decay
            (steps); scale: ``"noise"``: ``s = sqrt(tr W / n)`` of the plant's process noise
            covariance W (per run where W is batched), ``"absolute"``: ``s = 1``.
    """

    key = "ce-explore"

    def __init__(self, posterior: PosteriorSpec, sigma0: float = 0.1, tau: float = 1.0,
                 noise_floor: float = 1e-6, lazy: bool = False, max_period: int = 100,
                 scale: str = "noise"):
        super().__init__(posterior, noise_floor, lazy, max_period)
        if not (sigma0 >= 0 and math.isfinite(sigma0)):
            raise InputError(f"sigma0 must be a finite number >= 0, got {sigma0!r}")
        if not (tau > 0 and math.isfinite(tau)):
            raise InputError(f"tau must be a finite number > 0, got {tau!r}")
        if scale not in EXPLORE_SCALES:
            raise InputError(f"scale must be one of {', '.join(EXPLORE_SCALES)}, got {scale!r}")
        self.sigma0, self.tau, self.scale = sigma0, tau, scale
        self.input_scale: torch.Tensor | None = None  # s per run, (B, 1), set at start

    def _start(self):
        super()._start()
        task = self.task
        if self.scale == "absolute":
            scale = torch.ones((), dtype=task.dtype)
        else:
            scale = noise_scale(task.plant.noise_cov.to(task.dtype))
        self.input_scale = scale.reshape(-1, 1).expand(task.num_runs, 1)

    def exploration_std(self, t: int) -> float:
        """sigma_t / s of step t (0-based, after priming): the std in units of the scale."""
        return self.sigma0 * (1.0 + t / self.tau) ** -0.25

    def act(self, x):
        std = self.exploration_std(self.steps)
        u, gain = super().act(x)
        noise = torch.randn(u.shape, generator=self.generator, dtype=u.dtype)
        return u + std * self.input_scale * noise, gain


class BayesianControlRule(IndirectController):
    """Sample w per run and step, act with the LQR gain of the sample (Theorem 1, indirect).

    A sampled model without a stabilizing solution is redrawn, for the failing runs only, up
    to ``max_resamples`` times; if all draws fail the previous gain is kept and counted.
    """

    key = "bcr"

    def compiled_draw(self):
        if type(self) is not BayesianControlRule or self.temperature == INFORMATION:
            return None  # a subclass may change what a step does
        return self.temperature, True

    def _update_gain(self):
        gain, ok = self._sampled_gains()
        if bool(ok.all()):  # the usual step: every run adopts its sample's gain
            self.gain = gain
            self.new_models += 1
            return
        self.gain = torch.where(ok[:, None, None], gain, self.gain)
        self.failed_solves += (~ok).long()
        self.new_models += ok.long()


@functools.lru_cache(maxsize=64)  # a controller asks for the same (dof, tail) each renewal
def chi2_upper_quantile(dof: int, tail: float) -> float:
    """x with ``P(X > x) = tail`` for X chi-square with ``dof`` degrees of freedom: the
    squared radius of the ``1 - tail`` credible ellipsoid. Bisection on the survival function
    (``torch.special.gammaincc``), so a small tail keeps its relative precision (no ``1 -
    tail`` rounding). Written here because scipy.stats.chi2 costs about a second of import on
    first use, more than a whole short run of the controllers that need one number from it."""
    if not 0 < tail < 1:
        raise InputError(f"tail must be in (0, 1), got {tail!r}")
    half = torch.tensor(dof / 2.0, dtype=torch.float64)

    def survival(x: float) -> float:
        return float(torch.special.gammaincc(half, torch.tensor(x / 2.0, dtype=torch.float64)))

    low, high = 0.0, 2.0 * dof + 10.0
    while survival(high) > tail:
        low, high = high, 2.0 * high
    for _ in range(200):  # halving to the last bit; gammaincc itself is good to about 1e-10
        middle = 0.5 * (low + high)
        if middle in (low, high):
            break
        low, high = (middle, high) if survival(middle) > tail else (low, middle)
    return 0.5 * (low + high)


def precision_logdet(cov: torch.Tensor) -> torch.Tensor:
    """``log det(cov^-1)`` `(B,)` of covariances `(B, d, d)`; NaN where cov is not positive
    definite (a degenerate particle cloud), so that such a run never looks "sharper"."""
    return factor_logdet(*torch.linalg.cholesky_ex(cov))


def factor_logdet(factor: torch.Tensor, info: torch.Tensor) -> torch.Tensor:
    """:func:`precision_logdet` from a Cholesky factor `(B, d, d)` already computed and its
    ``info`` `(B,)` (nonzero: the factorisation failed, NaN there)."""
    logdet = -2.0 * factor.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return torch.where(info == 0, logdet, torch.nan)


class LazySchedule:
    """When a lazy controller takes a new model, per run (Abeille & Lazaric 2018).

    A run is due when it has never had a model, when the log-determinant of its posterior
    precision has grown by ``log 2`` since its last model (the posterior's volume has
    halved), or when ``max_period`` steps have passed since then.

    State `(B,)`: ``last_logdet`` (``-inf`` before the first model) and ``age`` (steps since
    the last model).
    """

    def __init__(self, max_period: int = 100):
        if not (isinstance(max_period, int) and max_period >= 1):
            raise InputError(f"max_period must be an int >= 1, got {max_period!r}")
        self.max_period = max_period

    def start(self, runs: int, dtype: torch.dtype) -> None:
        self.last_logdet = torch.full((runs,), -math.inf, dtype=dtype)
        self.age = torch.zeros(runs, dtype=torch.int64)

    def due(self, logdet: torch.Tensor) -> torch.Tensor:
        """`(B,)` bool from the current precision log-determinants `(B,)`."""
        grown = (logdet - self.last_logdet) >= math.log(2.0)
        never = torch.isinf(self.last_logdet)
        return grown | never | (self.age >= self.max_period)

    def renewed(self, mask: torch.Tensor, logdet: torch.Tensor) -> None:
        """Runs ``mask`` `(B,)` took a new model at precision log-determinant ``logdet``."""
        self.last_logdet = torch.where(mask, logdet, self.last_logdet)
        self.age = torch.where(mask, 0, self.age)

    def tick(self) -> None:
        self.age = self.age + 1

    def state_dict(self) -> dict:
        return {"last_logdet": self.last_logdet.clone(), "age": self.age.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.last_logdet, self.age = state["last_logdet"].clone(), state["age"].clone()


class _LazyController(IndirectController):
    """Keeps its model until the :class:`LazySchedule` says a run is due; a due run whose new
    model has no stabilizing gain keeps the old one (counted) and is due again next step."""

    def __init__(self, posterior: PosteriorSpec, max_period: int = 100,
                 noise_floor: float = 1e-6, max_resamples: int = 3, temperature: float = 1.0):
        super().__init__(posterior, noise_floor, max_resamples, temperature)
        self.schedule = LazySchedule(max_period)

    def _update_gain(self):
        self._renew_lazily(self.schedule, self._new_gains)

    def _new_gains(self, index: torch.Tensor):
        """``(K (k, m, n), ok (k,))`` for the due runs ``index`` `(k,)`."""
        raise NotImplementedError


class ThompsonSampling(_LazyController):
    """Thompson sampling with lazy updates (Abeille & Lazaric 2018): the LQR gain of one
    posterior sample, renewed on the :class:`LazySchedule`. BCR is the same rule with a new
    sample every step."""

    key = "ts"

    def _new_gains(self, index):
        return self._sampled_gains(index)


class OptimisticSampling(_LazyController):
    """Optimism in the face of uncertainty, approximated by sampling.

    On the :class:`LazySchedule`, draw ``num_samples`` models from the posterior, keep those
    inside its ``1 - delta`` credible ellipsoid ``(w - mean)' Cov^-1 (w - mean) <=
    chi2_d(1 - delta)`` with a stabilizing solution, and apply the LQR gain of the one with the
    smallest optimal average cost ``trace(X Omega_xi)``. This approximates the optimistic
    controller of Abbasi-Yadkori & Szepesvari (2011), whose exact version optimises over the
    whole confidence set (a non-convex problem); for a non-Gaussian posterior (particles) the
    ellipsoid uses the posterior's mean and covariance.

    Args:
        num_samples: models drawn per renewal; delta: the ellipsoid's miss probability.
    """

    key = "ofu"

    def __init__(self, posterior: PosteriorSpec, num_samples: int = 64, delta: float = 0.05,
                 max_period: int = 100, noise_floor: float = 1e-6, temperature: float = 1.0):
        super().__init__(posterior, max_period, noise_floor, temperature=temperature)
        if not (isinstance(num_samples, int) and num_samples >= 1):
            raise InputError(f"num_samples must be an int >= 1, got {num_samples!r}")
        if not 0 < delta < 1:
            raise InputError(f"delta must be in (0, 1), got {delta!r}")
        self.num_samples, self.delta = num_samples, delta

    def _new_gains(self, index):
        d = self.filter.param_dim
        w = self.filter.sample(self.generator, (self.num_samples,),
                               self.draw_temperature())[:, index]  # (N, k, d)
        mean, cov = self.filter.mean[index], self.filter.covariance[index]
        factor, info = torch.linalg.cholesky_ex(cov)
        white = torch.linalg.solve_triangular(factor, (w - mean).permute(1, 2, 0), upper=False)
        inside = (white.square().sum(-2).T <= chi2_upper_quantile(d, self.delta)) & (info == 0)
        sol = self._gains(w, index)
        noise = self.task.plant.noise_cov
        noise = noise[index] if noise.dim() == 3 else noise
        optimal_cost = (sol.X * noise).sum((-2, -1))  # trace(X Omega), Omega symmetric
        valid = inside & sol.ok
        best = torch.where(valid, optimal_cost, math.inf).argmin(0)  # (k,)
        gain = sol.K[best, torch.arange(index.numel())]
        return gain, valid.any(0)
