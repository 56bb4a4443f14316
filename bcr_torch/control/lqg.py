"""The optimal LQG controller and its cost for known matrices (output feedback).

Plant ``x' = F x + G u + w``, ``w ~ N(0, W)``; output ``y = C x + v``, ``v ~ N(0, V)``; cost
per step ``x^T Q x + u^T R u``. The controller that minimises the average cost acts on the
filtered estimate: ``u_t = -K xhat_{t|t}`` (separation), with K the LQR gain of the control
Riccati equation (X) and xhat the Kalman filter's, whose predicted error covariance P solves
the filter Riccati equation (the dual one, ``F^T, C^T, W, V``). Its average cost is

    J* = tr(X W) + tr(K^T (R + G^T X G) K Sigma),   Sigma = P - L C P,

``L = P C^T (C P C^T + V)^-1`` the Kalman gain and Sigma the filtered error covariance. Both
Riccati equations go through the library's batched :func:`~bcr_torch.control.riccati.solve_dare`
(tests hold them and J* to scipy's DAREs and to the closed loop's stationary covariance from
scipy's Lyapunov solver).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bcr_torch.control.riccati import DareSolution, solve_dare

__all__ = ["LQGSolution", "solve_lqg"]


@dataclass
class LQGSolution:
    """:func:`solve_lqg`'s result for a batch.

    Attributes:
        control: the control DARE (``X`` `(*b, n, n)`, ``K`` `(*b, m, n)`: u = -K xhat).
        filter: the filter DARE (``X`` is P `(*b, n, n)`, the predicted error covariance).
        kalman_gain: L `(*b, n, p)`: ``xhat_{t|t} = xhat_{t|t-1} + L (y_t - C xhat_{t|t-1})``.
        filtered_cov: Sigma `(*b, n, n)`, the error covariance after the update.
        cost: J* `(*b,)`, the optimal average cost per step (NaN where ``ok`` is False).
        ok: `(*b,)` both Riccati equations solved with their stabilizing solutions.
    """

    control: DareSolution
    filter: DareSolution
    kalman_gain: torch.Tensor
    filtered_cov: torch.Tensor
    cost: torch.Tensor
    ok: torch.Tensor


def solve_lqg(F: torch.Tensor, G: torch.Tensor, C: torch.Tensor, W: torch.Tensor,
              V: torch.Tensor, Q: torch.Tensor, R: torch.Tensor) -> LQGSolution:
    """The LQG controller, filter and J* of ``(F, G, C, W, V, Q, R)``, batched over leading
    dims: F `(*b, n, n)`, G `(*b, n, m)`, C `(*b, p, n)`, W `(*b, n, n)` (PSD), V `(*b, p, p)`
    (PD), Q `(*b, n, n)`, R `(*b, m, m)`."""
    control = solve_dare(F, G, Q, R)
    filt = solve_dare(F.mT, C.mT, W, V)  # the dual equation: its X is P
    P = filt.X
    innovation = C @ P @ C.mT + V  # (*b, p, p)
    gain = torch.linalg.solve(innovation, C @ P).mT  # L = P C^T S^-1, S symmetric
    filtered = P - gain @ C @ P
    filtered = 0.5 * (filtered + filtered.mT)
    X, K = control.X, control.K
    weight = K.mT @ (R + G.mT @ X @ G) @ K
    cost = (X * W).sum((-2, -1)) + (weight * filtered).sum((-2, -1))
    ok = control.ok & filt.ok
    return LQGSolution(control, filt, gain, filtered, torch.where(ok, cost, torch.nan), ok)
