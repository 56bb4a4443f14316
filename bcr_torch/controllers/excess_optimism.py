"""``ofu-auto``: optimism whose strength is what ignorance costs now, read off the posterior.

``ofu-anneal`` anneals its optimism by how far the posterior has shrunk from the prior, so its
exploration is set by the prior's scale (docs/regret.md). This controller sets it from the
current posterior and the task alone, with no constant to tune:

* **Temperature = CE's expected excess cost.** At each renewal it draws N models from the
  posterior and prices the certainty-equivalent gain on them:
  ``rho = mean_i min(J_i(K_ce) / J*_i, cap) - 1``, the relative excess cost that acting on the
  mean is expected to pay (Bayes risk of CE, dimensionless, so invariant to units and to the
  prior once the data dominate). The optimistic draws then have the posterior covariance times
  ``T = min(1, rho)``: full optimism (``ofu``) where CE is expected to cost twice the optimum or
  more (an unprimed plant, where the mean model is not even stabilisable), and CE in the limit
  as the posterior sharpens (rho falls like the posterior variance).
* **Renewed every step.** The lazy schedule only picks the optimistic *direction*: the adopted
  model is kept as a whitened offset ``z = L^-1 (w_opt - mean)`` from the posterior mean, and
  every step's gain is the LQR gain of ``mean_t + L_t z`` (L the posterior covariance's
  Cholesky factor), so the model follows the posterior between renewals instead of staying
  frozen (the lazy penalty of ``ts`` / ``ofu``); z = 0 is every-step CE.
* **A posterior-predictive guard.** The optimistic gain is adopted only if it stabilises at
  least as large a share of the posterior draws as the gain the run would otherwise use
  (CE's, or its previous gain where the mean model has no solution); otherwise the run acts
  as CE until its next renewal.
"""

from __future__ import annotations

import math

import torch

from bcr_torch.control.metrics import stationary_cost
from bcr_torch.controllers.indirect import (
    OptimisticSampling,
    chi2_quantile,
    precision_logdet,
)
from bcr_torch.controllers.posterior import PosteriorSpec
from bcr_torch.errors import InputError
from bcr_torch.systems.observation_models import unpack_dynamics


