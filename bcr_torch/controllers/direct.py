"""Direct adaptive control (section 3.2): learn the Q-function, not the plant.

* :class:`DirectBayesianControlRule`: a posterior over the Cholesky factor m of the Q-function
  matrix M = m^T m from the Bellman-residual likelihood of the observed cost; per step a sample
  of m gives the gain L = M22^{-1} M21 (u = -L x).
* :class:`PolicyIteration`: Bradtke's (1993) Q-learning policy iteration for LQ, the paper's
  baseline: recursive least squares on the Bellman equation of the current policy, exploration
  noise on the control, and a policy improvement every ``improve_every`` steps.
"""

from __future__ import annotations

import torch

from bcr_torch.control.riccati import solve_dare
from bcr_torch.controllers.base import Controller, PosteriorController, feedback
from bcr_torch.controllers.posterior import PosteriorSpec
from bcr_torch.errors import InputError
from bcr_torch.systems.observation_models import (
    direct_cost_observation_model,
    gain_from_q_matrix,
    whitened_prior,
)


class DirectBayesianControlRule(PosteriorController):
    """BCR over the unconstrained Cholesky parameters of M (10 numbers for n = m = 2).

    The diagonal of m is positive by construction (exp), so no update is ever discarded.

    Args:
        posterior: backend (the paper: UKF with unweighted means), prior over the
            unconstrained parameters (mean 0 is M = I) and drift.
        cost_noise_std: sigma of the cost likelihood.
        whiten_steps: 0 keeps the prior on m itself and ``cost_noise_std`` as the
            likelihood's sigma (the paper). ``T > 0`` whitens both after T steps (the
            ill-conditioned case, M's entries of different orders), per run, from the
            posterior the T steps gave: the scales ``d_j = sqrt(M_jj)`` of z's coordinates
            at its mean (``DirectCostObservation.preconditioner``)
            put the prior on ``m_w = m diag(d)^-1`` (``M_w`` of unit diagonal, m_w of order
            1 in every direction), and the likelihood's sigma becomes the root mean square
            of the T steps' Bellman residuals at that mean (at least ``cost_noise_std``):
            with process noise the residual ``c - z^T M z + z'^T M z'`` of the true M is not
            the cost's noise alone (its mean is ``tr(S Omega)``, its spread grows with the
            state). The posterior is then rebuilt from the same T steps. Both follow z's
            units and the cost's scale instead of being fixed at M = I and at a sigma set
            by hand; the data are used twice (empirical Bayes).
    """

    key = "bcr"

    def __init__(self, posterior: PosteriorSpec, cost_noise_std: float, whiten_steps: int = 0):
        if not isinstance(whiten_steps, int) or isinstance(whiten_steps, bool) \
                or whiten_steps < 0:
            raise InputError(f"whiten_steps: expected an int >= 0, got {whiten_steps!r}")
        self.posterior = posterior
        self.cost_noise_std = cost_noise_std
        self.whiten_steps = whiten_steps

    def _start(self):
        n, m = self.task.state_dim, self.task.control_dim
        self.model = direct_cost_observation_model(n, m, self.cost_noise_std)
        self.filter = self.posterior.build(self.model, self.task.num_runs, self.task.dtype,
                                           self.generator)
        self.scale = None  # (B, n+m) once whitened
        self.residual_std = None  # (B,) once whitened
        self.held = []  # the transitions before whitening, replayed under the new prior

    def act(self, x):
        theta = self.filter.sample(self.generator)
        M = self.model.transform.to_matrix(theta)
        self.gain = gain_from_q_matrix(M, self.task.state_dim)
        return feedback(self.gain, x), self.gain

    def observe(self, x, u, x_next, cost, alive):
        observation, context = cost[:, None], torch.cat([x, u, x_next], dim=-1)
        self._learn(observation, context, alive)
        if self.whiten_steps and self.scale is None:
            self.held.append((observation, context, alive))
            if len(self.held) >= self.whiten_steps:
                self._whiten()

    def _whitened_filter(self, generator):
        n, m = self.task.state_dim, self.task.control_dim
        self.model = direct_cost_observation_model(n, m, self.residual_std)
        d = self.model.param_dim
        dtype = self.task.dtype
        prior = whitened_prior(self.model.transform, self.scale,
                               self.posterior.prior_mean_vector(d, dtype),
                               self.posterior.prior_std_vector(d, dtype))
        return self.posterior.build(self.model, self.task.num_runs, dtype, generator, prior)

    def _whiten(self):
        """The scales and the residual sigma from the posterior the held steps gave under
        the spec's prior, then the posterior rebuilt from the same steps under the whitened
        prior (an exact backend's posterior is the one it would have had with that prior
        and sigma from the start)."""
        mean = self.filter.mean
        self.scale = self.model.preconditioner(mean)
        squares = torch.zeros_like(mean[:, 0])
        count = torch.zeros_like(squares)
        for observation, context, alive in self.held:
            residual = (observation - self.model.predict(mean, context))[:, 0]
            live = alive & torch.isfinite(residual)
            squares = squares + torch.where(live, residual.square(), 0.0)
            count = count + live.to(count.dtype)
        rms = (squares / count.clamp_min(1)).sqrt()
        self.residual_std = torch.where(torch.isfinite(rms), rms, 0.0).clamp_min(
            self.cost_noise_std)
        self.filter = self._whitened_filter(self.generator)
        self._inputs_checked = False
        for observation, context, alive in self.held:
            self._learn(observation, context, alive)
        self.held = []

    def _extra_state(self):
        return {**super()._extra_state(), "scale": self.scale,
                "residual_std": self.residual_std,
                "held": [tuple(t.clone() for t in step) for step in self.held]}

    def _load_extra_state(self, state):
        self.scale, self.residual_std = state["scale"], state["residual_std"]
        self.held = [tuple(t.clone() for t in step) for step in state["held"]]
        if self.scale is not None:  # the filter's prior is the whitened one
            self.filter = self._whitened_filter(None)
        super()._load_extra_state(state)


