"""bcr-torch: the Bayesian control rule for adaptive linear quadratic regulators.

The control side: plants, the batched differentiable Riccati solver, controllers, the
closed-loop simulator, metrics, the experiment runner, CLI and plots.
"""

from pathlib import Path as _Path

# The inference backends install as bcr_torch.inference (a wheel has them in the package); in a
# checkout their folder sits beside bcr_torch/, as the layout keeps it, so the package also
# looks there for subpackages. Nothing else in the checkout's top folder is a package of ours
# but experiments/ (bcr_torch.experiments in a wheel, too).
if not (_Path(__file__).parent / "inference").is_dir():
    __path__.append(str(_Path(__file__).resolve().parent.parent))  # noqa: F821

from bcr_torch.analysis.run_table import load_runs
from bcr_torch.control.riccati import DareSolution, DareStatus, lqr_gain, solve_dare
from bcr_torch.control.stein import solve_stein
from bcr_torch.errors import InputError, SolverError  # noqa: E402
from bcr_torch.running.simulate import simulate
from bcr_torch.storage.trace import Trace
from bcr_torch.systems.nonlinear import NonlinearPlant
from bcr_torch.systems.plants import (
    LinearGaussianPlant,
    massless_particle,
    point_mass,
    random_plants,
)
from bcr_torch.systems.tasks import LQTask

__all__ = [
    "DareSolution",
    "DareStatus",
    "InputError",
    "LQTask",
    "LinearGaussianPlant",
    "NonlinearPlant",
    "SolverError",
    "Trace",
    "load_runs",
    "lqr_gain",
    "massless_particle",
    "point_mass",
    "random_plants",
    "solve_dare",
    "simulate",
    "solve_stein",
]
