"""Batched linear-Gaussian plants ``x_{t+1} = F x_t + G u_t + xi_t``, ``xi ~ N(0, Omega_xi)``.

The batch is the independent runs of an experiment. Noise is drawn only from an explicit
``torch.Generator``, so one seed gives every controller in a comparison the same noise.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from bcr_torch.errors import InputError
from bcr_torch.validation import (
    as_tensor,
    broadcast_batch,
    check_finite,
    check_float_dtype,
    check_matrix,
    check_psd,
    check_step_shapes,
)


def zero_order_hold(A, B, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(F, G)`` `(n, n)`, `(n, m)` of ``x' = A x + B u`` sampled every ``dt`` with the input
    held in between (scipy's ``cont2discrete``, method ``zoh``)."""
    import scipy.signal

    if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and 0 < dt < math.inf):
        raise InputError(f"dt must be a number > 0 (the sampling time), got {dt!r}")
    A, B = as_tensor(A, "A").detach().numpy(), as_tensor(B, "B").detach().numpy()
    if A.ndim != 2 or A.shape[0] != A.shape[1] or B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise InputError(f"A must be (n, n) and B (n, m), got {A.shape} and {B.shape}")
    n, m = B.shape
    F, G, *_ = scipy.signal.cont2discrete((A, B, np.eye(n), np.zeros((n, m))), dt, method="zoh")
    return torch.from_numpy(np.ascontiguousarray(F)), torch.from_numpy(np.ascontiguousarray(G))


def _check_sizes(F: torch.Tensor, G: torch.Tensor, names: tuple[str, str] = ("F", "G")) -> None:
    """At least one state and one input: an empty F or G makes no control problem (its
    Riccati equation and posterior have nothing to solve)."""
    for name, size, what, shape in ((names[0], F.shape[-1], "state (n >= 1)", F.shape),
                                    (names[1], G.shape[-1], "input (m >= 1)", G.shape)):
        if size == 0:
            raise InputError(f"{name}: expected at least one {what}, got shape {tuple(shape)}")


