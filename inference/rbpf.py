"""Rao-Blackwellised particle filter for a linear plant seen through its outputs.

Plant ``x_{t+1} = F x_t + G u_t + w``, ``w ~ N(0, W)``; output ``y_t = C x_t + v``,
``v ~ N(0, V)``; C, W, V known, ``theta = vec([F G])`` (row-major, ``d = n (n + m)``)
unknown. Given theta the state integrates out by the Kalman filter, so the posterior is held
as weighted parameter particles, each with its own Kalman filter over the state (Schon,
Gustafsson & Nordlund 2005; Sarkka, "Bayesian Filtering and Smoothing", ch. 12), batched over
runs and particles: theta `(B, P, d)`, the filtered state mean `(B, P, n)` and covariance
`(B, P, n, n)`, log-weights `(B, P)`. Each update weights every particle by its Kalman
predictive density ``N(y_t; C xhat_{t|t-1}, C P C^T + V)``.

The parameter is static, so a cloud without moves degenerates: where the ESS falls below
``ess_threshold * P`` the run is resampled (systematic) and every particle is moved by
Metropolis-Hastings on the exact posterior ``p(theta) p(y_{1:t} | theta, u)``, whose
likelihood is the Kalman filter's marginal likelihood of the whole history, recomputed for
each proposal (resample-move: Gilks & Berzuini 2001; IBIS: Chopin 2002). Each sweep is an
independence proposal from the weighted cloud's Gaussian fit (taken before resampling), then
a random walk at ``2.38 / sqrt(d)`` of its spread; both are exact MH steps, so the moves leave
the posterior invariant whatever their acceptance. A move costs one batched Kalman pass over
the history (O(t) per particle); resampling events become rarer as the posterior settles.

Hand-written: no maintained library batches a Rao-Blackwellised filter over runs (the peers
named in docs/lqg.md have one run, or none).
"""

from __future__ import annotations

import math

import torch

from bcr_torch.support.checks import int_at_least, number_in

from .errors import InferenceInputError
from .particle import systematic_resample

__all__ = ["RaoBlackwellizedParticleFilter"]


