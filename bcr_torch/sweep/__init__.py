"""Sweeps: many configs x seeds of one experiment, on all local cores or on a Ray cluster.

    plan = plan_sweep("pointmass", [parse_grid("posterior.alpha=0.01,0.05")],
                      seeds=parse_seeds("0-9"), fixed=["runs=20", "steps=1000"])
    report = run_sweep(plan, "results/alpha", LocalEngine(workers=2))

A cell is one (grid values, seed) pair run exactly as ``bcr run`` runs it, into
``DIR/cells/<id>/``; ``DIR/sweep.csv`` and ``DIR/summary.json`` aggregate the cells
(``docs/sweeps.md``).
"""

from bcr_torch.sweep.aggregate import aggregate, seed_stats
from bcr_torch.sweep.cell import CellOutcome, CellTask, run_cell
from bcr_torch.sweep.driver import SweepReport, run_sweep
from bcr_torch.sweep.engines import LocalEngine, RayEngine
from bcr_torch.sweep.grid import (
    Cell,
    GridAxis,
    SweepError,
    SweepPlan,
    parse_grid,
    parse_seeds,
    plan_sweep,
)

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
