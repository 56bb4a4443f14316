"""Indirect (model-based) adaptive controllers: a posterior over w = vec([F G]) (section 3.1).

Both controllers learn the same way (eq. 2 and 3: random-walk drift, Gaussian likelihood of
x_{t+1}); they differ in how they turn the posterior into a gain:

* :class:`CertaintyEquivalent`: the posterior mean, as if it were the truth.
* :class:`BayesianControlRule`: one sample per run and step, and the LQR gain tailored to it.
"""

from __future__ import annotations

import torch

from bcr_torch.controllers.base import PosteriorController, feedback
from bcr_torch.controllers.posterior import PosteriorSpec
from bcr_torch.observation_models import indirect_observation_model, unpack_dynamics
from bcr_torch.riccati import solve_dare


class IndirectController(PosteriorController):
    """Shared learning part: a filter over w `(B, n(n+m))`.

    Args:
        posterior: backend, prior and drift of w.
        noise_floor: variance added to the diagonal of Omega_xi in the likelihood. The point
            mass's Omega_xi is singular (noiseless position rows) and eq. 3 needs its inverse;
            a small floor keeps the noiseless rows highly informative but finite.
    """

    def __init__(self, posterior: PosteriorSpec, noise_floor: float = 1e-6):
        self.posterior = posterior
        self.noise_floor = noise_floor

    def _start(self):
        task = self.task
        n, m = task.state_dim, task.control_dim
        noise = task.plant.noise_cov + self.noise_floor * torch.eye(n, dtype=task.dtype)
        self.model = indirect_observation_model(n, m, noise)
        self.filter = self.posterior.build(self.model, task.num_runs, task.dtype)

    def observe(self, x, u, x_next, cost, alive):
        self.filter.update(x_next, torch.cat([x, u], dim=-1), mask=alive)

    def _gains(self, w: torch.Tensor):
        """LQR solution for the dynamics w `(B, d)` of every run."""
        F, G = unpack_dynamics(w, self.task.state_dim, self.task.control_dim)
        # 50 doubling steps cover closed loops within 1e-12 of the unit circle; more would only
        # prolong the failure of unstabilizable models (the prior mean G = 0 is one).
        return solve_dare(F, G, self.task.Q, self.task.R, validate=False, max_iter=50)


class CertaintyEquivalent(IndirectController):
    """Gain of the posterior mean. Where the mean model has no stabilizing solution (e.g. the
    prior mean G = 0 makes it unstabilizable if F looks unstable), the previous gain is kept
    (zero at the start) and the step is counted in ``failed_solves``."""

    key = "ce"

    def act(self, x):
        sol = self._gains(self.filter.mean)
        self.gain = torch.where(sol.ok[:, None, None], sol.K, self.gain)
        self.failed_solves += (~sol.ok).long()
        return feedback(self.gain, x), self.gain


class BayesianControlRule(IndirectController):
    """Sample w per run and step, act with the LQR gain of the sample (Theorem 1, indirect).

    A sampled model without a stabilizing solution is redrawn, for the failing runs only, up
    to ``max_resamples`` times; if all draws fail the previous gain is kept and counted.
    """

    key = "bcr"

    def __init__(self, posterior: PosteriorSpec, noise_floor: float = 1e-6,
                 max_resamples: int = 3):
        super().__init__(posterior, noise_floor)
        self.max_resamples = max_resamples

    def act(self, x):
        w = self.filter.sample(self.generator)
        sol = self._gains(w)
        gain, ok = sol.K, sol.ok
        for _ in range(self.max_resamples):
            if bool(ok.all()):
                break
            # Redraw for every run (keeps one generator stream) but use it only where needed.
            retry = self._gains(self.filter.sample(self.generator))
            fix = ~ok & retry.ok
            gain = torch.where(fix[:, None, None], retry.K, gain)
            ok = ok | fix
        self.gain = torch.where(ok[:, None, None], gain, self.gain)
        self.failed_solves += (~ok).long()
        return feedback(self.gain, x), self.gain