class ExcessCostOptimism(OptimisticSampling):
    """Optimism at the temperature of CE's posterior expected excess cost (module docstring).

    Args:
        posterior: backend, prior and drift of w = vec([F G]).
        num_samples: N, posterior draws per renewal (priced and searched).
        delta: the credible ellipsoid's miss probability, as for ``ofu``.
        cap: a draw's relative cost ``J_i(K) / J*_i`` counts at most ``cap`` (an unstable
            loop: infinite otherwise); > 1.
        max_period: the lazy schedule's longest period between renewals.
        guard: adopt an optimistic gain only if it stabilises as many draws as the gain it
            replaces (False: always adopt it, the measured alternative).

    State per run: ``direction`` `(B, d)` (the whitened offset z; zero: CE) and ``excess``
    `(B,)` (rho at the last renewal; NaN before it).
    """

    key = "ofu-auto"

    def __init__(self, posterior: PosteriorSpec, num_samples: int = 64, delta: float = 0.05,
                 cap: float = 10.0, max_period: int = 100, noise_floor: float = 1e-6,
                 guard: bool = True, rule: str = "excess"):
        super().__init__(posterior, num_samples, delta, max_period, noise_floor)
        self.rule = rule
        if isinstance(cap, bool) or not (isinstance(cap, (int, float)) and 1 < cap < math.inf):
            raise InputError(f"cap must be a finite number > 1, got {cap!r}")
        if not isinstance(guard, bool):
            raise InputError(f"guard must be True or False, got {guard!r}")
        self.cap, self.guard = float(cap), guard

    def _start(self):
        super()._start()
        B, d = self.task.num_runs, self.filter.param_dim
        self.direction = torch.zeros(B, d, dtype=self.task.dtype)
        self.excess = torch.full((B,), math.nan, dtype=self.task.dtype)
        self.optimistic = torch.zeros(B, dtype=torch.bool)  # runs now off the mean
        self.radius = chi2_quantile(d, 1 - self.delta)  # the credible ellipsoid's squared radius

    def draw_temperature(self):
        """`(B,)`: ``min(1, rho)`` of each run's last renewal (1 before the first)."""
        return torch.nan_to_num(self.excess, nan=1.0).clamp(0.0, 1.0)

    # ------------------------------------------------------------------ every step
    def _update_gain(self):
        schedule = self.schedule
        factor, info = torch.linalg.cholesky_ex(self.filter.covariance)  # one per step
        logdet = torch.where(info == 0, -2.0 * factor.diagonal(dim1=-2, dim2=-1).log().sum(-1),
                             torch.nan)  # precision_logdet, from the same factor
        due = schedule.due(logdet)
        if bool(due.any()):
            index = due.nonzero()[:, 0]
            self._renew(index, factor[index], info[index])
            schedule.renewed(due, logdet)
        schedule.tick()
        mean = self.filter.mean
        offset = (factor @ self.direction[..., None])[..., 0]
        model = torch.where(((info == 0) & self.optimistic)[:, None], mean + offset, mean)
        sol = self._gains(model)
        gain, ok = sol.K, sol.ok
        if not bool(ok.all()) and bool(self.optimistic.any()):
            # An optimistic model without a solution: the mean's gain for those runs instead.
            retry = ~ok & self.optimistic
            ce = self._gains(mean)
            gain = torch.where(retry[:, None, None] & ce.ok[:, None, None], ce.K, gain)
            ok = ok | (retry & ce.ok)
        self.gain = torch.where(ok[:, None, None], gain, self.gain)
        self.failed_solves += (~ok).long()
        self.new_models += ok.long()

    # ------------------------------------------------------------------ renewals
    def _renew(self, index: torch.Tensor, factor: torch.Tensor, info: torch.Tensor) -> None:
        """Price CE on N posterior draws and pick the optimistic direction, for the runs
        ``index`` `(k,)` (``factor`` `(k, d, d)`: their covariances' Cholesky factors, ``info``
        `(k,)` nonzero where that failed)."""
        n, m = self.task.state_dim, self.task.control_dim
        mean = self.filter.mean[index]
        w = self.filter.sample(self.generator, (self.num_samples,))[:, index]  # (N, k, d)
        F, G = unpack_dynamics(w, n, m)
        Q, R = self._cost_matrices(index)
        noise = self.task.plant.noise_cov
        noise = noise[index] if noise.dim() == 3 else noise
        drawn = self._gains(w, index)
        optimal = torch.where(drawn.ok, (drawn.X * noise).sum((-2, -1)), math.nan)  # J*_i

        ce = self._gains(mean, index)
        current = torch.where(ce.ok[:, None, None], ce.K, self.gain[index])  # what it would use
        J_current = stationary_cost(F, G, Q, R, current, noise)
        ratio = self._relative_cost(J_current, optimal)  # (N, k)
        excess = torch.where(ce.ok, ratio.nanmean(0) - 1.0, self.cap - 1.0)
        excess = torch.nan_to_num(excess, nan=self.cap - 1.0)  # no draw solvable: know nothing
        solvable_ = torch.isfinite(optimal)
        if self.rule == "unstable":
            excess = ((~torch.isfinite(J_current)) & solvable_).sum(0) / solvable_.sum(0).clamp_min(1)
            excess = torch.where(ce.ok, excess, 1.0).to(w.dtype)
        elif self.rule == "double":
            excess = ((J_current > 2 * optimal) & solvable_).sum(0) / solvable_.sum(0).clamp_min(1)
            excess = torch.where(ce.ok, excess, 1.0).to(w.dtype)
        temperature = excess.clamp(0.0, 1.0)
        self.excess[index] = excess
        self.direction[index] = 0.0
        self.optimistic[index] = False
        if not bool((temperature > 0).any()):
            return  # every due run acts as CE until its next renewal

        # The optimistic model among the draws at that temperature (same random numbers).
        tempered = mean + temperature.sqrt()[:, None] * (w - mean)
        white = torch.linalg.solve_triangular(factor, (tempered - mean).permute(1, 2, 0),
                                              upper=False)  # (k, d, N)
        inside = (white.square().sum(-2).T <= self.radius) & (info == 0)
        # At T = 1 the tempered draws are the draws (their DAREs are solved); at T = 0 there
        # is nothing to pick.
        sol = drawn if bool((temperature == 1).all()) else self._gains(tempered, index)
        cheapest = torch.where(inside & sol.ok, (sol.X * noise).sum((-2, -1)), math.inf)
        best = cheapest.argmin(0)
        found = torch.isfinite(cheapest.min(0).values)
        runs = torch.arange(index.numel())
        adopt = found & (temperature > 0)  # noqa
        if self.guard:
            J_opt = stationary_cost(F, G, Q, R, sol.K[best, runs], noise)
            solvable = torch.isfinite(optimal)
            share_opt = (torch.isfinite(J_opt) & solvable).sum(0)
            share_current = (torch.isfinite(J_current) & solvable).sum(0)
            adopt = adopt & (share_opt >= share_current)
        self.direction[index] = torch.where(adopt[:, None], white[runs, :, best], 0.0)
        self.optimistic[index] = adopt

    def _relative_cost(self, J: torch.Tensor, optimal: torch.Tensor) -> torch.Tensor:
        """``min(J / J*, cap)`` `(N, k)`; NaN where the draw has no J* (left out)."""
        return torch.where(torch.isfinite(optimal), (J / optimal).clamp(max=self.cap), math.nan)

    # ------------------------------------------------------------------ checkpoints
    def _extra_state(self):
        return {**super()._extra_state(), "direction": self.direction.clone(),
                "excess": self.excess.clone(), "optimistic": self.optimistic.clone()}

    def _load_extra_state(self, state):
        super()._load_extra_state(state)
        self.direction = state["direction"].clone()
        self.excess = state["excess"].clone()
        self.optimistic = state["optimistic"].clone()
