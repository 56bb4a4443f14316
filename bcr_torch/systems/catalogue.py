"""The field's standard linear systems, as their sources give them: matrices, cost and noise.

Each :class:`System` is the ``[plant]``, ``[cost]`` (and where the source needs it, ``[task]``)
tables of an experiment config. The matrix systems are also plant types of their own
(``[plant] type = "chained-integrator"``, registered in :mod:`bcr_torch.systems.plant_types`); the
point mass and the random plants reuse the paper's plant types. ``bcr list`` shows them all and
``bcr suite`` runs them under the regimes of :mod:`bcr_torch.suite.regimes`.

Process noise is ``N(0, I)`` wherever the source does not say otherwise (Dean et al.'s code,
``sigma_w = 1``); a ``plant.noise_cov`` in the config replaces it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from bcr_torch.errors import InputError

__all__ = ["MATRIX_SYSTEMS", "SEEDED_SYSTEMS", "SYSTEMS", "MatrixSystem", "System", "get_system",
           "seeded_system"]

DEAN = ("Dean, Mania, Matni, Recht & Tu 2018, 'Regret bounds for robust adaptive control of "
        "the LQR', code: robust-adaptive-lqr, python/examples.py")


@dataclass(frozen=True)
class MatrixSystem:
    """A fixed plant ``x+ = F x + G u + xi``, ``xi ~ N(0, noise_cov)``, as nested lists.

    Attributes:
        F: `(n, n)` rows; G: `(n, m)` rows; noise_cov: `(n, n)` rows (default I).
        C: None (state feedback) or `(p, n)` rows: an output-feedback variant, ``y = C x + v``;
        obs_noise_cov: `(p, p)` rows, the covariance of v (with C).
    """

    F: list
    G: list
    noise_cov: list | None = None
    C: list | None = None
    obs_noise_cov: list | None = None

    @property
    def output_feedback(self) -> bool:
        return self.C is not None

    @property
    def state_dim(self) -> int:
        return len(self.F)

    @property
    def control_dim(self) -> int:
        return len(self.G[0])

    def noise(self) -> list:
        n = self.state_dim
        return self.noise_cov or [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]


@dataclass(frozen=True)
class System:
    """One named system of the suite.

    Attributes:
        name: the key in ``bcr list``, ``bcr suite --systems`` and (for matrix systems) the
            plant type.
        description: one line.
        source: where the matrices and the cost come from.
        plant: the ``[plant]`` table.
        cost: the ``[cost]`` table (a number q means q I).
        task: ``[task]`` keys the source needs (e.g. the paper's trials and resets).
        matrices: the plant's matrices for matrix systems (None for the paper's point mass and
            random plants, which are built by their own plant types).
    """

    name: str
    description: str
    source: str
    plant: dict
    cost: dict
    task: dict = field(default_factory=dict)
    matrices: MatrixSystem | None = None


def _eye(n: int) -> list:
    return [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]


def _diag(values) -> list:
    return [[float(v) if i == j else 0.0 for j in range(len(values))]
            for i, v in enumerate(values)]


def _inverted_pendulum() -> MatrixSystem:
    # examples.py: cart and pole masses 1, step h = 0.05, g = 9.81, friction tau = 1.
    mc, mp, h, g, tau = 1.0, 1.0, 0.05, 9.81, 1.0
    F = [[1, 0, h, 0], [0, 1, 0, h], [0, g * h * mp / mc, 1, -h * tau / mc],
         [0, g * h * (1 + mp / mc), 0, 1 - h * tau * (mc + mp) / (mc * mp)]]
    return MatrixSystem([[float(v) for v in row] for row in F], [[0.0], [0.0], [h / mc], [h / mc]])


def seeded_system(n: int, m: int, seed: int) -> MatrixSystem:
    """A random marginally unstable system, as the stress suite's larger plants: with numpy's
    ``default_rng(seed)``, ``A`` and then ``B`` standard normal `(n, n)` and `(n, m)`, ``F = 1.01
    A / rho(A)`` (spectral radius 1.01, as the Laplacian's 1.024 in Dean et al. 2018), ``G = B /
    sqrt(n)``, both rounded to 4 decimals (the system is its printed matrices); noise I."""
    import numpy as np

    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    F = 1.01 * A / np.abs(np.linalg.eigvals(A)).max()
    G = rng.standard_normal((n, m)) / np.sqrt(n)
    return MatrixSystem(np.round(F, 4).tolist(), np.round(G, 4).tolist())


# The stress suite's larger systems: (n, m, seed), m < n; seed n.
SEEDED_SYSTEMS = {"random-6x2": (6, 2, 6), "random-8x3": (8, 3, 8), "random-10x4": (10, 4, 10)}

MATRIX_SYSTEMS: dict[str, MatrixSystem] = {
    # I + 0.01 L + diag(0.02, 0.03, 0.02), L the line graph's Laplacian (examples.py).
    "laplacian": MatrixSystem([[1.01, 0.01, 0.0], [0.01, 1.01, 0.01], [0.0, 0.01, 1.01]], _eye(3)),
    # Forward Euler of x1' = x2, x2' = u with dt = 0.1, input on the last state (the defaults of
    # examples.py's chained_integrator_dynamics: decay 1, amplification 1, fullB False).
    "chained-integrator": MatrixSystem([[1.0, 0.1], [0.0, 1.0]], [[0.0], [0.1]]),
    # diag 1.01 with 1.5 below it (examples.py's transient_dynamics defaults): marginally
    # unstable, with a large transient amplification.
    "large-transient": MatrixSystem(
        [[1.01, 0.0, 0.0], [1.5, 1.01, 0.0], [0.0, 1.5, 1.01]], _eye(3)),
    "inverted-pendulum": _inverted_pendulum(),
    # A planar double integrator per axis, step 0.5 (position, velocity per axis).
    "uav": MatrixSystem([[1.0, 0.5, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.5],
                         [0.0, 0.0, 0.0, 1.0]],
                        [[0.125, 0.0], [0.5, 0.0], [0.0, 0.125], [0.0, 0.5]]),
    # The Laplacian's two coupled nodes, each with an input, and a third, stable mode (0.5) that
    # no input and no other state reaches: stabilizable, not controllable.
    "not-controllable": MatrixSystem(
        [[1.01, 0.01, 0.0], [0.01, 1.01, 0.0], [0.0, 0.0, 0.5]],
        [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]),
    **{name: seeded_system(*spec) for name, spec in SEEDED_SYSTEMS.items()},
}
# Output-feedback variants (issue 37: adaptive LQG): the same plant, a part of its state seen
# through unit-variance noise (V = I, the process noise's own scale on these systems).
MATRIX_SYSTEMS["laplacian-partial"] = dataclasses.replace(
    MATRIX_SYSTEMS["laplacian"], C=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
    obs_noise_cov=[[1.0, 0.0], [0.0, 1.0]])
MATRIX_SYSTEMS["uav-positions"] = dataclasses.replace(
    MATRIX_SYSTEMS["uav"], C=[[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]],
    obs_noise_cov=[[1.0, 0.0], [0.0, 1.0]])


def _matrix_system(name: str, description: str, source: str, Q, R) -> System:
    return System(name, description, source, {"type": name}, {"Q": Q, "R": R},
                  matrices=MATRIX_SYSTEMS[name])


_POINT_MASS_COST = {"Q": _diag([1.0, 0.01, 1.0, 0.01]), "R": _diag([0.001, 0.001])}

SYSTEMS: dict[str, System] = {s.name: s for s in [
    _matrix_system("laplacian", "marginally unstable graph Laplacian (3 states, B = I)",
                   DEAN + "; Q = 1e-3 I, R = I as in the paper's Section 6", 1e-3, 1.0),
    _matrix_system("chained-integrator", "double integrator, one input on the last state",
                   DEAN + " (chained_integrator_dynamics); Q = R = I", 1.0, 1.0),
    _matrix_system("large-transient", "lower-bidiagonal plant with a large transient (B = I)",
                   DEAN + " (transient_dynamics); Q = R = I", 1.0, 1.0),
    _matrix_system("inverted-pendulum", "cart-pole linearised upright, one input (4 states)",
                   DEAN + " (inverted_pendulum_dynamics); Q = R = I", 1.0, 1.0),
    _matrix_system("uav", "UAV in a plane: a double integrator per axis, step 0.5",
                   "the UAV of Lale, Azizzadenesheli, Hassibi & Anandkumar 2022 ('Reinforcement "
                   "learning with fast stabilization in linear dynamical systems'), "
                   "Q = diag(1, 0.1, 2, 0.2), R = I", _diag([1.0, 0.1, 2.0, 0.2]), 1.0),
    _matrix_system("not-controllable", "stabilizable but not controllable: a stable mode no "
                   "input reaches", "constructed here from the Laplacian's coupling; Q = R = I",
                   1.0, 1.0),
    *(_matrix_system(name, f"random marginally unstable system, {n} states, {m} inputs (seed "
                     f"{seed})", "constructed here: seeded_system(n, m, seed), Gaussian F at "
                     "spectral radius 1.01, Gaussian G / sqrt(n); Q = R = I", 1.0, 1.0)
      for name, (n, m, seed) in SEEDED_SYSTEMS.items()),
    _matrix_system("laplacian-partial", "the Laplacian seeing its first two nodes through "
                   "noise (output feedback)", DEAN + "; C picks nodes 1 and 2, V = I; Q = 1e-3 "
                   "I, R = I", 1e-3, 1.0),
    _matrix_system("uav-positions", "the UAV seeing its positions only, through noise "
                   "(output feedback)", "the UAV of Lale et al. 2022; C picks the two "
                   "positions, V = I; Q = diag(1, 0.1, 2, 0.2), R = I",
                   _diag([1.0, 0.1, 2.0, 0.2]), 1.0),
    System("point-mass", "the paper's planar point mass (4 states, 2 inputs, dt 0.01)",
           "Braun & Ortega 2010, section 3.1 (experiments/pointmass.toml)",
           {"type": "point_mass", "dt": 0.01, "mass": 1.0, "noise_scale": 0.25,
            "noise_reading": "std"}, _POINT_MASS_COST),
    System("random", "random F, G with entries ~ U[0, 1], one plant per run (4 x 2)",
           "Braun & Ortega 2010, Table 2 (experiments/random-plants.toml), with its trials of "
           "100 steps from the unit sphere and resets beyond |x| = 10",
           {"type": "random", "state_dim": 4, "control_dim": 2, "low": 0.0, "high": 1.0,
            "point_mass_noise": True, "noise_scale": 0.25, "noise_reading": "std"},
           _POINT_MASS_COST,
           task={"trial_length": 100, "start": "sphere", "start_radius": 1.0,
                 "reset_bound": 10.0}),
]}


def output_feedback_systems() -> tuple[str, ...]:
    """The named systems whose state is seen only through ``y = C x + v``."""
    return tuple(name for name, system in SYSTEMS.items()
                 if system.matrices is not None and system.matrices.output_feedback)


def get_system(name: str) -> System:
    """The system ``name``, or an InputError listing the valid names."""
    if name not in SYSTEMS:
        raise InputError(f"unknown system {name!r}; valid: {', '.join(SYSTEMS)}")
    return SYSTEMS[name]
