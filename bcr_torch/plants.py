"""Batched linear-Gaussian plants ``x_{t+1} = F x_t + G u_t + xi_t``, ``xi ~ N(0, Omega_xi)``.

The batch is the independent runs of an experiment. Noise is drawn only from an explicit
``torch.Generator``, so one seed gives every controller in a comparison the same noise.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch

from bcr_torch.errors import InputError
from bcr_torch.validation import (
    broadcast_batch,
    check_finite,
    check_matrix,
    check_psd,
    check_tensor,
)


@runtime_checkable
class Plant(Protocol):
    """What the simulator, the tasks and the controllers need of a plant, linear or not.

    Implemented by :class:`LinearGaussianPlant` and :class:`~bcr_torch.nonlinear.NonlinearPlant`;
    named plant types for configs are registered in :mod:`bcr_torch.plant_types`.
    """

    noise_cov: torch.Tensor  # `(*batch, n, n)` process noise covariance Omega_xi

    @property
    def state_dim(self) -> int: ...

    @property
    def control_dim(self) -> int: ...

    @property
    def dtype(self) -> torch.dtype: ...

    def linearization(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(A (*batch, n, n), B (*batch, n, m))`` at the target (the plant itself if linear)."""

    def sample_noise(self, batch_shape: torch.Size, generator: torch.Generator) -> torch.Tensor:
        """`(*batch_shape, n)` process noise drawn from ``generator``."""

    def step(self, x: torch.Tensor, u: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Successor state `(*batch, n)` of x `(*batch, n)` under u `(*batch, m)` and noise."""


@dataclass(frozen=True)
class LinearGaussianPlant:
    """A batch of linear plants with Gaussian process noise.

    Attributes:
        F: `(*batch, n, n)` state matrix (a batch of runs, or shared when `(n, n)`).
        G: `(*batch, n, m)` input matrix.
        noise_cov: `(*batch, n, n)` Omega_xi, symmetric PSD; may be singular (the point
            mass's is), in which case the noiseless directions are simulated exactly.
    """

    F: torch.Tensor
    G: torch.Tensor
    noise_cov: torch.Tensor

    def __post_init__(self):
        for name in ("F", "G", "noise_cov"):
            check_tensor(getattr(self, name), name)
        check_matrix(self.F, "F", None, None, ("n", "n"))
        n = self.F.shape[-1]
        if self.F.shape[-2] != n:
            raise InputError(f"F must be square, shape (*batch, n, n), got {tuple(self.F.shape)}")
        check_matrix(self.G, "G", n, None, ("n", "m"))
        check_matrix(self.noise_cov, "noise_cov", n, n)
        broadcast_batch({"F": self.F, "G": self.G, "noise_cov": self.noise_cov})
        for name in ("F", "G", "noise_cov"):
            check_finite(getattr(self, name), name)
        check_psd(self.noise_cov, "noise_cov", strict=False)
        if len({self.F.dtype, self.G.dtype, self.noise_cov.dtype}) > 1:
            raise InputError("F, G and noise_cov must share one dtype, got "
                             f"{self.F.dtype}, {self.G.dtype}, {self.noise_cov.dtype}")

    @property
    def state_dim(self) -> int:
        return self.F.shape[-1]

    @property
    def control_dim(self) -> int:
        return self.G.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        return broadcast_batch({"F": self.F, "G": self.G, "noise_cov": self.noise_cov})

    @property
    def dtype(self) -> torch.dtype:
        return self.F.dtype

    @functools.cached_property
    def noise_factor(self) -> torch.Tensor:
        """`(*batch, n, n)` S with ``S S^T = Omega_xi``, from an eigendecomposition so that a
        singular covariance works (Cholesky would fail on it). Computed once per plant (the
        plant is frozen): :meth:`sample_noise` runs every step of a simulation."""
        evals, evecs = torch.linalg.eigh(self.noise_cov)
        return evecs * evals.clamp_min(0).sqrt()[..., None, :]

    def linearization(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(F, G)``: a linear plant is its own linearisation."""
        return self.F, self.G

    def mean_next(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Noise-free successor ``F x + G u``: x `(*batch, n)`, u `(*batch, m)` -> `(*batch, n)`."""
        return (self.F @ x[..., None] + self.G @ u[..., None])[..., 0]

    def sample_noise(self, batch_shape: torch.Size, generator: torch.Generator) -> torch.Tensor:
        """`(*batch_shape, n)` draws of xi from ``generator``."""
        z = torch.randn(*batch_shape, self.state_dim, generator=generator, dtype=self.dtype)
        return (self.noise_factor @ z[..., None])[..., 0]

    def step(self, x: torch.Tensor, u: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """``F x + G u + noise``: all `(*batch, .)`; noise comes from :meth:`sample_noise`."""
        if (self.F.dim() == 2 and self.G.dim() == 2 and x.dim() == 2 and x.shape == noise.shape
                and u.dim() == 2 and u.shape[0] == x.shape[0]
                and x.dtype == u.dtype == noise.dtype == self.F.dtype == self.G.dtype):
            # One plant for every run, one batch (the simulator's call, every step): two fused
            # multiply-adds instead of eight ops. Other shapes and dtypes broadcast below.
            return torch.addmm(torch.addmm(noise, x, self.F.mT), u, self.G.mT)
        return self.mean_next(x, u) + noise


def point_mass(dt: float = 0.01, mass: float = 1.0, noise_scale: float = 0.25,
               noise_reading: str = "covariance",
               dtype: torch.dtype = torch.float64) -> LinearGaussianPlant:
    """The paper's planar point mass (section 3.1): state (x, vx, y, vy), force input (fx, fy).

    F = blockdiag([[1, dt], [0, 1]] * 2), G has dt/mass on the velocity rows. The paper writes
    the noise as ``xi ~ N[0, sqrt(dt) diag(0, 1/4, 0, 1/4)]`` (``noise_scale`` = 1/4), which
    reads two ways:

    * ``"covariance"`` (literal): Omega_xi = sqrt(dt) diag(0, s, 0, s);
    * ``"std"`` (Euler-Maruyama: sqrt(dt) scales the random variable, so the variance of a
      force noise grows like dt): Omega_xi = dt diag(0, s, 0, s).

    Either way Omega_xi is singular: the position rows are noiseless.
    """
    if dt <= 0:
        raise InputError(f"dt must be positive, got {dt}")
    if mass <= 0:
        raise InputError(f"mass must be positive, got {mass}")
    readings = {"covariance": dt**0.5, "std": dt}
    if noise_reading not in readings:
        raise InputError(f"noise_reading must be one of {', '.join(readings)}, "
                         f"got {noise_reading!r}")
    F = torch.tensor([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1]], dtype=dtype)
    G = torch.tensor([[0, 0], [dt / mass, 0], [0, 0], [0, dt / mass]], dtype=dtype)
    diag = torch.tensor([0, noise_scale, 0, noise_scale], dtype=dtype)
    return LinearGaussianPlant(F, G, readings[noise_reading] * torch.diag(diag))


def random_plants(batch_shape: tuple[int, ...] | torch.Size, state_dim: int, control_dim: int,
                  generator: torch.Generator, noise_cov: torch.Tensor | None = None,
                  low: float = 0.0, high: float = 1.0,
                  dtype: torch.dtype = torch.float64) -> LinearGaussianPlant:
    """Plants whose F `(*batch_shape, n, n)` and G `(*batch_shape, n, m)` entries are
    i.i.d. U[low, high] from ``generator`` (the paper's Table 2 uses U[0, 1]).

    ``noise_cov`` `(n, n)` defaults to zero (noiseless dynamics).
    """
    if state_dim < 1 or control_dim < 1:
        raise InputError(f"state_dim and control_dim must be >= 1, got {state_dim}, "
                         f"{control_dim}")
    if not high > low:
        raise InputError(f"high must exceed low, got low={low}, high={high}")
    shape = tuple(batch_shape)
    F = low + (high - low) * torch.rand(*shape, state_dim, state_dim, generator=generator,
                                        dtype=dtype)
    G = low + (high - low) * torch.rand(*shape, state_dim, control_dim, generator=generator,
                                        dtype=dtype)
    if noise_cov is None:
        noise_cov = torch.zeros(state_dim, state_dim, dtype=dtype)
    return LinearGaussianPlant(F, G, noise_cov.to(dtype))


def massless_particle(dim: int = 2, noise_std: float = 0.0,
                      dtype: torch.dtype = torch.float64) -> LinearGaussianPlant:
    """The paper's mass-less particle in the plane (section 3.2): F = G = I, x_{t+1} = x + u.

    The paper's example is noiseless (the noise is on the cost observation); ``noise_std``
    adds isotropic process noise if wanted.
    """
    eye = torch.eye(dim, dtype=dtype)
    return LinearGaussianPlant(eye, eye.clone(), noise_std**2 * eye)
