"""Streamed stochastic variational inference through Pyro: ``pyro.infer.SVI`` per update.

At step t the prior is the previous posterior widened by the drift, ``N(m, S + Omega)``; the
guide is one full-rank Gaussian per run (``pyro.param`` sites inside ``pyro.plate("runs",
B)``; not an AutoGuide, which would flatten the plate and couple the runs); a Pyro ELBO
(``TraceMeanField_ELBO``, with the analytic KL between the Gaussian guide and the Gaussian
prior, or ``Trace_ELBO``) is maximised by ``num_steps`` steps of a ``pyro.optim`` optimiser
(Adam) over ``elbo_draws`` vectorised draws (Pyro's ``num_particles``).

Conditioning: an informative observation shrinks some posterior directions by orders of
magnitude in one step (the point mass's position rows), which a first-order optimiser cannot
follow from the prior in a few steps. The guide is therefore parameterised around an
initialisation ``(m0, L0)``: ``loc = m0 + L0 delta``, ``scale_tril = L0 T`` with the
``pyro.param`` sites ``delta`` `(B, d)` (0 at the start) and ``T`` `(B, d, d)` (lower
Cholesky, I at the start), so that an optimiser step of size ``lr`` moves the guide by
``lr`` posterior standard deviations whatever the scale. ``init="gauss-newton"`` (default)
takes ``(m0, L0)`` from ``init_steps`` natural-gradient steps (:mod:`inference.ngvi`, exact
on a linear model); ``init="prior"`` starts at the prior.

Pyro's parameter store is global: every update runs inside ``param_store.scope()``, so the
user's own parameters are untouched and no state leaks between filters.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from torch.distributions import constraints

from bcr_torch.support.checks import int_at_least, number_in, one_of

from ._linalg import robust_cholesky
from .ngvi import NaturalGradientFilter, NGVIOptions

__all__ = ["SVIFilter", "SVIOptions"]

# The ELBOs by name, as pyro.infer's class names: Pyro is imported on first use.
ELBOS = {"meanfield": "TraceMeanField_ELBO", "trace": "Trace_ELBO"}
INITS = ("gauss-newton", "prior")


@dataclass(frozen=True)
class SVIOptions(NGVIOptions):
    """The Pyro-SVI filter's options (``posterior.options.svi``).

    Attributes:
        num_steps: SVI (optimiser) steps per observation (default 5).
        elbo_draws: ELBO Monte Carlo draws per step, vectorised (default 8; Pyro's
            ``num_particles``, named apart from the particle filter's particles).
        lr: the Adam step size, in posterior standard deviations (default 0.01).
        elbo: ``"meanfield"`` (``TraceMeanField_ELBO``, analytic KL; default) or ``"trace"``.
        init: ``"gauss-newton"`` (default) or ``"prior"``, see the module docstring.
        init_steps: natural-gradient steps of the Gauss-Newton initialisation (default 3;
            one on a quadratic log-likelihood, where one is exact: see ``NGVIOptions``).
        num_samples, step_size, expectation: those steps' options, as
            :class:`~inference.ngvi.NGVIOptions` (num_samples even, default 8, antithetic).
        seed / generator: the filter's own random stream; saved in ``state_dict``
            (``seed=None``, the default, as for :class:`~inference.ngvi.NGVIOptions`: seed 0
            made directly, drawn from the controller's stream in an experiment unless
            ``posterior.options.svi.seed`` is set). Pyro's draws inside SVI use torch's global
            generator, which is saved and restored around each update and seeded from the
            filter's stream, so runs are repeatable and the caller's global random state is
            not consumed.
    """

    num_steps: int = 5
    elbo_draws: int = 8
    lr: float = 0.01
    elbo: str = "meanfield"
    init: str = "gauss-newton"
    init_steps: int = 3

    def check(self) -> None:
        super().check()
        int_at_least(self.elbo_draws, "elbo_draws", 1)
        self._set("lr", number_in(self.lr, "lr", 0.0, math.inf, high_open=True))
        one_of(self.elbo, "elbo", ELBOS)
        one_of(self.init, "init", INITS)
        int_at_least(self.init_steps, "init_steps", 1)


class SVIFilter(NaturalGradientFilter):
    """Gaussian variational filter by Pyro SVI; the model must be a Gaussian-noise
    ``ObservationModel`` with ``predict`` (its ``observe`` statement is the likelihood).
    Options: :class:`SVIOptions`.
    """

    name = "svi"
    Options = SVIOptions

    def __init__(self, model, prior_mean, prior_cov, drift=None, batch_shape=None, options=None,
                 *, kernel=None, **values):
        opts = self._take_options(options, values, kernel)
        self.elbo_draws, self.lr = opts.elbo_draws, opts.lr
        self.elbo_name, self.init, self.init_steps = opts.elbo, opts.init, opts.init_steps
        super().__init__(model, prior_mean, prior_cov, drift, batch_shape, opts, kernel=kernel)

    # ------------------------------------------------------------------ Pyro model and guide
    def svi_model(self, observation, context, prior_loc, prior_scale_tril, init_loc=None,
                  init_tril=None):
        """One step as a Pyro model over a flat batch of B runs: ``theta ~ N(prior)`` (site
        "theta"), then the observation model's ``observe`` (site "obs"), in ``plate("runs")``.

        Args:
            observation: `(B, k)`; context: `(B, c)`; prior_loc: `(B, d)`;
            prior_scale_tril: `(B, d, d)`; init_loc, init_tril: the guide's (unused here; SVI
            hands model and guide the same arguments).
        """
        import pyro  # on first use (see inference/models.py)
        import pyro.distributions as dist

        with pyro.plate("runs", prior_loc.shape[0], dim=-1):
            theta = pyro.sample("theta", dist.MultivariateNormal(prior_loc,
                                                                 scale_tril=prior_scale_tril))
            # Vectorised ELBO particles add a leading dim; give the context the same dims so
            # the model sees (N, B, .) everywhere.
            lead = theta.shape[:-1]
            self._flat_model.observe(theta, context.expand(*lead, context.shape[-1]),
                               observation.expand(*lead, observation.shape[-1]))
        return theta

    def history_model(self, target, context, prior_loc, prior_scale_tril, init_loc=None,
                      init_tril=None):
        """The exact full-history posterior as a Pyro model over a flat batch of B runs:
        ``theta ~ N(prior)`` (site "theta", the filter's first prior) and the whole history's
        log-likelihood as ``pyro.factor("history", ...)`` from the summed statistics of
        ``target`` (a flat :class:`~inference.history.HistoryTarget`; ``context`` is unused,
        the place :meth:`svi_model`'s context has, so that both share the guide)."""
        import pyro  # on first use (see inference/models.py)
        import pyro.distributions as dist

        with pyro.plate("runs", prior_loc.shape[0], dim=-1):
            theta = pyro.sample("theta", dist.MultivariateNormal(prior_loc,
                                                                 scale_tril=prior_scale_tril))
            phi = self.model.features(theta)
            a = target.history_a + target.lik_a
            b = target.history_b + target.lik_b
            quad = ((phi.unsqueeze(-2) @ a).squeeze(-2) * phi).sum(-1)
            pyro.factor("history", (b * phi).sum(-1) - 0.5 * quad)
        return theta

    def guide(self, observation, context, prior_loc, prior_scale_tril, init_loc, init_tril):
        """One full-rank Gaussian per run: ``loc = init_loc + init_tril delta``, ``scale_tril =
        init_tril T``, with ``pyro.param`` sites ``delta`` `(B, d)` and ``T`` `(B, d, d)`
        (``constraints.lower_cholesky``). Shared by both models (the history model passes its
        target and None in the first two places)."""
        import pyro  # on first use (see inference/models.py)
        import pyro.distributions as dist

        runs, d = init_loc.shape
        with pyro.plate("runs", runs, dim=-1):
            delta = pyro.param("delta", lambda: torch.zeros_like(init_loc))
            factor = pyro.param(
                "T", lambda: torch.eye(d, dtype=init_loc.dtype).expand(runs, d, d).clone(),
                constraint=constraints.lower_cholesky)
            loc = init_loc + (init_tril @ delta.unsqueeze(-1)).squeeze(-1)
            return pyro.sample("theta", dist.MultivariateNormal(
                loc, scale_tril=init_tril @ factor))

    # ------------------------------------------------------------------ algorithm
    def _step(self, state, observation, context, drift_cov):
        batch, d = self._batch_shape, self.param_dim
        mean = state["mean"]
        if self.history:
            return self._history_step(state, observation, context)
        prior_loc, prior_tril, y, z = self._flat_prior(state, drift_cov, observation, context)
        if self.init == "gauss-newton" and self._feature_steps:
            init_loc, init_cov = self._one_step_fit(prior_loc, prior_tril, y, z)
            init_tril = robust_cholesky(init_cov, kernel=self.kernel)
        elif self.init == "gauss-newton":
            init_loc, init_cov = self._natural_gradient(prior_loc, prior_tril, y, z,
                                                        self.init_steps)
            init_tril = robust_cholesky(init_cov, kernel=self.kernel)
        else:
            init_loc, init_tril = prior_loc, prior_tril
        # A run whose start is not finite (its data sent the Gauss-Newton step astray) is
        # optimised from its prior so that it cannot disturb the others, then rejected (NaN):
        # the filter keeps its old state and flags it in ``ok``.
        bad = ~(torch.isfinite(init_loc).all(-1) & torch.isfinite(init_tril).all(-1).all(-1))
        init_loc = torch.where(bad[:, None], prior_loc, init_loc)
        init_tril = torch.where(bad[:, None, None], prior_tril, init_tril)
        loc, tril = self._svi(y, z, prior_loc, prior_tril, init_loc.detach(), init_tril.detach())
        loc = torch.where(bad[:, None], torch.nan, loc)
        new_mean = loc.reshape(*batch, d)
        new_cov = (tril @ tril.transpose(-1, -2)).reshape(*batch, d, d)
        return {"mean": new_mean, "cov": 0.5 * (new_cov + new_cov.transpose(-1, -2))}, \
            new_mean - mean

    def _history_step(self, state, observation, context):
        """SVI on the exact full-history posterior, the guide started at its Gauss-Newton fit
        (:meth:`~inference.ngvi.NaturalGradientFilter._history_fit`) and whitened by it."""
        batch, d = self._batch_shape, self.param_dim
        target, init_loc, precision = self._history_fit(state, observation, context)
        runs = init_loc.shape[0]
        flat = target.rows(torch.arange(runs, device=self.device), len(batch))
        prior_cov = torch.cholesky_inverse(robust_cholesky(flat.prior_precision))
        prior_loc = (prior_cov @ flat.prior_linear.unsqueeze(-1)).squeeze(-1)
        init_tril = robust_cholesky(torch.cholesky_inverse(robust_cholesky(precision)))
        bad = ~(torch.isfinite(init_loc).all(-1) & torch.isfinite(init_tril).all(-1).all(-1))
        init_loc = torch.where(bad[:, None], prior_loc, init_loc)
        init_tril = torch.where(bad[:, None, None], robust_cholesky(prior_cov), init_tril)
        loc, tril = self._svi(flat, None, prior_loc, robust_cholesky(prior_cov), init_loc,
                              init_tril, model=self.history_model)
        loc = torch.where(bad[:, None], torch.nan, loc)
        new_mean = loc.reshape(*batch, d)
        new_cov = (tril @ tril.transpose(-1, -2)).reshape(*batch, d, d)
        return {"mean": new_mean, "cov": 0.5 * (new_cov + new_cov.transpose(-1, -2)),
                **target.updated()}, new_mean - state["mean"]

    def _svi(self, y, z, prior_loc, prior_tril, init_loc, init_tril, model=None):
        """Pyro SVI from the initialisation: ``(loc (B, d), scale_tril (B, d, d))``; ``model``
        defaults to :meth:`svi_model`."""
        import pyro.infer  # Pyro on first use (see inference/models.py)
        import pyro.optim

        loss = getattr(pyro.infer, ELBOS[self.elbo_name])(num_particles=self.elbo_draws,
                                     vectorize_particles=self.elbo_draws > 1,
                                     max_plate_nesting=1)
        optimiser = pyro.optim.Adam({"lr": self.lr})
        svi = pyro.infer.SVI(model or self.svi_model, self.guide, optimiser, loss)
        seed = int(torch.randint(0, 2**62, (1,), generator=self.generator))
        store = pyro.get_param_store()
        with torch.random.fork_rng(devices=[]), store.scope(), torch.enable_grad(), \
                pyro.validation_enabled(False):
            torch.manual_seed(seed)
            with warnings.catch_warnings():
                # A run whose ELBO is NaN is rejected and flagged by Filter.update (ok[run]);
                # Pyro's batch-wide "Encountered NaN" warning would only blame the whole batch.
                warnings.filterwarnings("ignore", message="Encountered NaN")
                for _ in range(self.num_steps):
                    svi.step(y, z, prior_loc, prior_tril, init_loc, init_tril)
            delta = pyro.param("delta").detach()
            factor = pyro.param("T").detach()
        loc = init_loc + (init_tril @ delta.unsqueeze(-1)).squeeze(-1)
        return loc, init_tril @ factor
