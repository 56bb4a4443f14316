"""Controllers for output-feedback plants (``y = C x + v``): they see outputs, never states.

Each keeps the Rao-Blackwellised particle filter's posterior over ``theta = vec([F G])``
(:class:`~bcr_torch.inference.rbpf.RaoBlackwellizedParticleFilter`: C, W and V known), which
takes every output with the input applied since the previous one, and differs in the model
it acts on:

* :class:`OutputBayesianControlRule` (``bcr``): per step one particle drawn by weight, its
  LQR gain applied to *its own* filtered state: ``u = -K(theta_i) xhat_i``. Invariant to the
  realisation's similarity transforms (with p < n outputs, x_j -> -x_j of an unseen
  coordinate gives the same outputs), which leave every particle's ``K xhat`` unchanged.
* :class:`OutputCertaintyEquivalent` (``ce``): the LQG controller of the posterior-mean model:
  its steady Kalman filter (its own estimate) and its LQR gain, renewed every step. Where the
  posterior has two mirror modes the mean model is neither.
* :class:`OutputThompsonSampling` (``ts``): the LQG controller of one drawn particle's model,
  renewed on the lazy schedule (the posterior precision's log-determinant grew by log 2, or
  ``max_period`` steps), its own estimate started at that particle's.

A model without a stabilising solution keeps the previous gain (zero at the start). The
oracle is :class:`~bcr_torch.running.output_feedback.OracleLQG`.
"""

from __future__ import annotations

import math

import torch

from bcr_torch.control.lqg import solve_lqg
from bcr_torch.control.riccati import solve_dare

__all__ = ["OutputBayesianControlRule", "OutputCertaintyEquivalent", "OutputThompsonSampling"]


