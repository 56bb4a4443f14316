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

from bcr_torch.inference._lazy import lazy_exports  # noqa: E402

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
