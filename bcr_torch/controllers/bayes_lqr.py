"""``bayes-lqr``: the gain that minimises the posterior expected cost, not the cost of one model.

Certainty equivalence prices a gain on the posterior mean, the Bayesian control rule on one
posterior draw; this controller prices it on N draws at once and takes the gain with the
lowest mean cost (:func:`~bcr_torch.control.posterior_gain.bayes_optimal_gain`: Gauss-Newton steps
through the differentiable Lyapunov solve, capped per draw). On average over truths drawn
from the posterior it is never worse than CE's gain, which is one of its start points.
"""

from __future__ import annotations

import math

import torch

from bcr_torch.control.posterior_gain import GainResult, bayes_optimal_gain
from bcr_torch.controllers.indirect import IndirectController, LazySchedule
from bcr_torch.controllers.posterior import PosteriorSpec
from bcr_torch.errors import InputError
from bcr_torch.inference import GaussianFilter
from bcr_torch.systems.observation_models import unpack_dynamics


class BayesLQR(IndirectController):
    """K minimising ``E_posterior[min(J_theta(K), cap J*_theta)]`` on ``num_samples`` draws.

    On each renewal (every step, or on the :class:`LazySchedule` with ``lazy``), per due run:
    draw N models (for a Gaussian posterior in antithetic pairs ``mean +- d``, which removes
    the draws' first-order error from the objective), solve each draw's DARE (its J* and its
    own LQR gain), and start the optimiser from the best of the previous gain, the gain of the
    posterior mean and the draws' gains; the result never has a higher capped expected cost
    than its start. A run whose objective is not finite (no draw has a stabilizing solution)
    keeps its gain and counts a failed solve.

    Args:
        posterior: backend, prior and drift of w = vec([F G]).
        num_samples: N, draws per renewal (an odd N for a Gaussian posterior takes one
            unpaired draw).
        cap: a draw costs at most ``cap`` times its own optimal cost in the objective (the
            barrier against unstable draws; > 1).
        max_iter: Gauss-Newton steps at most per renewal.
        lazy: renew on the lazy schedule (``max_period``) instead of every step.
    """

    key = "bayes-lqr"

    def __init__(self, posterior: PosteriorSpec, num_samples: int = 64, cap: float = 10.0,
                 max_iter: int = 20, lazy: bool = True, max_period: int = 100,
                 noise_floor: float = 1e-6):
        super().__init__(posterior, noise_floor)
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 2:
            raise InputError(f"num_samples must be an int >= 2, got {num_samples!r}")
        if not (isinstance(cap, (int, float)) and 1 < cap < math.inf):
            raise InputError(f"cap must be a finite number > 1, got {cap!r}")
        if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 0:
            raise InputError(f"max_iter must be an int >= 0, got {max_iter!r}")
        if not isinstance(lazy, bool):
            raise InputError(f"lazy must be True or False, got {lazy!r}")
        self.num_samples, self.cap, self.max_iter = num_samples, float(cap), max_iter
        self.schedule = LazySchedule(max_period) if lazy else None
        self.last_result: GainResult | None = None  # of the latest renewal (its runs only)

    def _update_gain(self):
        if self.schedule is not None:
            self._renew_lazily(self.schedule, self._new_gains)
            return
        gain, ok = self._new_gains(None)
        self.gain = torch.where(ok[:, None, None], gain, self.gain)
        self.failed_solves += (~ok).long()
        self.new_models += ok.long()

    def _draws(self, index):
        """`(N, k, d)` posterior draws for the runs ``index`` (all when None)."""
        N = self.num_samples
        if isinstance(self.filter, GaussianFilter):
            half = self.filter.sample(self.generator, ((N + 1) // 2,))
            mean = self.filter.mean
            w = torch.cat([half, (2 * mean - half)[: N // 2]])
        else:
            w = self.filter.sample(self.generator, (N,))
        return w if index is None else w[:, index]

    def _new_gains(self, index):
        n, m = self.task.state_dim, self.task.control_dim
        w = self._draws(index)
        F, G = unpack_dynamics(w, n, m)
        draws = self._gains(w, index)  # each draw's own DARE: J* and a candidate gain
        noise = self.task.plant.noise_cov
        if index is not None and noise.dim() == 3:
            noise = noise[index]
        noise = noise if noise.dim() == 3 else noise[None]
        optimal = torch.where(draws.ok, (draws.X * noise).sum((-2, -1)), math.nan)  # (N, k)
        mean = self.filter.mean if index is None else self.filter.mean[index]
        ce = self._gains(mean, index)
        previous = self.gain if index is None else self.gain[index]
        nan = torch.full_like(previous, math.nan)
        starts = torch.cat([previous[None], torch.where(ce.ok[:, None, None], ce.K, nan)[None],
                            torch.where(draws.ok[..., None, None], draws.K, nan)])
        Q, R = self._cost_matrices(index)
        Q = Q if Q.dim() == 3 else Q[None]
        R = R if R.dim() == 3 else R[None]
        result = bayes_optimal_gain(F, G, Q, R, noise, starts, optimal, self.cap,
                                    self.max_iter)
        self.last_result = result
        return result.K, torch.isfinite(result.objective)
