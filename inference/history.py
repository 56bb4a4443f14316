"""The exact full-history posterior of a static parameter, from summed feature statistics.

A model that declares ``feature_log_likelihood`` (:mod:`inference.models`) has
``log p(y_s | theta) = -phi^T A_s phi / 2 + b_s^T phi + const`` with ``phi = features(theta)``
`(D,)`. For a static theta (no drift) under a Gaussian prior the whole history's log posterior
is then

    log p(theta | y_1:t) = -theta^T P0^-1 theta / 2 + (P0^-1 m0)^T theta
                           - phi^T A phi / 2 + b^T phi + const,   A = sum_s A_s, b = sum_s b_s,

exact, and O(D^2 + cost of phi) per evaluation whatever t is. The particle filter's moves
target it (resample-move, Gilks & Berzuini 2001; IBIS, Chopin 2002), and ngvi and svi fit
their Gaussian to it (:func:`gauss_newton_map`) instead of chaining one-step approximations,
whose errors add up over the early, strongly nonlinear updates.

With a drift the parameter is a path, the history's likelihood no longer factors through
one theta, and these statistics are not used (the backends fall back to their one-step
updates; docs/inference.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ._linalg import robust_cholesky, symmetrize

__all__ = ["HistoryTarget", "gauss_newton_map", "initial_history", "uses_history"]

#: State keys of the statistics (every backend that carries them uses these names).
KEYS = ("history_prior_precision", "history_prior_linear", "history_a", "history_b")


def uses_history(model, drift) -> bool:
    """Whether a backend works on the exact full-history posterior: the model declares
    feature statistics, its likelihood is not already quadratic in theta (where the one-step
    updates are exact anyway), and the parameter is static."""
    from .models import has_feature_likelihood, has_quadratic_likelihood

    return drift is None and has_feature_likelihood(model) and not \
        has_quadratic_likelihood(model)


def initial_history(model, mean: torch.Tensor, cov: torch.Tensor) -> dict[str, torch.Tensor]:
    """The statistics at the prior N(mean `(*b, d)`, cov `(*b, d, d)`): empty A and b `(*b, D)`."""
    tril = robust_cholesky(cov)
    precision = torch.cholesky_inverse(tril)
    size = model.features(mean.reshape(-1, mean.shape[-1])[:1]).shape[-1]
    batch = mean.shape[:-1]
    return {
        "history_prior_precision": precision,
        "history_prior_linear": (precision @ mean.unsqueeze(-1)).squeeze(-1),
        "history_a": mean.new_zeros(*batch, size, size),
        "history_b": mean.new_zeros(*batch, size),
    }


@dataclass(frozen=True)
class HistoryTarget:
    """The tempered full-history posterior of one update, per run:
    ``log pi(theta) = log prior + loglik_{1:t-1} + power * loglik_t`` (see the module).

    Attributes:
        model: the observation model (its ``features`` and ``feature_jacobian``).
        prior_precision `(*b, d, d)`, prior_linear `(*b, d)`: the Gaussian prior's.
        history_a `(*b, D, D)`, history_b `(*b, D)`: the statistics of y_1:t-1.
        lik_a `(*b, D, D)`, lik_b `(*b, D)`: those of y_t.
    """

    model: object
    prior_precision: torch.Tensor
    prior_linear: torch.Tensor
    history_a: torch.Tensor
    history_b: torch.Tensor
    lik_a: torch.Tensor
    lik_b: torch.Tensor

    @classmethod
    def from_state(cls, model, state, lik_a, lik_b) -> HistoryTarget:
        """The target of the update of ``state`` by one observation's ``(lik_a, lik_b)``."""
        batch = state["history_b"].shape[:-1]
        size = state["history_b"].shape[-1]
        return cls(model, *(state[key] for key in KEYS),
                   lik_a.expand(*batch, size, size), lik_b.expand(*batch, size))

    def updated(self) -> dict[str, torch.Tensor]:
        """The statistics after the update (the new observation added)."""
        return {"history_prior_precision": self.prior_precision,
                "history_prior_linear": self.prior_linear,
                "history_a": self.history_a + self.lik_a,
                "history_b": self.history_b + self.lik_b}

    def rows(self, index: torch.Tensor, batch_dims: int) -> HistoryTarget:
        """The target of the flattened runs ``index`` (leading ``batch_dims`` dims flattened)."""
        def pick(x):
            return x.reshape(-1, *x.shape[batch_dims:])[index]

        return HistoryTarget(self.model, pick(self.prior_precision), pick(self.prior_linear),
                             pick(self.history_a), pick(self.history_b), pick(self.lik_a),
                             pick(self.lik_b))

    def jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """phi `(B, D)` and d phi / d theta `(B, D, d)` at theta `(B, d)`."""
        return self.model.feature_jacobian(theta)

    def gradient_and_curvature(self, theta: torch.Tensor):
        """At power 1 and theta `(B, [S,] d)`: the gradient of the log posterior `(B, [S,] d)`,
        ``J^T (b - A phi) + P0^-1 (m0 - theta)``, and the Gauss-Newton precision
        ``P0^-1 + J^T A J`` `(B, [S,] d, d)` (J = d phi / d theta): the curvature of every
        second-order step on this target (damped Gauss-Newton, the learning rule's)."""
        d = theta.shape[-1]
        phi, jac = self.jacobian(theta.reshape(-1, d))
        phi, jac = phi.unflatten(0, theta.shape[:-1]), jac.unflatten(0, theta.shape[:-1])
        a, b = self.history_a + self.lik_a, self.history_b + self.lik_b
        prec, lin = self.prior_precision, self.prior_linear
        if theta.dim() == lin.dim() + 1:  # draws per run: the run's matrices for each
            a, b, prec, lin = a.unsqueeze(-3), b.unsqueeze(-2), prec.unsqueeze(-3), \
                lin.unsqueeze(-2)
        residual = b - (a @ phi.unsqueeze(-1)).squeeze(-1)  # d loglik / d phi
        grad = (jac.transpose(-1, -2) @ residual.unsqueeze(-1)).squeeze(-1) + lin \
            - (prec @ theta.unsqueeze(-1)).squeeze(-1)
        return grad, prec + jac.transpose(-1, -2) @ a @ jac

    def log_density(self, theta: torch.Tensor, power) -> torch.Tensor:
        """log pi(theta) + const `(*b, [P])` for theta `(*b, [P,] d)`, power a float or `(*b,)`."""
        particles = theta.dim() == self.prior_linear.dim() + 1
        power = torch.as_tensor(power, dtype=theta.dtype, device=theta.device)
        a = self.history_a + power[..., None, None] * self.lik_a
        b = self.history_b + power[..., None] * self.lik_b
        # Rows `(*b, P, .)` times the run's matrix `(*b, ., .)`: one batched product per run
        # (a broadcast `(*b, P, 1, D) @ (*b, 1, D, D)` is P tiny products, 10x slower).
        rows = theta if particles else theta.unsqueeze(-2)
        phi = self.model.features(rows)
        lin = self.prior_linear.unsqueeze(-2)
        quad = ((phi @ a) * phi).sum(-1) + ((rows @ self.prior_precision) * rows).sum(-1)
        out = -0.5 * quad + (phi * b.unsqueeze(-2)).sum(-1) + (rows * lin).sum(-1)
        if not particles:
            out = out.squeeze(-1)
        return out.to(torch.float64)


