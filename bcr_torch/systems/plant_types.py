"""The one registry of plant types that experiment configs name (``[plant] type = ...``).

A plant type turns the ``[plant]`` table of a config into a :class:`~bcr_torch.systems.plants.Plant`
for a batch of runs, checks the table first (errors name the key), and tells the figures how to
draw it. A new plant type is one :func:`register_plant_type` call; ``bcr list`` shows them all.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from bcr_torch.control.stabilizability import unstabilisable_message
from bcr_torch.errors import ConfigError, InputError
from bcr_torch.support.registry import Registry
from bcr_torch.systems.catalogue import SYSTEMS, System
from bcr_torch.systems.nonlinear import cartpole_dynamics, log_normal_plant, pendulum_dynamics
from bcr_torch.systems.plants import (
    LinearGaussianPlant,
    Plant,
    massless_particle,
    point_mass,
    random_plants,
    zero_order_hold,
)

# The ``[plant]`` table of a config (``bcr_torch.running.config.PlantConfig``): plant types read its
# fields by name and sit below the config, which checks and lists them.
PlantConfig = Any

LINEAR, NONLINEAR = "linear", "nonlinear"


@dataclass(frozen=True)
class PlantType:
    """One named kind of plant.

    Attributes:
        name: the config's ``plant.type``.
        kind: ``"linear"`` (a :class:`~bcr_torch.systems.plants.LinearGaussianPlant`: indirect and
            direct experiments, regret against J*) or ``"nonlinear"``.
        description: one line for ``bcr list``.
        build: ``build(plant_config, runs, generator) -> Plant`` with batch `(runs,)` or shared;
            random plants draw from ``generator`` (the experiment's task stream).
        check: ``check(plant_config)`` raises :class:`ConfigError` naming a bad key; called when
            a config is validated, before anything runs (optional).
        time_step: ``time_step(plant_config)``: seconds per step for time axes, or None (steps).
        plot_axes: two ``(state index, label)`` pairs for trajectory figures.
        planar: the state is ``(x, vx, y, vy)`` (speed from the velocity entries; periphery
            starts).
        dims: ``dims(plant_config) -> (n, m)`` without building the plant (the memory check
            runs before anything is allocated); None: build one plant to read them.
    """

    name: str
    kind: str
    description: str
    build: Callable[[PlantConfig, int, torch.Generator], Plant]
    check: Callable[[PlantConfig], None] | None = None
    time_step: Callable[[PlantConfig], float | None] = lambda plant: None
    plot_axes: tuple[tuple[int, str], tuple[int, str]] = ((0, "x"), (1, "y"))
    planar: bool = False
    dims: Callable[[PlantConfig], tuple[int, int]] | None = None

    def dimensions(self, plant_config: PlantConfig) -> tuple[int, int]:
        """``(n, m)`` of the plant ``plant_config`` describes."""
        if self.dims is not None:
            return self.dims(plant_config)
        plant = self.build(plant_config, 1, torch.Generator().manual_seed(0))
        return plant.state_dim, plant.control_dim


PLANT_TYPES: Registry[PlantType] = Registry("plant.type", ConfigError)


def register_plant_type(plant_type: PlantType) -> PlantType:
    """Add ``plant_type`` to :data:`PLANT_TYPES` (a name may be registered once)."""
    if plant_type.kind not in (LINEAR, NONLINEAR):
        raise InputError(f"kind must be {LINEAR!r} or {NONLINEAR!r}, got {plant_type.kind!r}")
    return PLANT_TYPES.register(plant_type.name, plant_type)


def get_plant_type(name: str) -> PlantType:
    """The registered type ``name``, or a ConfigError listing the valid ones."""
    return PLANT_TYPES.lookup(name)


# ------------------------------------------------------------------ matrices from a config
def config_matrix(name: str, value, rows: int | None = None, cols: int | None = None,
                  square: bool = False) -> torch.Tensor:
    """A config's list of lists as a float64 `(rows, cols)` matrix, or a ConfigError naming
    ``name`` with the expected shape and what it got (ragged rows, strings, NaN/inf)."""
    if rows is None and cols is None:
        want = "list of lists of numbers (rows of equal length)"
    else:
        want = (f"{rows if rows is not None else 'n'}x{cols if cols is not None else 'm'} "
                "list of lists of numbers")
    if not isinstance(value, list) or not all(
            isinstance(row, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                          for v in row) for row in value):
        raise ConfigError(f"{name} must be a {want}, got {value!r}")
    try:
        matrix = torch.tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise ConfigError(f"{name} must be a {want}, got {value!r}") from None
    if matrix.dim() != 2 or matrix.numel() == 0:
        raise ConfigError(f"{name} must be a {want}, got shape {tuple(matrix.shape)}")
    r, c = matrix.shape
    if (rows is not None and r != rows) or (cols is not None and c != cols) or \
            (square and r != c):
        shape = "square (n x n) list of lists of numbers" if square else want
        raise ConfigError(f"{name} must be a {shape} for this plant, got shape ({r}, {c})")
    if not bool(torch.isfinite(matrix).all()) or float(matrix.abs().max()) > 1e100:
        raise ConfigError(f"{name} must have finite entries of at most 1e100, got {value!r}")
    return matrix


def _linear_matrices(p: PlantConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    if not p.F or not p.G:
        raise ConfigError("plant.type 'linear' needs plant.F (n x n) and plant.G (n x m)")
    F = config_matrix("plant.F", p.F, square=True)
    n = F.shape[0]
    G = config_matrix("plant.G", p.G, rows=n)
    if p.continuous:  # F, G are the continuous-time A, B: sampled every plant.dt, input held
        F, G = zero_order_hold(F, G, p.dt)
    noise = _noise_matrix(p, n)
    if noise is None:
        noise = p.noise_std**2 * torch.eye(n, dtype=torch.float64)
    return F, G, noise


def _output_matrices(p: PlantConfig, n: int) -> dict:
    """``{"C", "obs_noise_cov"}`` of an output-feedback linear plant from ``plant.C`` and
    ``plant.obs_noise_cov`` (both or neither), checked as the plant checks them."""
    if not p.C and not p.obs_noise_cov:
        return {}
    if not p.C or not p.obs_noise_cov:
        raise ConfigError("plant.C and plant.obs_noise_cov go together (an output-feedback "
                          "plant needs both)")
    C = config_matrix("plant.C", p.C, cols=n)
    V = config_matrix("plant.obs_noise_cov", p.obs_noise_cov, rows=C.shape[0],
                      cols=C.shape[0])
    return {"C": C, "obs_noise_cov": V}


def _check_linear(p: PlantConfig) -> None:
    F, G, noise = _linear_matrices(p)
    _check_stabilisable(p.type, F, G)
    output = _output_matrices(p, F.shape[0])
    if output:
        try:  # V positive definite, (C, F) detectable: the plant's own checks, by name
            LinearGaussianPlant(F, G, noise, **output)
        except InputError as error:
            raise ConfigError(f"plant: {error}") from None


def _check_stabilisable(name: str, F, G) -> None:
    """A fixed plant that no controller can stabilise is refused at load, naming the mode."""
    message = unstabilisable_message(name, F, G)
    if message:
        raise ConfigError(message)


def _noise_matrix(p: PlantConfig, n: int) -> torch.Tensor | None:
    """``plant.noise_cov`` checked (symmetric PSD, n x n), or None when not given."""
    if not p.noise_cov:
        return None
    noise = config_matrix("plant.noise_cov", p.noise_cov, rows=n, cols=n)
    asym = float((noise - noise.T).abs().max())
    if asym > 1e-12 * max(1.0, float(noise.abs().max())):
        raise ConfigError(f"plant.noise_cov must be symmetric, largest asymmetry {asym:.3g}")
    low = float(torch.linalg.eigvalsh(noise).min())
    if low < -1e-12 * max(1.0, float(noise.abs().max())):
        raise ConfigError(f"plant.noise_cov must be positive semi-definite, smallest "
                          f"eigenvalue {low:.3g}")
    return noise


def _system_type(system: System) -> PlantType:
    """A named matrix system as a plant type: its matrices, its noise unless plant.noise_cov
    replaces it."""
    matrices = system.matrices

    def check(p: PlantConfig) -> None:
        if p.F or p.G:
            raise ConfigError(f"plant.type {system.name!r} has its own F and G; use type = "
                              "\"linear\" to give plant.F and plant.G")
        _noise_matrix(p, matrices.state_dim)
        _check_stabilisable(system.name, matrices.F, matrices.G)

    def build(p: PlantConfig, runs: int, generator: torch.Generator) -> Plant:
        noise = _noise_matrix(p, matrices.state_dim)
        if noise is None:
            noise = torch.tensor(matrices.noise(), dtype=torch.float64)
        output = {}
        if matrices.output_feedback:
            output = {"C": torch.tensor(matrices.C, dtype=torch.float64),
                      "obs_noise_cov": torch.tensor(matrices.obs_noise_cov,
                                                    dtype=torch.float64)}
        return LinearGaussianPlant(torch.tensor(matrices.F, dtype=torch.float64),
                                   torch.tensor(matrices.G, dtype=torch.float64), noise,
                                   **output)

    return PlantType(system.name, LINEAR, f"{system.description} (a named system)", build,
                     check=check, dims=lambda p: (matrices.state_dim, matrices.control_dim))


def _build_linear(p: PlantConfig, runs: int, generator: torch.Generator) -> Plant:
    F, G, noise = _linear_matrices(p)
    return LinearGaussianPlant(F, G, noise, **_output_matrices(p, F.shape[0]))


def _build_random(p: PlantConfig, runs: int, generator: torch.Generator) -> Plant:
    noise = None
    if p.point_mass_noise and (p.state_dim, p.control_dim) == (4, 2):
        noise = point_mass(p.dt, p.mass, p.noise_scale, p.noise_reading).noise_cov
    elif p.noise_std > 0:
        noise = p.noise_std**2 * torch.eye(p.state_dim, dtype=torch.float64)
    return random_plants((runs,), p.state_dim, p.control_dim, generator, noise, p.low, p.high)


def _nonlinear(dynamics, nominal, names, state_dim):
    def build(p: PlantConfig, runs: int, generator: torch.Generator) -> Plant:
        return log_normal_plant(dynamics(p.dt), nominal, names, state_dim, runs, generator,
                                p.u_max, p.noise_std, p.prior_log_std)

    return build


def _check_nonlinear_noise(p: PlantConfig) -> None:
    if not p.noise_std > 0:
        raise ConfigError(f"plant.noise_std must be > 0 for nonlinear plants (the likelihood "
                          f"needs a positive definite noise), got {p.noise_std}")


register_plant_type(PlantType(
    "point_mass", LINEAR, "the paper's planar point mass (section 3.1), 4 states, 2 inputs",
    lambda p, runs, gen: point_mass(p.dt, p.mass, p.noise_scale, p.noise_reading),
    time_step=lambda p: p.dt, plot_axes=((0, "x"), (2, "y")), planar=True,
    dims=lambda p: (4, 2)))
register_plant_type(PlantType(
    "random", LINEAR, "random F, G with entries ~ U[low, high], one plant per run (Tables 2, 3)",
    _build_random, dims=lambda p: (p.state_dim, p.control_dim)))
register_plant_type(PlantType(
    "massless", LINEAR, "the paper's mass-less particle F = G = I (section 3.2)",
    lambda p, runs, gen: massless_particle(noise_std=p.noise_std)))
register_plant_type(PlantType(
    "linear", LINEAR, "any linear plant: plant.F, plant.G and plant.noise_cov as matrices",
    _build_linear, check=_check_linear, dims=lambda p: (len(p.F), len(p.G[0]))))
register_plant_type(PlantType(
    "pendulum", NONLINEAR, "damped pendulum upright, unknown (mass, length, damping)",
    _nonlinear(pendulum_dynamics, (1.0, 1.0, 0.1), ("mass", "length", "damping"), 2),
    check=_check_nonlinear_noise, time_step=lambda p: p.dt,
    plot_axes=((0, "angle"), (1, "angular velocity"))))
register_plant_type(PlantType(
    "cartpole", NONLINEAR, "cart-pole balance, unknown (cart mass, pole mass, half-length)",
    _nonlinear(cartpole_dynamics, (1.0, 0.1, 0.5), ("cart_mass", "pole_mass", "half_length"), 4),
    check=_check_nonlinear_noise, time_step=lambda p: p.dt,
    plot_axes=((0, "cart position"), (2, "pole angle"))))
# The field's standard matrix systems (bcr_torch.systems.catalogue), each a plant type of its own.
for _system in SYSTEMS.values():
    if _system.matrices is not None:
        register_plant_type(_system_type(_system))