def _log_normal(residual: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """log N(residual; 0, cov) `(*b,)` for residual `(*b, p)`, cov `(*b, p, p)`."""
    tril, info = torch.linalg.cholesky_ex(cov)
    white = torch.linalg.solve_triangular(tril, residual.unsqueeze(-1), upper=False)
    logdet = 2 * tril.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    value = -0.5 * (white.squeeze(-1).square().sum(-1) + logdet
                    + residual.shape[-1] * math.log(2 * math.pi))
    return torch.where(info == 0, value, -math.inf)


class RaoBlackwellizedParticleFilter:
    """Parameter particles with a Kalman filter over the state in each.

    Args:
        n, m: state and input sizes; C `(p, n)`, W `(n, n)`, V `(p, p)`: the known output
            matrix and noise covariances.
        prior_mean `(d,)`, prior_cov `(d, d)`: the Gaussian prior over theta = vec([F G]).
        runs: independent runs (each its own data and cloud).
        state_mean `(n,)`, state_cov `(n, n)`: the prior over the first state (default 0, I).
        num_particles, ess_threshold: the cloud and when it resamples; mh_sweeps: MH sweeps
            per resampling (each an independence and a random-walk step); seed: the filter's
            own stream.
    """

    def __init__(self, n: int, m: int, C, W, V, prior_mean, prior_cov, runs: int = 1,
                 state_mean=None, state_cov=None, num_particles: int = 1000,
                 ess_threshold: float = 0.5, mh_sweeps: int = 3, seed: int = 0):
        self.n, self.m = int_at_least(n, "n", 1), int_at_least(m, "m", 1)
        self.d = n * (n + m)
        dtype = torch.float64
        self.C, self.W, self.V = (torch.as_tensor(a, dtype=dtype) for a in (C, W, V))
        if self.C.dim() != 2 or self.C.shape[1] != n:
            raise InferenceInputError(f"C: expected shape (p, {n}), got {tuple(self.C.shape)}")
        p = self.C.shape[0]
        if tuple(self.W.shape) != (n, n) or tuple(self.V.shape) != (p, p):
            raise InferenceInputError(f"W, V: expected shapes ({n}, {n}) and ({p}, {p}), got "
                                      f"{tuple(self.W.shape)} and {tuple(self.V.shape)}")
        if torch.linalg.cholesky_ex(self.V)[1] != 0:
            raise InferenceInputError("V: expected a positive-definite matrix")
        mean = torch.as_tensor(prior_mean, dtype=dtype).reshape(-1)
        cov = torch.as_tensor(prior_cov, dtype=dtype)
        if mean.shape != (self.d,) or tuple(cov.shape) != (self.d, self.d):
            raise InferenceInputError(f"prior_mean, prior_cov: expected ({self.d},) and "
                                      f"({self.d}, {self.d}) for n = {n}, m = {m}")
        self.prior_mean, self.prior_tril = mean, torch.linalg.cholesky(cov)
        self.runs = int_at_least(runs, "runs", 1)
        self.num_particles = int_at_least(num_particles, "num_particles", 2)
        self.ess_threshold = number_in(ess_threshold, "ess_threshold", 0.0, 1.0)
        self.mh_sweeps = int_at_least(mh_sweeps, "mh_sweeps", 0)
        self.generator = torch.Generator().manual_seed(seed)
        B, P = self.runs, self.num_particles
        self.state_mean0 = (torch.zeros(n, dtype=dtype) if state_mean is None
                            else torch.as_tensor(state_mean, dtype=dtype))
        self.state_cov0 = (torch.eye(n, dtype=dtype) if state_cov is None
                           else torch.as_tensor(state_cov, dtype=dtype))
        noise = torch.randn(B, P, self.d, generator=self.generator, dtype=dtype)
        self.theta = mean + noise @ self.prior_tril.mT
        self.log_weights = torch.full((B, P), -math.log(P), dtype=dtype)
        self.log_lik = torch.zeros(B, P, dtype=dtype)  # log p(y_{1:t} | theta), per particle
        self.state = None  # (mean (B, P, n), cov (B, P, n, n)): filtered, after the first y
        self.history: list[tuple[torch.Tensor | None, torch.Tensor]] = []  # (u before y, y)
        self.resample_count = torch.zeros(B, dtype=torch.int64)
        self.accept_rate = math.nan  # of the last move's proposals

    # ------------------------------------------------------------------ the Kalman parts
    def matrices(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """F `(*b, n, n)`, G `(*b, n, m)` of theta `(*b, d)`."""
        fg = theta.reshape(*theta.shape[:-1], self.n, self.n + self.m)
        return fg[..., :self.n], fg[..., self.n:]

    def _kalman_step(self, theta, state, u, y):
        """One predict (with u, unless the first step) and correct (with y) per particle:
        ``(mean, cov, log predictive density of y)``."""
        n = self.n
        if state is None:
            mean = self.state_mean0.expand(*theta.shape[:-1], n)
            cov = self.state_cov0.expand(*theta.shape[:-1], n, n)
        else:
            F, G = self.matrices(theta)
            mean = (F @ state[0].unsqueeze(-1) + G @ u[:, None, :, None]).squeeze(-1)
            cov = F @ state[1] @ F.mT + self.W
        predicted_y = mean @ self.C.mT
        S = self.C @ cov @ self.C.T + self.V
        residual = y[:, None, :] - predicted_y
        log_density = _log_normal(residual, S)
        gain = torch.linalg.solve(S, self.C @ cov).mT  # P C^T S^-1 (S symmetric)
        mean = mean + (gain @ residual.unsqueeze(-1)).squeeze(-1)
        cov = cov - gain @ self.C @ cov
        return mean, 0.5 * (cov + cov.mT), log_density

    def history_log_likelihood(self, theta: torch.Tensor):
        """``(log p(y_{1:t} | theta), the filtered state)`` for theta `(B, P, d)`: the Kalman
        filter over the whole history."""
        state, total = None, torch.zeros(theta.shape[:-1], dtype=theta.dtype)
        for u, y in self.history:
            mean, cov, log_density = self._kalman_step(theta, state, u, y)
            state, total = (mean, cov), total + log_density
        return total, state

    def _log_prior(self, theta):
        white = torch.linalg.solve_triangular(self.prior_tril, (theta - self.prior_mean)
                                              .unsqueeze(-1), upper=False)
        return -0.5 * white.squeeze(-1).square().sum(-1)

    # ------------------------------------------------------------------ the filter
    def update(self, y: torch.Tensor, u: torch.Tensor | None = None) -> None:
        """Take the output y_t `(B, p)`, with u `(B, m)` the input applied since the last
        output (None for the first output)."""
        y = torch.as_tensor(y, dtype=torch.float64)
        if y.shape != (self.runs, self.C.shape[0]):
            raise InferenceInputError(f"y: expected shape ({self.runs}, {self.C.shape[0]}), got "
                                      f"{tuple(y.shape)}")
        if (u is None) != (self.state is None):
            raise InferenceInputError("u: the first output comes without an input, every later "
                                      "one with the input applied since the previous output")
        if u is not None:
            u = torch.as_tensor(u, dtype=torch.float64)
            if u.shape != (self.runs, self.m):
                raise InferenceInputError(f"u: expected shape ({self.runs}, {self.m}), got "
                                          f"{tuple(u.shape)}")
        mean, cov, log_density = self._kalman_step(self.theta, self.state, u, y)
        self.history.append((u, y))
        self.state = (mean, cov)
        self.log_lik = self.log_lik + log_density
        self.log_weights = torch.log_softmax(self.log_weights + log_density, dim=-1)
        ess = 1.0 / torch.exp(torch.logsumexp(2 * self.log_weights, dim=-1))
        resample = ess < self.ess_threshold * self.num_particles
        if bool(resample.any()):
            self._resample_move(resample)

    def _resample_move(self, runs: torch.Tensor) -> None:
        """Systematic resampling of the runs ``runs`` `(B,)`, then the MH sweeps (for those
        runs; the others keep their cloud)."""
        B, P, d = self.theta.shape
        weights = self.log_weights.exp()
        fit_mean = (weights.unsqueeze(-1) * self.theta).sum(-2)
        centred = self.theta - fit_mean.unsqueeze(-2)
        fit_cov = (weights[..., None, None] * centred.unsqueeze(-1) * centred.unsqueeze(-2)
                   ).sum(-3) + 1e-12 * torch.eye(d, dtype=self.theta.dtype)
        uniform = torch.rand(B, 1, generator=self.generator, dtype=torch.float64)
        ancestors = systematic_resample(weights, uniform)
        ancestors = torch.where(runs[:, None], ancestors, torch.arange(P))
        pick = ancestors.unsqueeze(-1)
        self.theta = self.theta.gather(1, pick.expand(B, P, d))
        self.log_lik = self.log_lik.gather(1, ancestors)
        mean, cov = self.state
        self.state = (mean.gather(1, pick.expand_as(mean)),
                      cov.gather(1, pick.unsqueeze(-1).expand_as(cov)))
        self.log_weights = torch.where(runs[:, None], -math.log(P), self.log_weights)
        self.resample_count = self.resample_count + runs.to(torch.int64)
        fit_tril = torch.linalg.cholesky(fit_cov)
        accepted, proposed = 0, 0
        for _ in range(self.mh_sweeps):
            for independent in (True, False):
                made = self._mh_step(runs, fit_mean, fit_tril, independent)
                accepted, proposed = accepted + made, proposed + int(runs.sum()) * P
        self.accept_rate = accepted / proposed if proposed else math.nan

    def _mh_step(self, runs, fit_mean, fit_tril, independent: bool) -> int:
        """One MH step per particle of the runs ``runs``; returns the accepted count."""
        B, P, d = self.theta.shape
        z = torch.randn(B, P, d, generator=self.generator, dtype=self.theta.dtype)
        if independent:  # from the Gaussian fit: its density enters the ratio
            proposal = fit_mean.unsqueeze(-2) + z @ fit_tril.mT

            def log_q(theta):
                white = torch.linalg.solve_triangular(
                    fit_tril.unsqueeze(-3), (theta - fit_mean.unsqueeze(-2)).unsqueeze(-1),
                    upper=False)
                return -0.5 * white.squeeze(-1).square().sum(-1)

            correction = log_q(self.theta) - log_q(proposal)
        else:  # a symmetric random walk at 2.38 / sqrt(d) of the fit's spread
            proposal = self.theta + (2.38 / math.sqrt(d)) * (z @ fit_tril.mT)
            correction = 0.0
        log_lik, state = self.history_log_likelihood(proposal)
        log_ratio = (log_lik + self._log_prior(proposal) - self.log_lik
                     - self._log_prior(self.theta) + correction)
        u = torch.rand(B, P, generator=self.generator, dtype=self.theta.dtype)
        accept = runs[:, None] & (u.log() < log_ratio) & torch.isfinite(log_lik)
        self.theta = torch.where(accept[..., None], proposal, self.theta)
        self.log_lik = torch.where(accept, log_lik, self.log_lik)
        mean, cov = self.state
        self.state = (torch.where(accept[..., None], state[0], mean),
                      torch.where(accept[..., None, None], state[1], cov))
        return int(accept.sum())

    # ------------------------------------------------------------------ the posterior
    @property
    def weights(self) -> torch.Tensor:
        """`(B, P)` normalised."""
        return self.log_weights.exp()

    @property
    def mean(self) -> torch.Tensor:
        """Posterior mean of theta `(B, d)`."""
        return (self.weights.unsqueeze(-1) * self.theta).sum(-2)

    @property
    def covariance(self) -> torch.Tensor:
        """Posterior covariance of theta `(B, d, d)`."""
        centred = self.theta - self.mean.unsqueeze(-2)
        return (self.weights[..., None, None] * centred.unsqueeze(-1) * centred.unsqueeze(-2)
                ).sum(-3)

    @property
    def effective_sample_size(self) -> torch.Tensor:
        return 1.0 / (self.weights**2).sum(-1)

    def state_estimate(self) -> torch.Tensor:
        """The posterior mean of the current state `(B, n)` (over particles and their
        filters)."""
        return (self.weights.unsqueeze(-1) * self.state[0]).sum(-2)

    def sample(self, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """One particle per run drawn by weight: ``(theta (B, d), its filtered state
        (B, n))``."""
        index = torch.multinomial(self.weights, 1, generator=generator).squeeze(-1)
        rows = torch.arange(self.runs)
        return self.theta[rows, index], self.state[0][rows, index]
