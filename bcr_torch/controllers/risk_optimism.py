"""``ofu-auto``: optimism as strong as the posterior's risk that acting on the mean is unsafe.

``ofu-anneal`` anneals its optimism by how far the posterior has shrunk from the prior, so its
exploration is set by the prior's scale (docs/regret.md). This controller sets it from the
current posterior and the task alone, with no constant to tune:

* **Temperature = the posterior probability that CE's gain destabilises the plant.** At each
  renewal it draws N models from the posterior and counts the share on which the gain the run
  would otherwise use (the certainty-equivalent gain; the previous gain where the mean model
  has no solution) leaves the closed loop unstable: ``T = P(rho(F - G K_ce) >= 1)``, a number in
  [0, 1], dimensionless, unchanged by units, and a function of the posterior alone. Its
  optimistic draws have the posterior covariance times T: full optimism (``ofu``) where the
  mean model cannot even be trusted to stabilise (an unprimed plant, a wrong prior), CE where
  no posterior draw is put at risk by the CE gain. Being a tail probability, T falls to 0 as
  soon as the data rule out the unstable models, faster than any power of the posterior's
  width: the exploration ends where its cost would be the larger loss.
* **Renewed every step.** The lazy schedule (``ts``'s, Abeille & Lazaric 2018: the precision's
  determinant doubled, or ``max_period`` steps) only picks the optimistic *direction*: the
  adopted model is kept as a whitened offset ``z = L^-1 (w_opt - mean)`` from the posterior
  mean, and every step's gain is the LQR gain of ``mean_t + L_t z`` (L the Cholesky factor of
  the posterior covariance), so the model follows the posterior between renewals instead of
  staying frozen (the lazy penalty of ``ts`` and ``ofu``); z = 0 is every-step CE.

The ideas measured against it and dropped (an expected-excess-cost temperature, a
posterior-predictive guard) are in docs/regret.md with their numbers.
"""

from __future__ import annotations

import math

import torch

from bcr_torch.control.metrics import stationary_cost
from bcr_torch.controllers.indirect import (
    OptimisticSampling,
    chi2_upper_quantile,
    factor_logdet,
)
from bcr_torch.controllers.posterior import PosteriorSpec
from bcr_torch.inference import GaussianFilter
from bcr_torch.systems.observation_models import unpack_dynamics


