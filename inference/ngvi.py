"""A natural-gradient Gaussian variational filter (``ngvi``), one full-rank Gaussian per run.

At step t the prior is the previous guide widened by the drift, ``N(m, S + Omega)``; the guide
``q = N(loc, scale_tril scale_tril^T)`` (``pyro.param`` sites with
``constraints.lower_cholesky`` inside ``pyro.plate("runs", B)``; not an AutoGuide, which would
flatten the plate and couple the runs) is warm-started at that prior and moved by a few
vectorised natural-gradient steps on the ELBO (the Bayesian learning rule / variational online
Gauss-Newton; Khan & Rue 2021):

    Lambda <- (1 - rho) Lambda + rho (Lambda_prior + E_q[J^T R^-1 J])
    loc    <- loc + rho Lambda^-1 E_q[grad_theta log p(y, theta)]

The expectations are Monte Carlo over antithetic reparameterised draws of the guide; the
gradient of the log joint comes from autograd through a trace of the Pyro model (prior and
observation ``pyro.sample`` sites), the curvature from the Gauss-Newton approximation of the
expected Hessian (exact for linear models, always positive definite). For a linear-Gaussian
model one step with rho = 1 is the exact posterior; a nonlinear model needs a few.
Hand-written: Pyro's optimisers are first-order (Adam etc.); the Pyro-SVI backend
(:class:`~inference.svi.SVIFilter`) starts its ELBO optimisation from one step of this filter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bcr_torch.support.checks import generator_or_none, int_at_least, number_in, one_of

from ._linalg import robust_cholesky, symmetrize
from .base import GaussianFilter
from .errors import InferenceInputError
from .history import HistoryTarget, gauss_newton_map, initial_history, uses_history
from .models import has_quadratic_likelihood
from .options import BackendOptions, own_generator

__all__ = ["NGVIOptions", "NaturalGradientFilter"]


@dataclass(frozen=True)
class NGVIOptions(BackendOptions):
    """The natural-gradient filter's options (``posterior.options.ngvi``).

    Attributes:
        num_steps: natural-gradient steps per observation (default 3); one where the model's
            log-likelihood is quadratic in theta (it declares ``quadratic_log_likelihood``, as
            the linear models do) and ``step_size`` is 1, since that step is already exact.
        num_samples: Monte Carlo draws of the guide per step, even (default 8, antithetic).
        step_size: rho in (0, 1] (default 1).
        expectation: ``"mean"`` (default: gradient and Gauss-Newton curvature at the guide's
            mean, the iterated extended Kalman update, which does not let far-out draws of a
            broad prior drive the first steps of a strongly nonlinear model; docs/inference.md
            compares the two) or ``"samples"`` (the expectations over guide draws: the
            Bayesian learning rule). The two agree on linear models.
        full_history: on a model that declares feature statistics
            (``feature_log_likelihood``) and a static parameter (no drift), fit the Gaussian to
            the exact full-history posterior (:mod:`inference.history`): damped Gauss-Newton
            to its MAP from the last mean, the Gauss-Newton precision there, then with
            ``expectation="samples"`` ``num_steps`` natural-gradient steps on it (default
            True; False: the one-step updates, each from the last Gaussian).
        history_steps: the cap on those Gauss-Newton steps (default 50; a run stops when its
            Newton decrement is below 0.01, a step of 1% of a posterior sd; 5-50 early, 1-3 late).
        seed / generator: the filter's own random stream (``generator`` wins over ``seed``);
            saved in ``state_dict``. ``seed=None`` (the default) is "not set", as for the
            particle filter (:class:`~inference.particle.ParticleOptions`): seed 0 when the
            filter is made directly, a seed drawn from the controller's own stream in an
            experiment unless ``posterior.options.ngvi.seed`` is set.
    """

    num_steps: int = 3
    num_samples: int = 8
    step_size: float = 1.0
    expectation: str = "mean"
    full_history: bool = True
    history_steps: int = 50
    seed: int | None = None
    generator: torch.Generator | None = None

    def check(self) -> None:
        one_of(self.expectation, "expectation", ("samples", "mean"))
        int_at_least(self.num_steps, "num_steps", 1)
        if int_at_least(self.num_samples, "num_samples", 2) % 2:
            raise InferenceInputError(
                f"num_samples: expected an even int >= 2 (antithetic pairs), got "
                f"{self.num_samples!r}")
        self._set("step_size", number_in(self.step_size, "step_size", 0.0, 1.0))
        if not isinstance(self.full_history, bool):
            raise InferenceInputError(
                f"full_history: expected true or false, got {self.full_history!r}")
        int_at_least(self.history_steps, "history_steps", 1)
        generator_or_none(self.generator)
        if self.seed is not None:
            int_at_least(self.seed, "seed", 0)


class NaturalGradientFilter(GaussianFilter):
    """Gaussian variational filter by natural-gradient steps on the ELBO; the model must
    provide ``predict`` (and a Jacobian). Exact in one step on a linear-Gaussian model.
    Options: :class:`NGVIOptions`.
    """

    name = "ngvi"
    Options = NGVIOptions

    def __init__(self, model, prior_mean, prior_cov, drift=None, batch_shape=None, options=None,
                 *, kernel=None, **values):
        opts = self._take_options(options, values, kernel)
        self.expectation, self.num_steps = opts.expectation, opts.num_steps
        self.num_samples, self.step_size = opts.num_samples, opts.step_size
        self.generator = own_generator(opts.generator, opts.seed)
        self.history = opts.full_history and uses_history(model, drift)
        self.history_steps = opts.history_steps
        # A drifting parameter of a model with feature statistics: one-step updates, each
        # by the damped Gauss-Newton fit of the full-history case (``_one_step_fit``).
        self._feature_steps = opts.full_history and not self.history and \
            uses_history(model, None)
        super().__init__(model, prior_mean, prior_cov, drift, batch_shape)
        # These backends flatten the runs to one batch of B: the noise is flattened with them.
        self._flat_model = self.model.flat_over(self._batch_shape)
        # On a log-likelihood quadratic in theta a full step (rho = 1) lands on the exact
        # posterior, the later steps would only repeat it to round-off: one is taken.
        self._one_step_exact = self.step_size == 1.0 and has_quadratic_likelihood(self.model)

    # ------------------------------------------------------------------ Pyro model and guide
    def step_model(self, observation, context, prior_loc, prior_scale_tril, theta_shape=None):
        """Pyro model of one step over a flat batch: theta ~ prior, y ~ p(y | theta).

        Args:
            observation: `(B, k)`; context: `(B, c)`; prior_loc: `(B, d)`;
            prior_scale_tril: `(B, d, d)`; theta_shape: `(B, S)` to draw S values per run.
        """
        import pyro  # on first use (see inference/models.py)
        import pyro.distributions as dist

        runs, draws = (prior_loc.shape[0], 1) if theta_shape is None else theta_shape
        prior = dist.MultivariateNormal(
            prior_loc.unsqueeze(-2), scale_tril=prior_scale_tril.unsqueeze(-3), validate_args=False
        )
        with pyro.plate("runs", runs, dim=-2), pyro.plate("draws", draws, dim=-1):
            theta = pyro.sample("theta", prior)
            self._flat_model.observe(theta, context, observation)
        return theta

    # ------------------------------------------------------------------ algorithm
    def _initial_state(self, mean, cov):
        state = super()._initial_state(mean, cov)
        if self.history:
            state.update(initial_history(self.model, mean, cov))
        return state

    def _history_fit(self, state, observation, context):
        """The full-history Gaussian: ``(target (flat), loc (B, d), precision (B, d, d))``,
        the damped Gauss-Newton MAP of the exact posterior and its curvature there, and with
        ``expectation="samples"`` ``num_steps`` natural-gradient steps on that posterior."""
        batch, d = self._batch_shape, self.param_dim
        target = HistoryTarget.from_state(
            self.model, state, *self.model.feature_log_likelihood(observation, context))
        runs = math.prod(batch)
        flat = target.rows(torch.arange(runs, device=self.device), len(batch))
        loc, precision = self._fit(flat, state["mean"].reshape(runs, d))
        return target, loc, precision

    def _one_step_fit(self, prior_loc, prior_tril, observation, context):
        """With a drift, on a model with feature statistics: the same damped Gauss-Newton fit
        on the one-step posterior ``N(prior_loc (B, d), prior_tril prior_tril^T) p(y_t |
        theta)`` (an empty history), whose ascent is guaranteed where the plain steps of
        :meth:`_natural_gradient` can overshoot far from the prior. ``(loc, covariance)``."""
        precision = torch.cholesky_inverse(prior_tril)
        lik_a, lik_b = self._flat_model.feature_log_likelihood(observation, context)
        target = HistoryTarget(self._flat_model, precision,
                               (precision @ prior_loc.unsqueeze(-1)).squeeze(-1),
                               torch.zeros_like(lik_a), torch.zeros_like(lik_b), lik_a, lik_b)
        loc, precision = self._fit(target, prior_loc)
        return loc, symmetrize(torch.cholesky_inverse(robust_cholesky(precision)))

    def _fit(self, target, start):
        """The damped Gauss-Newton MAP of ``target`` (flat) and its curvature, then with
        ``expectation="samples"`` ``num_steps`` natural-gradient steps: ``(loc, precision)``."""
        loc, precision = gauss_newton_map(target, start, self.history_steps)
        if self.expectation == "samples":
            loc, precision = self._history_natural_gradient(target, loc, precision)
        return loc, precision

    def _history_natural_gradient(self, target, loc, precision):
        """``num_steps`` Bayesian-learning-rule steps on the full-history posterior (the
        expectations over antithetic draws of the current Gaussian)."""
        half, rho = self.num_samples // 2, self.step_size
        for _ in range(self.num_steps):
            tril = robust_cholesky(torch.cholesky_inverse(robust_cholesky(precision)))
            eps = torch.randn(loc.shape[0], half, loc.shape[-1], generator=self.generator,
                              dtype=self.dtype).to(self.device)
            theta = loc.unsqueeze(-2) + torch.cat([eps, -eps], -2) @ tril.transpose(-1, -2)
            grad, curvature = target.gradient_and_curvature(theta)  # (B, S, d), (B, S, d, d)
            grad, curvature = grad.mean(-2), curvature.mean(-3)
            precision = symmetrize((1.0 - rho) * precision + rho * curvature)
            loc = loc + rho * torch.cholesky_solve(grad.unsqueeze(-1),
                                                   robust_cholesky(precision)).squeeze(-1)
        return loc, precision

    def _extra_state(self):
        return {"generator_state": self.generator.get_state()}

    def _load_extra_state(self, extra):
        self.generator.set_state(extra["generator_state"])

    def _log_joint_grad(self, theta, observation, context, prior_loc, prior_tril):
        """grad_theta log p(y, theta) `(B, S, d)` through a trace of :meth:`step_model`."""
        from pyro import poutine  # Pyro on first use (see inference/models.py)

        with torch.enable_grad():
            theta = theta.detach().requires_grad_(True)
            conditioned = poutine.condition(self.step_model, data={"theta": theta})
            trace = poutine.trace(conditioned).get_trace(
                observation, context, prior_loc, prior_tril, theta.shape[:2]
            )
            (grad,) = torch.autograd.grad(trace.log_prob_sum(), theta)
        return grad

    def _step(self, state, observation, context, drift_cov):
        batch, d = self._batch_shape, self.param_dim
        mean = state["mean"]
        if self.history:
            target, loc, precision = self._history_fit(state, observation, context)
            covariance = symmetrize(torch.cholesky_inverse(robust_cholesky(precision)))
            return {"mean": loc.reshape(*batch, d), "cov": covariance.reshape(*batch, d, d),
                    **target.updated()}, loc.reshape(*batch, d) - mean
        prior_loc, prior_tril, y, z = self._flat_prior(state, drift_cov, observation, context)
        if self._feature_steps:
            loc, covariance = self._one_step_fit(prior_loc, prior_tril, y, z)
        else:
            loc, covariance = self._natural_gradient(prior_loc, prior_tril, y, z, self.num_steps)
        new_mean = loc.reshape(*batch, d)
        new_cov = covariance.reshape(*batch, d, d)
        return {"mean": new_mean, "cov": new_cov}, new_mean - mean

    def _flat_prior(self, state, drift_cov, observation, context):
        """The step's prior (the posterior widened by the drift) and data over one flat batch:
        loc `(B, d)`, scale_tril `(B, d, d)`, observation `(B, k)`, context `(B, c)`."""
        d = self.param_dim
        mean, cov = state["mean"], state["cov"]
        if drift_cov is not None:
            cov = cov + drift_cov
        prior_loc = mean.reshape(-1, d)
        runs = prior_loc.shape[0]
        prior_tril = robust_cholesky(cov.reshape(-1, d, d), kernel=self.kernel)
        return prior_loc, prior_tril, observation.reshape(runs, -1), context.reshape(runs, -1)

    def _natural_gradient(self, prior_loc, prior_tril, y, z, steps):
        """``steps`` natural-gradient (Gauss-Newton) steps from the prior (one where it is exact,
        see ``_one_step_exact``): ``(loc (B, d), covariance (B, d, d))``."""
        d = self.param_dim
        if self._one_step_exact:
            steps = 1
        prior_precision = torch.cholesky_inverse(prior_tril)
        r_inv = torch.cholesky_inverse(self._flat_model.noise_scale_tril(self.dtype, self.device))
        if r_inv.dim() > 2:  # (B, k, k), one per flat run (flat_over): broadcast over draws
            r_inv = r_inv.unsqueeze(-3)
        loc, precision, scale_tril = prior_loc, prior_precision, prior_tril
        covariance = prior_tril @ prior_tril.transpose(-1, -2)
        half = self.num_samples // 2
        rho = self.step_size
        for _ in range(steps):
            if self.expectation == "mean":  # gradient and curvature at the mean: Gauss-Newton
                # (no draws: the filter's random stream is left for what needs it)
                eps = torch.zeros(prior_loc.shape[0], 1, d, dtype=self.dtype,
                                  device=self.device)
            else:
                eps = torch.randn(
                    prior_loc.shape[0], half, d, generator=self.generator, dtype=self.dtype
                ).to(self.device)
                eps = torch.cat([eps, -eps], dim=-2)  # antithetic: the sample mean of eps is 0
            theta = loc.unsqueeze(-2) + eps @ scale_tril.transpose(-1, -2)  # (B, S, d)
            grad = self._log_joint_grad(theta, y, z, prior_loc, prior_tril).mean(-2)
            jac = self._flat_model.jacobian(theta, z)  # (B, S, k, d)
            ggn = (jac.transpose(-1, -2) @ r_inv @ jac).mean(-3)  # (B, d, d)
            precision = symmetrize((1.0 - rho) * precision + rho * (prior_precision + ggn))
            precision_tril = robust_cholesky(precision, kernel=self.kernel)
            loc = loc + rho * torch.cholesky_solve(grad.unsqueeze(-1), precision_tril).squeeze(-1)
            covariance = symmetrize(torch.cholesky_inverse(precision_tril))
            scale_tril = robust_cholesky(covariance, kernel=self.kernel)
        return loc, covariance