class _OutputController:
    """The shared part: the RBPF posterior, the last input, the gains.

    Args:
        num_particles: the RBPF's cloud; prior_std: the prior N(0, prior_std^2 I) over theta
            (a weak prior: no nominal model); mh_sweeps: its moves per resampling.
    """

    key = ""

    def __init__(self, num_particles: int = 1000, prior_std: float = 1.0, mh_sweeps: int = 3):
        from bcr_torch.support.checks import int_at_least, number_in

        self.num_particles = int_at_least(num_particles, "num_particles", 2)
        self.prior_std = number_in(prior_std, "prior_std", 0.0, 1e150)
        self.mh_sweeps = int_at_least(mh_sweeps, "mh_sweeps", 0)

    def start(self, task, generator: torch.Generator) -> None:
        from bcr_torch.inference.rbpf import RaoBlackwellizedParticleFilter

        plant = task.plant
        n, m = plant.state_dim, plant.control_dim
        d = n * (n + m)
        self.task, self.generator = task, generator
        seed = int(torch.randint(0, 2**62, (), generator=generator))
        self.filter = RaoBlackwellizedParticleFilter(
            n, m, plant.C, plant.noise_cov, plant.obs_noise_cov, torch.zeros(d),
            self.prior_std**2 * torch.eye(d), runs=task.num_runs,
            num_particles=self.num_particles, mh_sweeps=self.mh_sweeps, seed=seed)
        self.u_prev = None
        self.gain = torch.zeros(task.num_runs, m, n, dtype=task.dtype)

    def _lqr(self, theta: torch.Tensor) -> torch.Tensor:
        """The LQR gains `(B, m, n)` of theta `(B, d)`; the previous gain where one fails."""
        F, G = self.filter.matrices(theta)
        B = theta.shape[0]
        solution = solve_dare(F, G, self.task.Q.expand(B, *self.task.Q.shape),
                              self.task.R.expand(B, *self.task.R.shape))
        return torch.where(solution.ok[:, None, None], solution.K, self.gain)

    def act(self, y: torch.Tensor) -> torch.Tensor:
        self.filter.update(y, self.u_prev)
        u = self._input(y)
        self.u_prev = u
        return u

    def observe(self, y, u, y_next) -> None:
        pass  # the filter takes y_next with u at the next act

    def _input(self, y: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class OutputBayesianControlRule(_OutputController):
    key = "bcr"

    def _input(self, y):
        theta, estimate = self.filter.sample(self.generator)
        self.gain = self._lqr(theta)
        return -(self.gain @ estimate[..., None])[..., 0]


class _OwnFilter(_OutputController):
    """A controller acting with the LQG controller of one model and its own state estimate
    (that model's steady Kalman filter)."""

    def start(self, task, generator):
        super().start(task, generator)
        self.estimate = None  # filtered, (B, n)
        self.F = self.G = self.L = None

    def _adopt(self, theta: torch.Tensor, renew: torch.Tensor) -> None:
        """Runs ``renew`` `(B,)` take the LQG controller of theta `(B, d)` where it solves."""
        task, plant = self.task, self.task.plant
        F, G = self.filter.matrices(theta)
        B, n, p = theta.shape[0], plant.state_dim, plant.output_dim
        solution = solve_lqg(F, G, plant.C.expand(B, p, n), plant.noise_cov.expand(B, n, n),
                             plant.obs_noise_cov.expand(B, p, p), task.Q.expand(B, n, n),
                             task.R.expand(B, *task.R.shape))
        take = renew & solution.ok
        if self.F is None:
            self.F, self.G, self.L = F.clone(), G.clone(), solution.kalman_gain.clone()
            self.F[~take], self.G[~take], self.L[~take] = 0.0, 0.0, 0.0
        else:
            self.F = torch.where(take[:, None, None], F, self.F)
            self.G = torch.where(take[:, None, None], G, self.G)
            self.L = torch.where(take[:, None, None], solution.kalman_gain, self.L)
        self.gain = torch.where(take[:, None, None], solution.control.K, self.gain)

    def _track(self, y: torch.Tensor) -> None:
        """The own estimate: predicted with the adopted model and the last input, corrected
        with y by its steady gain."""
        C = self.task.plant.C
        if self.estimate is None:
            self.estimate = self.filter.state_estimate()
            return
        predicted = (self.F @ self.estimate[..., None] + self.G @ self.u_prev[..., None])[..., 0]
        innovation = y - predicted @ C.mT
        self.estimate = predicted + (self.L @ innovation[..., None])[..., 0]


class OutputCertaintyEquivalent(_OwnFilter):
    key = "ce"

    def _input(self, y):
        self._track(y)
        self._adopt(self.filter.mean, torch.ones(self.task.num_runs, dtype=torch.bool))
        return -(self.gain @ self.estimate[..., None])[..., 0]


class OutputThompsonSampling(_OwnFilter):
    key = "ts"

    def __init__(self, num_particles: int = 1000, prior_std: float = 1.0, mh_sweeps: int = 3,
                 max_period: int = 100):
        super().__init__(num_particles, prior_std, mh_sweeps)
        from bcr_torch.support.checks import int_at_least

        self.max_period = int_at_least(max_period, "max_period", 1)

    def start(self, task, generator):
        super().start(task, generator)
        self.last_logdet = torch.full((task.num_runs,), -math.inf, dtype=task.dtype)
        self.age = torch.zeros(task.num_runs, dtype=torch.int64)

    def _input(self, y):
        self._track(y)
        logdet = -torch.linalg.slogdet(self.filter.covariance)[1]  # of the precision
        due = torch.isinf(self.last_logdet) | (logdet - self.last_logdet >= math.log(2.0)) \
            | (self.age >= self.max_period)
        if bool(due.any()):
            theta, estimate = self.filter.sample(self.generator)
            self._adopt(theta, due)
            self.estimate = torch.where(due[:, None], estimate, self.estimate)
            self.last_logdet = torch.where(due, logdet, self.last_logdet)
            self.age = torch.where(due, 0, self.age)
        self.age = self.age + 1
        return -(self.gain @ self.estimate[..., None])[..., 0]
