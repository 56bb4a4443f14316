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
from bcr_torch.systems.observation_models import direct_cost_observation_model, gain_from_q_matrix


class DirectBayesianControlRule(PosteriorController):
    """BCR over the unconstrained Cholesky parameters of M (10 numbers for n = m = 2).

    The diagonal of m is positive by construction (exp), so no update is ever discarded.

    Args:
        posterior: backend (the paper: UKF with unweighted means), prior over the
            unconstrained parameters (mean 0 is M = I) and drift.
        cost_noise_std: sigma of the cost likelihood.
    """

    key = "bcr"

    def __init__(self, posterior: PosteriorSpec, cost_noise_std: float):
        self.posterior = posterior
        self.cost_noise_std = cost_noise_std

    def _start(self):
        n, m = self.task.state_dim, self.task.control_dim
        self.model = direct_cost_observation_model(n, m, self.cost_noise_std)
        self.filter = self.posterior.build(self.model, self.task.num_runs, self.task.dtype,
                                           self.generator)

    def act(self, x):
        theta = self.filter.sample(self.generator)
        M = self.model.transform.to_matrix(theta)
        self.gain = gain_from_q_matrix(M, self.task.state_dim)
        return feedback(self.gain, x), self.gain

    def observe(self, x, u, x_next, cost, alive):
        self._learn(cost[:, None], torch.cat([x, u, x_next], dim=-1), alive)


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
