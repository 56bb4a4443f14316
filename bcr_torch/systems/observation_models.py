"""The paper's two inference problems as ``inference`` observation models.

* indirect (section 3.1): theta = w, the row-major flatten of ``[F G]`` `(n, n+m)`; context
  ``z = (x_t, u_t)`` `(*batch, n+m)`; observation ``x_{t+1}`` `(*batch, n)`; linear in w with
  ``H(z) = kron(I_n, z^T)`` `(*batch, n, n(n+m))`, so the Kalman filter is exact.
* direct (section 3.2): theta = unconstrained Cholesky parameters of the Q-function matrix
  ``M = m^T m`` `(n+m, n+m)`; context ``(x_t, u_t, x_{t+1})`` `(*batch, 2n+m)`; observation the
  cost ``c_t`` `(*batch, 1)`, predicted by ``z^T M z - z'^T M z'`` with
  ``z' = (x_{t+1}, -L x_{t+1})``.

Sign convention: ``L = M22^{-1} M21`` and the control is ``u = -L x``. The paper's eq. (4)
writes ``L = -M22^{-1} M21`` next to ``u = -L x``, which contradicts its own intervention model
``delta(u + M22^{-1} M21 x)``; we follow the intervention model.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from bcr_torch.errors import InputError
from bcr_torch.inference import CholeskyTransform, FunctionObservation, KroneckerObservation

__all__ = [
    "DirectCostObservation",
    "direct_cost_observation_model",
    "gain_from_q_matrix",
    "indirect_observation_model",
    "pack_dynamics",
    "q_matrix",
    "unpack_dynamics",
    "whitened_prior",
]


def _check_sizes(n: int, m: int) -> None:
    for name, value in (("n", n), ("m", m)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise InputError(f"{name}: expected a positive int, got {value!r}")


# ---------------------------------------------------------------------- indirect
def unpack_dynamics(w: torch.Tensor, n: int, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """w `(*batch, n(n+m))` -> F `(*batch, n, n)`, G `(*batch, n, m)` (row-major ``[F G]``)."""
    _check_sizes(n, m)
    if w.shape[-1] != n * (n + m):
        raise InputError(
            f"w: expected shape (*batch, {n * (n + m)}), got {tuple(w.shape)}"
        )
    fg = w.reshape(*w.shape[:-1], n, n + m)
    return fg[..., :n], fg[..., n:]


def pack_dynamics(f: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """F `(*batch, n, n)`, G `(*batch, n, m)` -> w `(*batch, n(n+m))`."""
    if f.shape[-1] != f.shape[-2] or g.shape[-2] != f.shape[-2]:
        raise InputError(
            f"F, G: expected shapes (*batch, n, n) and (*batch, n, m), "
            f"got {tuple(f.shape)} and {tuple(g.shape)}"
        )
    batch = np.broadcast_shapes(f.shape[:-2], g.shape[:-2])  # torch's first call imports sympy
    fg = torch.cat([f.expand(*batch, *f.shape[-2:]), g.expand(*batch, *g.shape[-2:])], dim=-1)
    return fg.reshape(*batch, -1)


def indirect_observation_model(n: int, m: int, noise_cov: torch.Tensor) -> KroneckerObservation:
    """x_{t+1} ~ N([F G] z_t, noise_cov) as a linear model in w (paper eq. 3).

    A :class:`~inference.KroneckerObservation` (``H = kron(I_n, z^T)``, ``z = (x_t, u_t)``):
    the Kalman filter computes ``H P`` from P's rows weighted by z instead of building H.

    Args:
        n, m: state and control sizes.
        noise_cov: Omega_xi `(n, n)` or `(*batch, n, n)`, positive definite (regularise the
            point mass's singular sqrt(dt) diag(0, 1/4, 0, 1/4), e.g. by a small diagonal).
    """
    _check_sizes(n, m)
    return KroneckerObservation(noise_cov, obs_dim=n, context_dim=n + m)


# ---------------------------------------------------------------------- direct
def gain_from_q_matrix(q: torch.Tensor, n: int) -> torch.Tensor:
    """L = M22^{-1} M21 `(*batch, m, n)` from M `(*batch, n+m, n+m)`; the control is u = -L x.

    An element whose M22 is numerically singular (an overflowing draw of a far too broad
    posterior) gets NaN, so the filter rejects that run alone instead of the whole batch."""
    if q.dim() < 2 or q.shape[-1] != q.shape[-2] or not 0 < n < q.shape[-1]:
        raise InputError(
            f"M: expected shape (*batch, n+m, n+m) with n={n} < n+m, got {tuple(q.shape)}"
        )
    gain, info = torch.linalg.solve_ex(q[..., n:, n:], q[..., n:, :n])
    return torch.where((info != 0)[..., None, None], torch.nan, gain)


def q_matrix(
    f: torch.Tensor, g: torch.Tensor, q: torch.Tensor, r: torch.Tensor, v: torch.Tensor
) -> torch.Tensor:
    """[[Q + F^T V F, F^T V G], [G^T V F, R + G^T V G]] `(*batch, n+m, n+m)` for a plant."""
    top = torch.cat([q + f.mT @ v @ f, f.mT @ v @ g], dim=-1)
    bottom = torch.cat([g.mT @ v @ f, r + g.mT @ v @ g], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def _solve_or_nan(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a^-1 b, NaN for an element whose a is numerically singular (a far-out draw whose M22
    underflowed): that particle or run gets no weight, the others are untouched, as in
    :func:`gain_from_q_matrix`."""
    solution, info = torch.linalg.solve_ex(a, b)
    return torch.where((info != 0)[..., None, None], torch.nan, solution)


def _upper_positions(size: int, device) -> torch.Tensor:
    """Row-major positions of a `(size, size)` matrix's upper triangle, `(size(size+1)/2,)`."""
    rows, cols = torch.triu_indices(size, size, device=device)
    return rows * size + cols


class DirectCostObservation(FunctionObservation):
    """c_t ~ N(z^T M z - z'^T M z', sigma^2) with M = m^T m from ``transform``.

    Attributes:
        n, m: state and control sizes; transform: the :class:`CholeskyTransform` of size n+m.
    """

    def __init__(self, n: int, m: int, sigma: float | torch.Tensor, positive: str = "exp"):
        _check_sizes(n, m)
        if isinstance(sigma, torch.Tensor):  # one per run `(B,)`
            if sigma.dim() != 1 or not bool((torch.isfinite(sigma) & (sigma > 0)).all()):
                raise InputError(f"sigma: expected positive finite entries of shape (B,), "
                                 f"got {sigma!r}")
            noise = sigma.to(torch.float64).square()[:, None, None]
        elif isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0:
            noise = torch.full((1, 1), float(sigma) ** 2, dtype=torch.float64)
        else:
            raise InputError(f"sigma: expected a positive number, got {sigma!r}")
        self.n, self.m = n, m
        self.transform = CholeskyTransform(n + m, positive)
        super().__init__(
            self._predict_cost, noise, self.transform.dim, obs_dim=1, context_dim=2 * n + m
        )

    def _predict_cost(self, theta: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """theta `(*b, [P,] d)`, context `(*b, [1,] 2n+m)` -> c_hat `(*b, [P,] 1)`."""
        n, k = self.n, self.n + self.m
        q = self.transform.to_matrix(theta)
        z, x_next = context[..., :k], context[..., k:]
        batch = q.shape[:-2]
        if batch != context.shape[:-1]:  # (*b, P) against (*b, 1) in a sigma-point filter
            batch = np.broadcast_shapes(batch, context.shape[:-1])
        q = q.expand(*batch, k, k)
        z, x_next = z.expand(*batch, k), x_next.expand(*batch, n)
        gain = gain_from_q_matrix(q, n)
        z_next = torch.cat([x_next, -(gain @ x_next.unsqueeze(-1)).squeeze(-1)], dim=-1)
        # z^T M z as (z^T M) z: the pairwise order einsum chose, without its per-call path
        # search (opt_einsum planned both contractions at every call: 0.5 ms of a 3 ms step).
        now = z.unsqueeze(-2) @ q @ z.unsqueeze(-1)
        later = z_next.unsqueeze(-2) @ q @ z_next.unsqueeze(-1)
        return (now - later)[..., 0]


    # ------------------------------------------------------------------ exact statistics
    # The prediction is linear in the features phi = (M's upper triangle, S's upper triangle)
    # with S = M11 - M12 M22^-1 M21 the value matrix of M's own greedy policy (z'^T M z' =
    # x'^T S x' for z' = (x', -L x')): c_hat = psi(context)^T phi(theta). Not linear in M
    # alone (S is M's Schur complement), but D = k(k+1)/2 + n(n+1)/2 features suffice.
    def features(self, theta: torch.Tensor) -> torch.Tensor:
        """phi(theta) `(*, D)`: M's and S's upper triangles (row-major), D = 13 for n = m = 2."""
        n, k = self.n, self.n + self.m
        q = self.transform.to_matrix(theta)
        # Contiguous blocks for the batched solve (half its time on strided views), and the
        # upper triangles by one index_select of the flattened matrices (faster than a gather).
        gain = _solve_or_nan(q[..., n:, n:].contiguous(), q[..., n:, :n].contiguous())
        schur = q[..., :n, :n] - q[..., :n, n:] @ gain
        upper_k, upper_n = _upper_positions(k, q.device), _upper_positions(n, q.device)
        return torch.cat([q.flatten(-2).index_select(-1, upper_k),
                          schur.flatten(-2).index_select(-1, upper_n)], dim=-1)

    def feature_jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """phi `(B, D)` and d phi / d theta `(B, D, d)` in closed form: with m's entry j moved,
        dM_j = E_j^T m + m^T E_j and dS_j = dM11 - dM12 L - L^T dM21 + L^T dM22 L
        (L = M22^-1 M21), one batched product instead of D reverse passes."""
        n, k, tr = self.n, self.n + self.m, self.transform
        factor = tr.to_factor(theta)
        q = factor.mT @ factor
        rows, cols = tr._rows.to(theta.device), tr._cols.to(theta.device)
        if tr.positive == "exp":
            slope = torch.exp(theta)
        else:
            slope = torch.sigmoid(theta)
        slope = torch.where(tr._is_diag.to(theta.device), slope, torch.ones_like(slope))
        picked = factor[..., rows, :] * slope.unsqueeze(-1)  # (B, d, k): m's row r_j, scaled
        onehot = torch.eye(k, dtype=theta.dtype, device=theta.device)[cols]  # (d, k)
        d_q = onehot[:, :, None] * picked[..., None, :] + picked[..., :, None] * onehot[:, None, :]
        gain = _solve_or_nan(q[..., n:, n:], q[..., n:, :n])  # (B, m, n)
        gain_j, gain_t = gain.unsqueeze(-3), gain.mT.unsqueeze(-3)
        d_schur = (d_q[..., :n, :n] - d_q[..., :n, n:] @ gain_j - gain_t @ d_q[..., n:, :n]
                   + gain_t @ d_q[..., n:, n:] @ gain_j)
        schur = q[..., :n, :n] - q[..., :n, n:] @ gain
        rows_k, cols_k = torch.triu_indices(k, k)
        rows_n, cols_n = torch.triu_indices(n, n)
        phi = torch.cat([q[..., rows_k, cols_k], schur[..., rows_n, cols_n]], dim=-1)
        jac = torch.cat([d_q[..., rows_k, cols_k], d_schur[..., rows_n, cols_n]], dim=-1)
        return phi, jac.mT

    def feature_regressor(self, context: torch.Tensor) -> torch.Tensor:
        """psi(context) `(*batch, D)` with c_hat = psi^T phi (off-diagonal entries doubled)."""
        n, k = self.n, self.n + self.m
        z, x_next = context[..., :k], context[..., k:]

        def upper(v, size):  # v_i v_j for i <= j, doubled off the diagonal
            rows, cols = torch.triu_indices(size, size)
            weight = torch.where(rows == cols, 1.0, 2.0).to(v.dtype)
            return v[..., rows] * v[..., cols] * weight

        return torch.cat([upper(z, k), -upper(x_next, n)], dim=-1)

    def feature_log_likelihood(self, observation, context):
        """``A = psi psi^T / sigma^2`` `(*batch, D, D)`, ``b = psi c / sigma^2`` `(*batch, D)`."""
        psi = self.feature_regressor(context)
        precision = 1.0 / self.noise_cov[..., 0, 0].to(psi.dtype)  # () or (*batch,)
        return (precision[..., None, None] * psi.unsqueeze(-1) * psi.unsqueeze(-2),
                precision[..., None] * psi * observation[..., :1])

    # ------------------------------------------------------------------ whitening
    def preconditioner(self, theta: torch.Tensor) -> torch.Tensor:
        """Scales ``d`` `(*batch, k)` of z's coordinates for a posterior fitted to the data
        (its mean theta `(*batch, dim)`): ``d_j = sqrt(M_jj)``, so that ``M_w = diag(d)^-1 M
        diag(d)^-1`` has a unit diagonal there. d follows z's units and the cost's scale
        (rescaling a coordinate by a rescales d_j by 1/a). The fit must come from the
        nonlinear model: a least-squares fit in the features phi is not identified (any S
        with M = blkdiag(Q, R) + [F G]^T S [F G] fits noise-free data exactly)."""
        return self.transform.to_matrix(theta).diagonal(dim1=-2, dim2=-1).sqrt()


def whitened_prior(transform: CholeskyTransform, scale: torch.Tensor, mean: torch.Tensor,
                   std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The prior over theta whose whitened factor ``m_w = m diag(scale)^-1`` has the
    unconstrained parameters ``N(mean, diag(std^2))``.

    ``M = diag(d) M_w diag(d)`` is ``m = m_w diag(d)``: column j of m is scaled by d_j, so
    with the exp diagonal theta's diagonal entries shift by log d_j and its off-diagonal
    entries scale by d_j: an affine map, so the prior stays Gaussian (and a Gauss-Newton or
    particle fit of the exact posterior is unchanged but for the prior).

    Args:
        transform: the model's :class:`CholeskyTransform` (``positive="exp"``).
        scale: d `(*batch, k)`, positive; mean, std: `(dim,)` in whitened coordinates.
    Returns:
        prior mean `(*batch, dim)` and covariance `(*batch, dim, dim)` over theta.
    """
    if transform.positive != "exp":
        raise InputError(f"whitening needs the exp diagonal, got positive={transform.positive!r}")
    if scale.shape[-1] != transform.k or not bool((scale > 0).all()):
        raise InputError(f"scale: expected positive entries of shape (*batch, {transform.k}), "
                         f"got shape {tuple(scale.shape)}")
    column = scale[..., transform._cols]  # (*batch, dim): d_j of each entry's column
    diag = transform._is_diag
    prior_mean = torch.where(diag, mean + column.log(), mean * column)
    prior_std = torch.where(diag, std.expand_as(column), std * column)
    return prior_mean, torch.diag_embed(prior_std.square())


def direct_cost_observation_model(
    n: int, m: int, sigma: float | torch.Tensor, positive: str = "exp"
) -> DirectCostObservation:
    """The direct (Q-function) cost model; sigma is the cost noise's standard deviation (a
    number, or one per run `(B,)`)."""
    return DirectCostObservation(n, m, sigma, positive)
