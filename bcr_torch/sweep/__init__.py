"""Sweeps: many configs x seeds of one experiment, on all local cores or on a Ray cluster.

    plan = plan_sweep("pointmass", [parse_grid("posterior.alpha=0.01,0.05")],
                      seeds=parse_seeds("0-9"), fixed=["runs=20", "steps=1000"])
    report = run_sweep(plan, "results/alpha", LocalEngine(workers=2))

A cell is one (grid values, seed) pair run exactly as ``bcr run`` runs it, into
``DIR/cells/<id>/``; ``DIR/sweep.csv`` and ``DIR/summary.json`` aggregate the cells
(``docs/sweeps.md``).
"""

from bcr_torch.support.lazy import lazy_exports

# Imported on first use: `bcr --help` and `bcr list` register the subcommand without loading
# the engines or numpy.
_EXPORTS = {
    "aggregate": "bcr_torch.sweep.aggregation",
    "seed_stats": "bcr_torch.sweep.aggregation",
    "CellOutcome": "bcr_torch.sweep.cell",
    "CellTask": "bcr_torch.sweep.cell",
    "run_cell": "bcr_torch.sweep.cell",
    "SweepReport": "bcr_torch.sweep.driver",
    "run_sweep": "bcr_torch.sweep.driver",
    "LocalEngine": "bcr_torch.sweep.engines",
    "RayEngine": "bcr_torch.sweep.engines",
    "Cell": "bcr_torch.sweep.grid",
    "GridAxis": "bcr_torch.sweep.grid",
    "SweepError": "bcr_torch.sweep.grid",
    "SweepPlan": "bcr_torch.sweep.grid",
    "parse_grid": "bcr_torch.sweep.grid",
    "parse_seeds": "bcr_torch.sweep.grid",
    "plan_sweep": "bcr_torch.sweep.grid",
}

__all__ = [
    "Cell",
    "CellOutcome",
    "CellTask",
    "GridAxis",
    "LocalEngine",
    "RayEngine",
    "SweepError",
    "SweepPlan",
    "SweepReport",
    "aggregate",
    "parse_grid",
    "parse_seeds",
    "plan_sweep",
    "run_cell",
    "run_sweep",
    "seed_stats",
]

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