class RiskTemperedOptimism(OptimisticSampling):
    """Optimism at the temperature of CE's posterior probability of instability (module
    docstring).

    Args:
        posterior: backend, prior and drift of w = vec([F G]).
        num_samples: N, posterior draws per renewal (checked against the CE gain, and searched
            for the optimistic model where T > 0).
        delta: the credible ellipsoid's miss probability, as for ``ofu``.
        max_period: the lazy schedule's longest period between renewals.
        noise_floor: as for every indirect learner.

    State per run: ``direction`` `(B, d)` (the whitened offset z; zero: CE), ``risk`` `(B,)`
    (T at the last renewal; NaN before the first) and ``optimistic`` `(B,)` (off the mean).
    """

    key = "ofu-auto"

    def __init__(self, posterior: PosteriorSpec, num_samples: int = 64, delta: float = 0.05,
                 max_period: int = 100, noise_floor: float = 1e-6):
        super().__init__(posterior, num_samples, delta, max_period, noise_floor)

    def _start(self):
        super()._start()
        B, d = self.task.num_runs, self.filter.param_dim
        self.direction = torch.zeros(B, d, dtype=self.task.dtype)
        self.risk = torch.full((B,), math.nan, dtype=self.task.dtype)
        self.optimistic = torch.zeros(B, dtype=torch.bool)
        self.radius = chi2_upper_quantile(d, self.delta)  # the credible ellipsoid's squared radius

    def draw_temperature(self):
        """`(B,)`: T of each run's last renewal (1 before the first: nothing is known)."""
        return torch.nan_to_num(self.risk, nan=1.0)

    # ------------------------------------------------------------------ every step
    def _update_gain(self):
        schedule = self.schedule
        factor, info = torch.linalg.cholesky_ex(self.filter.covariance)  # once per step
        logdet = factor_logdet(factor, info)
        due = schedule.due(logdet)
        if bool(due.any()):
            index = due.nonzero()[:, 0]
            settled = torch.zeros_like(due)
            settled[index] = self._renew(index, factor[index], info[index])
            schedule.renewed(settled, logdet)  # a run still without its model: due again
        schedule.tick()
        mean = self.filter.mean
        model = mean
        if bool(self.optimistic.any()):
            offset = (factor @ self.direction[..., None])[..., 0]
            model = torch.where(((info == 0) & self.optimistic)[:, None], mean + offset, mean)
        sol = self._gains(model)
        gain, ok = sol.K, sol.ok
        retry = ~ok & self.optimistic
        if bool(retry.any()):  # an optimistic model without a solution: the mean's gain there
            index = retry.nonzero()[:, 0]
            ce = self._gains(mean[index], index)
            fixed = torch.zeros_like(retry)
            fixed[index] = ce.ok
            ce_gain = gain.clone()
            ce_gain[index] = ce.K
            gain = torch.where(fixed[:, None, None], ce_gain, gain)
            ok = ok | fixed
        self.gain = torch.where(ok[:, None, None], gain, self.gain)
        self.failed_solves += (~ok).long()
        self.new_models += ok.long()

    # ------------------------------------------------------------------ renewals
    def _renew(self, index: torch.Tensor, factor: torch.Tensor,
               info: torch.Tensor) -> torch.Tensor:
        """T and the optimistic direction of the runs ``index`` `(k,)` (``factor`` `(k, d, d)`
        their covariances' Cholesky factors, ``info`` `(k,)` nonzero where that failed).
        Returns `(k,)` bool: settled (T = 0, or an optimistic model found); a run at T > 0
        without one acts as CE this step and renews again at the next."""
        n, m = self.task.state_dim, self.task.control_dim
        mean = self.filter.mean[index]
        w = self._draws(index, mean, factor, info)  # (N, k, d)
        Q, R = self._cost_matrices(index)
        noise = self.task.plant.noise_cov
        noise = noise[index] if noise.dim() == 3 else noise
        ce = self._gains(mean, index)
        current = torch.where(ce.ok[:, None, None], ce.K, self.gain[index])
        F, G = unpack_dynamics(w, n, m)
        unstable = ~torch.isfinite(stationary_cost(F, G, Q, R, current, noise))  # (N, k)
        risk = unstable.to(mean.dtype).mean(0)
        self.risk[index] = risk
        self.direction[index] = 0.0
        self.optimistic[index] = False
        if not bool((risk > 0).any()):
            return torch.ones_like(risk, dtype=torch.bool)  # CE until the next renewal

        # The optimistic model among the draws at temperature T (the same random numbers):
        # inside the posterior's credible ellipsoid, the smallest optimal cost trace(X W).
        tempered = mean + risk.sqrt()[:, None] * (w - mean)
        white = torch.linalg.solve_triangular(factor, (tempered - mean).permute(1, 2, 0),
                                              upper=False)  # (k, d, N)
        inside = (white.square().sum(-2).T <= self.radius) & (info == 0)
        sol = self._gains(tempered, index)
        cost = torch.where(inside & sol.ok, (sol.X * noise).sum((-2, -1)), math.inf)
        best = cost.argmin(0)
        adopt = torch.isfinite(cost.min(0).values) & (risk > 0)
        runs = torch.arange(index.numel())
        self.direction[index] = torch.where(adopt[:, None], white[runs, :, best], 0.0)
        self.optimistic[index] = adopt
        return adopt | (risk == 0) | (info != 0)  # no factor: nothing to retry with

    def _draws(self, index, mean, factor, info) -> torch.Tensor:
        """`(N, k, d)` posterior draws for the due runs: for a Gaussian posterior from the
        step's Cholesky factors and normals for those runs alone (a renewal of one run in a
        batch of B does not pay for B); otherwise the filter's own draws for every run."""
        if isinstance(self.filter, GaussianFilter) and bool((info == 0).all()):
            noise = torch.randn(self.num_samples, *mean.shape, generator=self.generator,
                                dtype=mean.dtype)
            return mean + (factor @ noise[..., None])[..., 0]
        return self.filter.sample(self.generator, (self.num_samples,))[:, index]

    # ------------------------------------------------------------------ checkpoints
    def _extra_state(self):
        return {**super()._extra_state(), "direction": self.direction.clone(),
                "risk": self.risk.clone(), "optimistic": self.optimistic.clone()}

    def _load_extra_state(self, state):
        super()._load_extra_state(state)
        self.direction = state["direction"].clone()
        self.risk = state["risk"].clone()
        self.optimistic = state["optimistic"].clone()
