"""Nonlinear plants ``x_{t+1} = f(x_t, u_t; theta) + xi`` with unknown physical parameters.

A plant is a batched, differentiable torch function ``f`` of state, input and parameters, a
true parameter per run, a noise covariance and a torque/force limit. The tailored controller
for a parameter is LQR on the linearisation at the target (upright, at rest), obtained with
``torch.func`` Jacobians and the batched Riccati solver; the Bayesian control rule samples the
parameter from its posterior each step and applies that controller.

Parameters are positive: the filters work on ``phi = log(theta)``, so every draw is a
physically valid plant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch.func import jacrev, vmap

from bcr_torch.errors import InputError
from bcr_torch.validation import check_step_shapes

GRAVITY = 9.81


@dataclass
class NonlinearPlant:
    """A batch of nonlinear plants.

    Attributes:
        dynamics: ``f(x (*b, n), u (*b, m), theta (*b, p)) -> (*b, n)``, broadcasting like
            torch, differentiable, without in-place ops (``torch.func`` needs that).
        theta: `(B, p)` the true parameters of the runs.
        noise_cov: `(n, n)` process noise covariance (positive definite for inference).
        u_max: input limit: controls are clipped to ``[-u_max, u_max]``.
        param_names: names of the p parameters (for docs and plots).
        control_dim: m.
    """

    dynamics: callable
    theta: torch.Tensor
    noise_cov: torch.Tensor
    u_max: float
    param_names: tuple[str, ...]
    control_dim: int

    @property
    def state_dim(self) -> int:
        return self.noise_cov.shape[-1]

    @property
    def param_dim(self) -> int:
        return self.theta.shape[-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.theta.dtype

    def clip(self, u: torch.Tensor) -> torch.Tensor:
        return u.clamp(-self.u_max, self.u_max)

    def sample_noise(self, batch_shape, generator: torch.Generator) -> torch.Tensor:
        z = torch.randn(*batch_shape, self.state_dim, generator=generator, dtype=self.dtype)
        return (torch.linalg.cholesky(self.noise_cov) @ z[..., None])[..., 0]

    def step(self, x: torch.Tensor, u: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        if x.shape[-1:] != (self.state_dim,) or u.shape[-1:] != (self.control_dim,):
            # the dynamics read u[..., 0]: a wrong u would be taken silently
            check_step_shapes(x, u, noise, self.state_dim, self.control_dim)
        return self.dynamics(x, self.clip(u), self.theta) + noise

    def linearization(self, theta: torch.Tensor | None = None):
        """``(A (B, n, n), B (B, n, m))``: Jacobians of f at the target (x = 0, u = 0)."""
        return linearize(self.dynamics, self.theta if theta is None else theta,
                         self.state_dim, self.control_dim)


def linearize(dynamics, theta: torch.Tensor, n: int, m: int):
    """Jacobians of ``dynamics`` at x = 0, u = 0 for every parameter row of theta `(B, p)`.

    Returns ``A`` `(B, n, n)` and ``B`` `(B, n, m)`, by ``torch.func.jacrev`` under ``vmap``.
    """
    x0 = torch.zeros(theta.shape[0], n, dtype=theta.dtype)
    u0 = torch.zeros(theta.shape[0], m, dtype=theta.dtype)

    def single(x, u, th):
        return dynamics(x, u, th)

    A = vmap(jacrev(single, argnums=0))(x0, u0, theta)
    B = vmap(jacrev(single, argnums=1))(x0, u0, theta)
    return A, B


def pendulum_dynamics(dt: float):
    """Damped pendulum, angle from upright: state (angle, angular velocity), torque input.

    ``w' = w + dt (g/l sin(a) - b/(m l^2) w + u/(m l^2))``, ``a' = a + dt w'`` (semi-implicit
    Euler); theta = (m, l, b).
    """
    def f(x, u, theta):
        mass, length, damping = theta[..., 0], theta[..., 1], theta[..., 2]
        angle, rate = x[..., 0], x[..., 1]
        inertia = mass * length**2
        accel = GRAVITY / length * torch.sin(angle) - damping / inertia * rate \
            + u[..., 0] / inertia
        rate_next = rate + dt * accel
        return torch.stack(torch.broadcast_tensors(angle + dt * rate_next, rate_next), dim=-1)

    return f


def cartpole_dynamics(dt: float):
    """Cart-pole, pole angle from upright: state (x, x', angle, angle'), force on the cart.

    The classic equations (Barto, Sutton & Anderson 1983) with theta = (cart mass M, pole
    mass m, pole half-length l), explicit Euler.
    """
    def f(x, u, theta):
        cart, pole, half = theta[..., 0], theta[..., 1], theta[..., 2]
        pos, vel, angle, rate = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
        total = cart + pole
        sin, cos = torch.sin(angle), torch.cos(angle)
        temp = (u[..., 0] + pole * half * rate**2 * sin) / total
        angle_acc = (GRAVITY * sin - cos * temp) / (half * (4.0 / 3.0 - pole * cos**2 / total))
        acc = temp - pole * half * angle_acc * cos / total
        # Position rows do not involve theta: broadcast them to the parameters' batch.
        rows = torch.broadcast_tensors(pos + dt * vel, vel + dt * acc, angle + dt * rate,
                                       rate + dt * angle_acc)
        return torch.stack(rows, dim=-1)

    return f


def log_normal_plant(dynamics, nominal: tuple[float, ...], names: tuple[str, ...],
                     state_dim: int, runs: int, generator: torch.Generator, u_max: float,
                     noise_std: float, prior_log_std: float,
                     dtype: torch.dtype = torch.float64) -> NonlinearPlant:
    """A plant with true parameters drawn per run from the log-normal prior
    ``log theta ~ N(log nominal, prior_log_std^2)`` (positive by construction).

    ``dynamics`` is an ``f(x, u, theta)`` as :class:`NonlinearPlant` takes it; the named plants
    (``pendulum``, ``cartpole``) are registered in :mod:`bcr_torch.systems.plant_types`.
    """
    if len(nominal) != len(names):
        raise InputError(f"nominal: expected {len(names)} values (one per name in {names}), "
                         f"got {len(nominal)}")
    log_nominal = torch.tensor([math.log(v) for v in nominal], dtype=dtype)
    theta = torch.exp(log_nominal + prior_log_std * torch.randn(
        runs, len(names), generator=generator, dtype=dtype))
    noise = noise_std**2 * torch.eye(state_dim, dtype=dtype)
    return NonlinearPlant(dynamics, theta, noise, u_max, names, control_dim=1)