def gauss_newton_map(target: HistoryTarget, start: torch.Tensor, max_steps: int,
                     tolerance: float = 1e-2) -> tuple[torch.Tensor, torch.Tensor]:
    """The MAP of ``target`` (power 1) by damped Gauss-Newton from ``start`` `(B, d)`, and the
    Gauss-Newton precision there, ``P0^-1 + J^T A J`` `(B, d, d)` (J = d phi / d theta).

    Each step solves with that precision and halves it (up to 30 times) until the log
    posterior does not decrease, so a far start cannot be thrown further out; a run stops when
    its step's length in the precision's metric is below ``tolerance``. The curvature is
    exact where the residuals vanish and positive definite always (written here: Pyro's
    optimisers are first order, and this is the filters' own second-order step).
    """
    theta = start.clone()
    ones = torch.ones(theta.shape[:-1], dtype=theta.dtype, device=theta.device)

    def objective(x):
        return target.log_density(x, ones)

    def curvature(x):
        grad, precision = target.gradient_and_curvature(x)
        return grad, symmetrize(precision)

    current = objective(theta)
    active = torch.isfinite(current)
    for _ in range(max_steps):
        grad, precision = curvature(theta)
        tril = robust_cholesky(precision)
        step = torch.cholesky_solve(grad.unsqueeze(-1), tril).squeeze(-1)
        length = (grad * step).sum(-1).clamp_min(0.0).sqrt()
        active = active & (length > tolerance)
        if not bool(active.any()):
            break
        scale = torch.ones_like(current)
        accepted = ~active
        for _ in range(30):
            trial = theta + scale[..., None].to(theta.dtype) * step
            value = objective(trial)
            better = active & ~accepted & torch.isfinite(value) & (value >= current)
            theta = torch.where(better[..., None], trial, theta)
            current = torch.where(better, value, current)
            accepted = accepted | better
            if bool(accepted.all()):
                break
            scale = torch.where(accepted, scale, 0.5 * scale)
        active = active & accepted  # a run whose every halving failed has converged
    _, precision = curvature(theta)
    return theta, precision