def quadratic_features(z: torch.Tensor) -> torch.Tensor:
    """Features of ``z^T H z`` linear in the upper triangle of symmetric H.

    z `(B, k)` -> `(B, k(k+1)/2)`: ``z_i^2`` on the diagonal, ``2 z_i z_j`` above it.
    """
    k = z.shape[-1]
    i, j = torch.triu_indices(k, k)
    scale = torch.where(i == j, 1.0, 2.0).to(z.dtype)
    return z[:, i] * z[:, j] * scale


def symmetric_from_upper(theta: torch.Tensor, k: int) -> torch.Tensor:
    """`(B, k(k+1)/2)` upper-triangle parameters -> symmetric `(B, k, k)`."""
    i, j = torch.triu_indices(k, k)
    H = torch.zeros(theta.shape[0], k, k, dtype=theta.dtype)
    H[:, i, j] = theta
    H[:, j, i] = theta
    return H


class PolicyIteration(Controller):
    """Bradtke's policy iteration with a Q-function estimated by recursive least squares.

    The Bellman equation of the current policy L, ``z^T H z - z'^T H z' = c`` with
    ``z = (x, u)`` and ``z' = (x', -L x')``, is linear in H; RLS estimates it from the
    transitions. Every ``improve_every`` steps the policy becomes ``L = H22^{-1} H21`` (kept
    unchanged, and counted, where H22 is not positive definite) and RLS restarts from
    ``rls_init * I``. Exploration: ``u = -L x + e``, e ~ N(0, exploration_std^2 I).

    Bradtke's convergence proof assumes a stabilizing initial policy (the undiscounted
    Q-function of a non-stabilizing one does not exist). ``initial_cost_ratio = r > 0`` gives
    it one: the LQR gain of the true plant for the cautious cost (I, r I), a small gain that
    stabilizes; ``r = 0`` starts from L = 0 instead.
    """

    key = "pi"

    def __init__(self, improve_every: int = 100, exploration_std: float = 0.2,
                 rls_init: float = 100.0, initial_cost_ratio: float = 10.0):
        self.improve_every = improve_every
        self.exploration_std = exploration_std
        self.rls_init = rls_init
        self.initial_cost_ratio = initial_cost_ratio

    def _start(self):
        k = self.task.state_dim + self.task.control_dim
        p = k * (k + 1) // 2
        B = self.task.num_runs
        self.theta = torch.zeros(B, p, dtype=self.task.dtype)
        self.P = self.rls_init * torch.eye(p, dtype=self.task.dtype).expand(B, p, p).clone()
        self.steps = 0
        if self.initial_cost_ratio > 0:
            n, m = self.task.state_dim, self.task.control_dim
            plant, dtype = self.task.plant, self.task.dtype
            sol = solve_dare(plant.F.expand(B, n, n), plant.G.expand(B, n, m),
                             torch.eye(n, dtype=dtype),
                             self.initial_cost_ratio * torch.eye(m, dtype=dtype))
            self.gain = torch.where(sol.ok[:, None, None], sol.K, self.gain)

    def act(self, x):
        B, m = x.shape[0], self.task.control_dim
        noise = self.exploration_std * torch.randn(B, m, generator=self.generator,
                                                   dtype=x.dtype)
        return feedback(self.gain, x) + noise, self.gain

    def observe(self, x, u, x_next, cost, alive):
        z = torch.cat([x, u], dim=-1)
        z_next = torch.cat([x_next, feedback(self.gain, x_next)], dim=-1)
        phi = quadratic_features(z) - quadratic_features(z_next)  # (B, p)
        Pphi = (self.P @ phi[..., None])[..., 0]
        denom = 1.0 + (phi * Pphi).sum(-1)
        k = Pphi / denom[:, None]
        err = cost - (phi * self.theta).sum(-1)
        live = alive[:, None]
        self.theta = torch.where(live, self.theta + k * err[:, None], self.theta)
        self.P = torch.where(live[..., None], self.P - k[..., None] * Pphi[..., None, :],
                             self.P)
        self.steps += 1
        if self.steps % self.improve_every == 0:
            self._improve()

    def _improve(self):
        n = self.task.state_dim
        k = n + self.task.control_dim
        H = symmetric_from_upper(self.theta, k)
        H22 = H[:, n:, n:]
        _, info = torch.linalg.cholesky_ex(H22)
        ok = (info == 0) & torch.isfinite(H).all(-1).all(-1)
        eye = torch.eye(k - n, dtype=H.dtype)
        safe = torch.where(ok[:, None, None], H22, eye)
        L = torch.linalg.solve(safe, H[:, n:, :n])
        self.gain = torch.where(ok[:, None, None], L, self.gain)
        self.failed_solves += (~ok).long()
        p = self.P.shape[-1]
        self.P = self.rls_init * torch.eye(p, dtype=H.dtype).expand_as(self.P).clone()

    def _extra_state(self):
        return {"theta": self.theta.clone(), "P": self.P.clone(), "steps": self.steps}

    def _load_extra_state(self, state):
        self.theta, self.P, self.steps = state["theta"].clone(), state["P"].clone(), \
            state["steps"]


class Oracle(Controller):
    """Knows the true plant: always the optimal gain L* (reference for cost and regret)."""

    key = "oracle"

    def _start(self):
        self.gain = self.task.optimal.K.clone()

    def plant_switched(self, task):
        self.gain = task.optimal.K.clone()

    def act(self, x):
        return feedback(self.gain, x), self.gain