@runtime_checkable
class Plant(Protocol):
    """What the simulator, the tasks and the controllers need of a plant, linear or not.

    Implemented by :class:`LinearGaussianPlant` and
    :class:`~bcr_torch.systems.nonlinear.NonlinearPlant`;
    named plant types for configs are registered in :mod:`bcr_torch.systems.plant_types`.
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
        dt: the sampling time in seconds where one is known (:meth:`from_statespace` keeps
            a discrete system's or the discretisation's), else None; only
            :meth:`to_statespace` reads it.
        C: None (the state is measured: state feedback) or the observation matrix `(p, n)`
            of an output-feedback plant, ``y = C x + v`` (known to the controllers).
        obs_noise_cov: `(p, p)` the covariance V of v, symmetric positive definite (with
            ``C`` only). One such plant must be detectable: no unstable mode of F that C
            cannot see (no filter could track it).

    Naming at the python-control boundary: its ``A, B`` are our ``F, G`` (``x+ = F x + G u``,
    the paper's letters); its ``C = I, D = 0`` (the state is measured).
    """

    F: torch.Tensor
    G: torch.Tensor
    noise_cov: torch.Tensor
    dt: float | None = None
    C: torch.Tensor | None = None
    obs_noise_cov: torch.Tensor | None = None

    def __post_init__(self):
        if self.dt is not None and not (isinstance(self.dt, (int, float))
                                        and not isinstance(self.dt, bool)
                                        and math.isfinite(self.dt) and self.dt > 0):
            raise InputError(f"dt: expected a positive number of seconds or None, got "
                             f"{self.dt!r}")
        for name in ("F", "G", "noise_cov"):  # numpy arrays and nested lists become float64
            object.__setattr__(self, name, as_tensor(getattr(self, name), name))
        check_matrix(self.F, "F", None, None, ("n", "n"))
        n = self.F.shape[-1]
        if self.F.shape[-2] != n:
            raise InputError(f"F must be square, shape (*batch, n, n), got {tuple(self.F.shape)}")
        check_matrix(self.G, "G", n, None, ("n", "m"))
        _check_sizes(self.F, self.G)
        check_matrix(self.noise_cov, "noise_cov", n, n)
        broadcast_batch({"F": self.F, "G": self.G, "noise_cov": self.noise_cov})
        if len({self.F.dtype, self.G.dtype, self.noise_cov.dtype}) > 1:
            raise InputError("F, G and noise_cov must share one dtype, got "
                             f"{self.F.dtype}, {self.G.dtype}, {self.noise_cov.dtype}")
        check_float_dtype(self.F.dtype, "F, G and noise_cov")  # before check_psd's Cholesky
        for name in ("F", "G", "noise_cov"):
            check_finite(getattr(self, name), name)
        check_psd(self.noise_cov, "noise_cov", strict=False)
        self._check_output()

    def _check_output(self) -> None:
        """``C`` and ``obs_noise_cov`` together, their shapes and dtype, V positive definite,
        and one plant's (C, F) detectable; each failure names the argument."""
        if self.C is None and self.obs_noise_cov is None:
            return
        if self.C is None or self.obs_noise_cov is None:
            raise InputError("C and obs_noise_cov go together (an output-feedback plant needs "
                             f"both); got {'C' if self.C is not None else 'obs_noise_cov'} "
                             "alone")
        n = self.state_dim
        for name in ("C", "obs_noise_cov"):
            object.__setattr__(self, name, as_tensor(getattr(self, name), name))
        if self.C.dim() != 2 or self.C.shape[1] != n or self.C.shape[0] < 1:
            raise InputError(f"C: expected shape (p, {n}) (p outputs of the n = {n} states), "
                             f"got {tuple(self.C.shape)}")
        p = self.C.shape[0]
        if tuple(self.obs_noise_cov.shape) != (p, p):
            raise InputError(f"obs_noise_cov: expected shape ({p}, {p}) for the {p} outputs "
                             f"of C, got {tuple(self.obs_noise_cov.shape)}")
        if self.C.dtype != self.F.dtype or self.obs_noise_cov.dtype != self.F.dtype:
            raise InputError(f"C and obs_noise_cov must have F's dtype {self.F.dtype}")
        for name in ("C", "obs_noise_cov"):
            check_finite(getattr(self, name), name)
        check_psd(self.obs_noise_cov, "obs_noise_cov", strict=True)
        if self.F.dim() == 2:
            from bcr_torch.control.stabilizability import undetectable_message

            message = undetectable_message(self.F.detach().numpy(), self.C.detach().numpy())
            if message:
                raise InputError(message)

    @property
    def output_dim(self) -> int | None:
        """p, the outputs of an output-feedback plant; None where the state is measured."""
        return None if self.C is None else self.C.shape[0]

    @functools.cached_property
    def obs_noise_factor(self) -> torch.Tensor:
        """`(p, p)` the lower Cholesky factor of ``obs_noise_cov``."""
        if self.obs_noise_cov is None:
            raise InputError("obs_noise_factor: this plant measures its state (no C)")
        return torch.linalg.cholesky(self.obs_noise_cov)

    def observe(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """``y = C x + v`` `(*batch, p)` for x `(*batch, n)`, v drawn from ``generator``."""
        if self.C is None:
            raise InputError("observe: this plant measures its state (no C)")
        v = torch.randn(*x.shape[:-1], self.C.shape[0], generator=generator, dtype=x.dtype)
        return x @ self.C.mT + v @ self.obs_noise_factor.mT

    @classmethod
    def from_statespace(cls, sys, noise_cov, dt: float | None = None) -> LinearGaussianPlant:
        """The plant of a python-control ``StateSpace`` under state feedback (C and D unused).

        Args:
            sys: a ``control.StateSpace``: discrete (``sys.dt > 0`` or ``True``) taken as is,
                or continuous (``sys.dt == 0``), discretised by zero-order hold with ``dt``.
            noise_cov: `(n, n)` covariance of the process noise per (discrete) step.
            dt: the sampling time for a continuous ``sys``; for a discrete one it must agree
                with ``sys.dt`` if given.
        """
        for name in ("A", "B", "dt"):
            if not hasattr(sys, name):
                raise InputError(f"sys must be a control.StateSpace (with A, B and dt), got "
                                 f"{type(sys).__name__}")
        A, B = as_tensor(np.asarray(sys.A), "sys.A"), as_tensor(np.asarray(sys.B), "sys.B")
        _check_sizes(A, B, ("sys.A", "sys.B"))  # before the discretisation, naming sys
        if sys.dt is None or sys.dt == 0:  # python-control: 0 continuous, None unspecified
            if dt is None:
                raise InputError("sys is continuous-time (sys.dt = 0): pass dt, the sampling "
                                 "time, to discretise it by zero-order hold")
            A, B = zero_order_hold(A, B, dt)
        elif dt is not None and sys.dt is not True and not math.isclose(dt, sys.dt):
            raise InputError(f"dt = {dt} disagrees with the discrete sys.dt = {sys.dt}")
        elif sys.dt is not True:
            dt = float(sys.dt)
        return cls(A, B, noise_cov, dt=None if dt is None else float(dt))

    def to_statespace(self, K=None, dt: float | bool | None = None):
        """A python-control ``StateSpace`` with C = I and D = 0 (the state is measured):
        ``x+ = F x + G u``, or with a gain ``K`` `(m, n)` the closed loop
        ``x+ = (F - G K) x + G v``. ``dt``: its sampling time; None (the default) takes the
        plant's own ``dt`` where it has one, else True (discrete, unspecified).
        Needs python-control (``pip install 'bcr-torch[control]'``) and one plant (no batch)."""
        try:
            import control
        except ImportError:
            raise InputError("to_statespace needs python-control: pip install "
                             "'bcr-torch[control]'") from None
        if self.F.dim() != 2 or self.G.dim() != 2:
            raise InputError(f"to_statespace takes one plant; this one has batch shape "
                             f"{tuple(self.batch_shape)} (index it first)")
        F, G = self.F.detach().numpy(), self.G.detach().numpy()
        if K is not None:
            K = as_tensor(K, "K").detach().numpy()
            if K.shape != (self.control_dim, self.state_dim):
                raise InputError(f"K must have shape ({self.control_dim}, {self.state_dim}), "
                                 f"got {tuple(K.shape)}")
            F = F - G @ K
        n, m = self.state_dim, self.control_dim
        if dt is None:
            dt = True if self.dt is None else self.dt
        return control.ss(F, G, np.eye(n), np.zeros((n, m)), dt)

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
                and x.shape[1] == self.F.shape[1] and u.shape[1] == self.G.shape[1]
                and x.dtype == u.dtype == noise.dtype == self.F.dtype == self.G.dtype):
            # One plant for every run, one batch (the simulator's call, every step): two fused
            # multiply-adds instead of eight ops. Other shapes and dtypes broadcast below.
            return torch.addmm(torch.addmm(noise, x, self.F.mT), u, self.G.mT)
        check_step_shapes(x, u, noise, self.state_dim, self.control_dim)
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
    return LinearGaussianPlant(F, G, readings[noise_reading] * torch.diag(diag), dt=dt)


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
