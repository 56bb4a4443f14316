"""Observation models: what a filter needs to know about ``y ~ N(h(theta, context), R)``.

Shapes (see ``docs/inference.md``): ``theta`` is `(*batch, d)` or `(*batch, P, d)` with ``P``
particles or sigma points; ``context`` is `(*batch, c)` with the same ``*batch`` (the model
inserts the ``P`` dimension itself); predictions are `(*batch, [P,] k)`. Every model is also a
Pyro model (``observe`` and ``pyro_model``), which is how the particle filter and SVI evaluate
the likelihood and how a user brings a likelihood of their own (override ``observe``).
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import torch

from bcr_torch.support.checks import int_at_least

from ._linalg import is_positive_definite
from .errors import InferenceInputError

# Pyro is imported where it is used, on first use: the closed-form paths (the Kalman filter,
# the UKF) and `bcr list` never need it, and it costs ~0.15 s to import.

__all__ = ["ObservationModel", "LinearObservation", "KroneckerObservation", "FunctionObservation"]


def _check_positive_int(value: int, name: str) -> int:
    return int_at_least(value, name, 1)


def _has_particle_dim(theta: torch.Tensor, context: torch.Tensor) -> bool:
    """theta `(*batch, P, d)` against context `(*batch, c)`: one more dim means particles."""
    return theta.dim() == context.dim() + 1


class ObservationModel:
    """Base class: Gaussian observation ``y = h(theta, context) + xi``, ``xi ~ N(0, noise_cov)``.

    Args:
        noise_cov: `(k, k)` or `(*batch, k, k)`, symmetric positive definite.
        param_dim: d, the size of theta.
        obs_dim: k, the size of an observation.
        context_dim: c, the size of a context vector, or None to accept any.

    Subclasses implement :meth:`predict`; :meth:`jacobian` has an autograd default.
    """

    def __init__(
        self,
        noise_cov: torch.Tensor,
        param_dim: int,
        obs_dim: int,
        context_dim: int | None = None,
    ):
        self.param_dim = _check_positive_int(param_dim, "param_dim")
        self.obs_dim = _check_positive_int(obs_dim, "obs_dim")
        if context_dim is not None:
            context_dim = _check_positive_int(context_dim, "context_dim")
        self.context_dim = context_dim
        noise_cov = torch.as_tensor(noise_cov)
        if not noise_cov.is_floating_point():
            noise_cov = noise_cov.to(torch.get_default_dtype())
        k = self.obs_dim
        if noise_cov.dim() < 2 or tuple(noise_cov.shape[-2:]) != (k, k):
            raise InferenceInputError(
                f"noise_cov: expected shape (k, k) or (*batch, k, k) with k={k}, "
                f"got {tuple(noise_cov.shape)}"
            )
        if not is_positive_definite(noise_cov):
            raise InferenceInputError(
                "noise_cov: expected a symmetric positive-definite matrix, got one that is not "
                "(regularise singular noise, e.g. add a small diagonal)"
            )
        self.noise_cov = noise_cov
        self._noise_tril = torch.linalg.cholesky(noise_cov)

    # ------------------------------------------------------------------ deterministic part
    def predict(self, theta: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """Mean observation h(theta, context).

        Args:
            theta: `(*batch, d)` or `(*batch, P, d)`.
            context: `(*batch, c)`.

        Returns:
            `(*batch, k)` or `(*batch, P, k)`.
        """
        raise NotImplementedError

    def jacobian(self, theta: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """dh/dtheta `(*batch, [P,] k, d)` for theta `(*batch, [P,] d)`, context `(*batch, c)`.

        Default: k reverse-mode passes (every output row depends only on its own theta row).
        """
        with torch.enable_grad():
            theta = theta.detach().requires_grad_(True)
            pred = self.predict(theta, context)
            rows = [
                torch.autograd.grad(pred[..., i].sum(), theta, retain_graph=i + 1 < self.obs_dim)[0]
                for i in range(self.obs_dim)
            ]
        return torch.stack(rows, dim=-2)

    def noise_scale_tril(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        """Lower Cholesky factor of ``noise_cov``, `(k, k)` or `(*batch, k, k)`."""
        return self._noise_tril.to(dtype=dtype, device=device)

    def noise_covariance(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        """``noise_cov`` cast to dtype/device, `(k, k)` or `(*batch, k, k)`."""
        return self.noise_cov.to(dtype=dtype, device=device)

    def flat_over(self, batch_shape: tuple[int, ...]) -> ObservationModel:
        """This model for a flat batch of ``prod(batch_shape)`` runs (the backends that
        flatten their runs: SVI, ngvi): a batched ``noise_cov`` `(*noise_batch, k, k)` is
        broadcast to `(*batch_shape, k, k)` and flattened to `(B, k, k)`, so a partly broadcast
        one (batch (2, 1) for runs (2, 3)) lines up run by run. An unbatched one is kept."""
        if self.noise_cov.dim() == 2:
            return self
        k = self.obs_dim
        flat = copy.copy(self)
        flat.noise_cov = self.noise_cov.expand(*batch_shape, k, k).reshape(-1, k, k)
        flat._noise_tril = self._noise_tril.expand(*batch_shape, k, k).reshape(-1, k, k)
        return flat

    # ------------------------------------------------------------------ Pyro statements
    def observation_distribution(self, theta: torch.Tensor, context: torch.Tensor):
        """``MultivariateNormal`` over y with batch shape `(*batch, [P])`, event `(k,)`."""
        pred = self.predict(theta, context)
        tril = self.noise_scale_tril(pred.dtype, pred.device)
        if _has_particle_dim(theta, context) and tril.dim() > 2:
            tril = tril.unsqueeze(-3)
        import pyro.distributions as dist  # Pyro on first use (see the note at the imports)

        return dist.MultivariateNormal(pred, scale_tril=tril, validate_args=False)

    def observe(
        self,
        theta: torch.Tensor,
        context: torch.Tensor,
        observation: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Pyro statement ``pyro.sample("obs", N(h(theta, context), R), obs=observation)``.

        Override this to bring a non-Gaussian likelihood to the particle filter.

        Args:
            theta: `(*batch, [P,] d)`; context: `(*batch, c)`;
            observation: `(*batch, k)` or `(*batch, [P,] k)` or None.
        """
        if observation is not None and _has_particle_dim(theta, context):
            if observation.dim() == context.dim():
                observation = observation.unsqueeze(-2)
        import pyro  # on first use (see the note at the imports)

        return pyro.sample("obs", self.observation_distribution(theta, context), obs=observation)

    def log_likelihood(
        self, observation: torch.Tensor, theta: torch.Tensor, context: torch.Tensor
    ) -> torch.Tensor:
        """log p(observation | theta, context), `(*batch, [P])`, read from a trace of ``observe``.

        Args:
            observation: `(*batch, k)`; theta: `(*batch, [P,] d)`; context: `(*batch, c)`.
        """
        from pyro import poutine  # Pyro on first use (see the note at the imports)

        trace = poutine.trace(self.observe).get_trace(theta, context, observation)
        site = trace.nodes["obs"]
        return site["fn"].log_prob(site["value"])

    def quadratic_log_likelihood(
        self, observation: torch.Tensor, context: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(A, b)`` with ``log p(y | theta) = -theta^T A theta / 2 + b^T theta + const``, or None.

        A model whose log-likelihood is a quadratic form in theta declares it here (A
        `(*batch, d, d)`, b `(*batch, d)`); the particle filter then accumulates these exact
        sufficient statistics and uses the full-history posterior as the target of its MCMC
        moves. The default (None) means "not available".
        """
        return None

    def feature_log_likelihood(
        self, observation: torch.Tensor, context: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(A, b)`` with ``log p(y | theta) = -phi^T A phi / 2 + b^T phi + const`` for the
        features ``phi = self.features(theta)`` `(*, D)`, or None (the default: none).

        A model whose prediction is linear in some features of theta (``h = Psi(context)
        phi(theta)``) declares them here (A `(*batch, D, D)`, b `(*batch, D)`, summed over
        observations as they come): the whole history's log-likelihood of a static theta is
        then the same quadratic form in the summed statistics, O(D^2) per evaluation whatever
        the history's length (:mod:`inference.history`), and the particle filter, ngvi and
        svi work on the exact full-history posterior instead of a one-step approximation.
        """
        return None

    def features(self, theta: torch.Tensor) -> torch.Tensor:
        """phi(theta) `(*, D)` for theta `(*, d)`: see :meth:`feature_log_likelihood`."""
        raise NotImplementedError(f"{type(self).__name__} declares no features")

    def feature_jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """phi `(B, D)` and d phi / d theta `(B, D, d)` at theta `(B, d)`. Default: D reverse
        passes (each feature depends only on its own run's theta); a model with a closed
        form overrides it."""
        with torch.enable_grad():
            theta = theta.detach().requires_grad_(True)
            phi = self.features(theta)
            rows = [torch.autograd.grad(phi[:, i].sum(), theta,
                                        retain_graph=i + 1 < phi.shape[-1])[0]
                    for i in range(phi.shape[-1])]
        return phi.detach(), torch.stack(rows, dim=-2)

    def pyro_model(
        self,
        observation: torch.Tensor | None,
        context: torch.Tensor,
        prior_loc: torch.Tensor,
        prior_scale_tril: torch.Tensor,
        drift_scale_tril: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One filtering step as a Pyro model over a flat batch of B runs.

        ``theta ~ N(prior_loc, prior_scale_tril prior_scale_tril^T)`` (site "theta"), then
        optionally a random-walk drift (site "theta_drifted"), then the observation ("obs"),
        all inside ``pyro.plate("runs", B)``.

        Args:
            observation: `(B, k)` or None; context: `(B, c)`;
            prior_loc: `(B, d)`; prior_scale_tril: `(B, d, d)`;
            drift_scale_tril: `(B, d, d)` or None.

        Returns:
            theta after the drift, `(B, d)`.
        """
        import pyro  # on first use (see the note at the imports)
        import pyro.distributions as dist

        with pyro.plate("runs", prior_loc.shape[0]):
            prior = dist.MultivariateNormal(prior_loc, scale_tril=prior_scale_tril)
            theta = pyro.sample("theta", prior)
            if drift_scale_tril is not None:
                theta = pyro.sample(
                    "theta_drifted", dist.MultivariateNormal(theta, scale_tril=drift_scale_tril)
                )
            self.observe(theta, context, observation)
        return theta


def has_quadratic_likelihood(model: ObservationModel) -> bool:
    """Does ``model`` declare ``quadratic_log_likelihood`` (a log-likelihood quadratic in theta,
    so exact sufficient statistics, and a Gauss-Newton step that is exact)?"""
    own = type(model).quadratic_log_likelihood
    return own is not ObservationModel.quadratic_log_likelihood


def has_feature_likelihood(model: ObservationModel) -> bool:
    """Does ``model`` declare ``feature_log_likelihood`` (a log-likelihood quadratic in
    features of theta, so exact full-history statistics)?"""
    own = type(model).feature_log_likelihood
    return own is not ObservationModel.feature_log_likelihood


class LinearObservation(ObservationModel):
    """``y = H(context) theta + xi``: the model for which exact Kalman filtering is possible.

    Args:
        matrix_fn: context `(*batch, c)` -> H `(*batch, k, d)`.
        noise_cov: `(k, k)` or `(*batch, k, k)`, positive definite.
        param_dim: d.
        obs_dim: k; defaults to the size of ``noise_cov``.
        context_dim: c, or None to accept any.
    """

    def __init__(
        self,
        matrix_fn: Callable[[torch.Tensor], torch.Tensor],
        noise_cov: torch.Tensor,
        param_dim: int,
        obs_dim: int | None = None,
        context_dim: int | None = None,
    ):
        if not callable(matrix_fn):
            raise InferenceInputError(f"matrix_fn: expected a callable, got {type(matrix_fn)!r}")
        noise_cov = torch.as_tensor(noise_cov)
        if obs_dim is None:
            obs_dim = int(noise_cov.shape[-1]) if noise_cov.dim() >= 2 else 0
        super().__init__(noise_cov, param_dim, obs_dim, context_dim)
        self.matrix_fn = matrix_fn

    def matrix(self, context: torch.Tensor) -> torch.Tensor:
        """H `(*batch, k, d)` for context `(*batch, c)`."""
        return self.matrix_fn(context)

    def predict(self, theta: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        h = self.matrix(context)
        if _has_particle_dim(theta, context):
            return theta @ h.transpose(-1, -2)  # (*b, P, d) @ (*b, d, k)
        return (h @ theta.unsqueeze(-1)).squeeze(-1)

    def quadratic_log_likelihood(self, observation, context):
        """``A = H^T R^-1 H`` `(*batch, d, d)`, ``b = H^T R^-1 y`` `(*batch, d)`."""
        h = self.matrix(context)
        tril = self.noise_scale_tril(h.dtype, h.device)
        whitened = torch.linalg.solve_triangular(tril, h, upper=False)  # L^-1 H
        white_y = torch.linalg.solve_triangular(tril, observation.unsqueeze(-1), upper=False)
        a = whitened.transpose(-1, -2) @ whitened
        b = (whitened.transpose(-1, -2) @ white_y).squeeze(-1)
        return 0.5 * (a + a.transpose(-1, -2)), b

    def jacobian(self, theta: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        h = self.matrix(context)
        if _has_particle_dim(theta, context):
            h = h.unsqueeze(-3)
        return h.expand(*theta.shape[:-1], self.obs_dim, self.param_dim)


class KroneckerObservation(LinearObservation):
    """``y = Theta z + xi`` with ``theta = vec(Theta)`` row-major, ``Theta`` `(k, c)`: a linear
    regression of every output on one shared regressor ``z`` (the context).

    It is a :class:`LinearObservation` with ``H(z) = kron(I_k, z^T)`` `(*batch, k, k c)`, so
    every backend treats it as one (``matrix`` builds H). The Kalman filter uses the structure
    instead of H: row ``i`` of ``H P`` is ``z^T`` times the ``c`` rows of P that belong to
    output i (:meth:`project`), and ``H theta`` is ``Theta z`` (:meth:`predict_mean`): ``k c d``
    multiplications instead of ``k d^2`` for ``d = k c`` parameters.

    Args:
        noise_cov: `(k, k)` or `(*batch, k, k)`, positive definite.
        obs_dim: k, the number of outputs.
        context_dim: c, the size of the regressor z (d = k c).
    """

    def __init__(self, noise_cov: torch.Tensor, obs_dim: int, context_dim: int):
        k = _check_positive_int(obs_dim, "obs_dim")
        c = _check_positive_int(context_dim, "context_dim")
        super().__init__(self._kron_matrix, noise_cov, param_dim=k * c, obs_dim=k,
                         context_dim=c)

    def _kron_matrix(self, z: torch.Tensor) -> torch.Tensor:
        """z `(*batch, c)` -> H = kron(I_k, z^T) `(*batch, k, k c)`."""
        eye = torch.eye(self.obs_dim, dtype=z.dtype, device=z.device)
        return (eye[:, :, None] * z[..., None, None, :]).reshape(*z.shape[:-1], self.obs_dim, -1)

    def project(
        self, cov: torch.Tensor, context: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(H P, H P H^T)`` for P = ``cov`` `(*batch, d, d)` and z = ``context``
        `(*batch, c)`, without building H: `(*batch, k, d)` and `(*batch, k, k)`.

        Row i of ``H P`` is z^T times P's rows ``i c ... i c + c - 1``; ``H P H^T`` weights
        the columns of ``H P`` the same way. Like the dense ``H @ P`` it reads P once; a Kalman
        update here is bound by its passes over the `(B, d, d)` covariances, not by these
        products.
        """
        k, c = self.obs_dim, self.context_dim
        hp = torch.einsum("...j,...ijd->...id", context, cov.unflatten(-2, (k, c)))
        hph = torch.einsum("...ilj,...j->...il", hp.unflatten(-1, (k, c)), context)
        return hp, hph

    def predict_mean(self, theta: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``H(z) theta = Theta z`` `(*batch, k)` for theta `(*batch, d)`, z `(*batch, c)`."""
        return torch.einsum("...ij,...j->...i", theta.unflatten(-1, (self.obs_dim, -1)), context)


class FunctionObservation(ObservationModel):
    """``y = fn(theta, context) + xi`` for a batched torch function ``fn``.

    ``fn`` receives theta `(*batch, d)` with context `(*batch, c)`, or theta `(*batch, P, d)`
    with context `(*batch, 1, c)`, must broadcast like torch, and return `(*batch, [P,] k)`.
    Differentiable ``fn`` gives SVI its gradients.
    """

    def __init__(
        self,
        fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        noise_cov: torch.Tensor,
        param_dim: int,
        obs_dim: int,
        context_dim: int | None = None,
    ):
        if not callable(fn):
            raise InferenceInputError(f"fn: expected a callable, got {type(fn)!r}")
        super().__init__(noise_cov, param_dim, obs_dim, context_dim)
        self.fn = fn

    def predict(self, theta: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        if _has_particle_dim(theta, context):
            context = context.unsqueeze(-2)
        return self.fn(theta, context)
