"""Controllers for nonlinear plants: LQR on the linearisation of a parameter at the target.

The parameter comes from the true plant (``oracle``), the posterior's point estimate (``ce``:
``exp`` of the posterior mean of ``log theta``, which is theta's posterior median under a
Gaussian in ``log theta``, not its mean) or one posterior sample per run and step (``bcr``,
the Bayesian control rule). The filter runs on
``phi = log(theta)`` with the nonlinear likelihood ``x_{t+1} ~ N(f(x_t, u_t; exp(phi)),
Omega_xi)``; the UKF and the particle filter handle it as they are.
"""

from __future__ import annotations

import torch

from bcr_torch.control.riccati import solve_dare
from bcr_torch.controllers.base import PosteriorController, feedback
from bcr_torch.controllers.posterior import PosteriorSpec
from bcr_torch.inference import FunctionObservation

MODES = ("oracle", "ce", "bcr")


class LinearizedLQR(PosteriorController):
    """``u = clip(-L(theta) x)`` with L the LQR gain of the linearisation for theta.

    Args:
        mode: ``oracle`` (true theta), ``ce`` (``exp`` of the posterior mean of log theta:
            theta's posterior median) or ``bcr`` (posterior sample).
        posterior: backend, prior (over log theta) and drift; unused by the oracle.
    """

    def __init__(self, mode: str, posterior: PosteriorSpec | None = None):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if mode != "oracle" and posterior is None:
            raise ValueError(f"mode {mode!r} needs a posterior")
        self.key = mode
        self.mode = mode
        self.posterior = posterior

    def _start(self):
        plant = self.task.plant
        self.filter = None
        if self.mode != "oracle":
            self.filter = self.posterior.build(parameter_model(plant), self.task.num_runs,
                                               self.task.dtype, self.generator)

    def _theta(self) -> torch.Tensor:
        if self.mode == "oracle":
            return self.task.plant.theta
        if self.mode == "ce":
            return torch.exp(self.filter.mean)
        return torch.exp(self.filter.sample(self.generator))

    def act(self, x):
        plant = self.task.plant
        A, B = plant.linearization(self._theta())
        sol = solve_dare(A, B, self.task.Q, self.task.R, validate=False, max_iter=50)
        self.gain = torch.where(sol.ok[:, None, None], sol.K, self.gain)
        self.failed_solves += (~sol.ok).long()
        return plant.clip(feedback(self.gain, x)), self.gain

    def observe(self, x, u, x_next, cost, alive):
        if self.filter is not None:
            self._learn(x_next, torch.cat([x, u], dim=-1), alive)


def parameter_model(plant) -> FunctionObservation:
    """The likelihood of ``phi = log(theta)`` given a transition of ``plant``:
    ``x_{t+1} ~ N(f(x_t, u_t; exp(phi)), noise_cov)``, context ``[x_t, u_t]`` `(n + m)`."""
    n, m = plant.state_dim, plant.control_dim

    def predict(phi, context):
        return plant.dynamics(context[..., :n], context[..., n:], torch.exp(phi))

    return FunctionObservation(predict, plant.noise_cov, plant.param_dim, n, context_dim=n + m)
