"""bcr-torch: the Bayesian control rule for adaptive linear quadratic regulators.

The control side: plants, the batched differentiable Riccati solver, controllers, the
closed-loop simulator, metrics, the experiment runner, CLI and plots.
"""

# The inference backends and the experiment files sit in the checkout's top-level inference/ and
# experiments/ folders and install as bcr_torch.inference and bcr_torch.experiments through
# pyproject's package-dir mapping (an editable install maps them the same way): the package
# has one root, and nothing else of the checkout is importable through it.
from bcr_torch.support.lazy import lazy_exports

# The public names, imported on first use (PEP 562): `import bcr_torch` and the command line
# load only what they touch, not scipy.stats, Pyro and the rest behind every name at once.
_EXPORTS = {
    "load_runs": "bcr_torch.analysis.run_table",
    "DareSolution": "bcr_torch.control.riccati", "DareStatus": "bcr_torch.control.riccati",
    "lqr_gain": "bcr_torch.control.riccati", "solve_dare": "bcr_torch.control.riccati",
    "solve_stein": "bcr_torch.control.stein",
    "InputError": "bcr_torch.errors", "SolverError": "bcr_torch.errors",
    "simulate": "bcr_torch.running.simulate",
    "Trace": "bcr_torch.storage.trace",
    "NonlinearPlant": "bcr_torch.systems.nonlinear",
    "LinearGaussianPlant": "bcr_torch.systems.plants",
    "massless_particle": "bcr_torch.systems.plants", "point_mass": "bcr_torch.systems.plants",
    "random_plants": "bcr_torch.systems.plants",
    "LQTask": "bcr_torch.systems.tasks",
}
__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
