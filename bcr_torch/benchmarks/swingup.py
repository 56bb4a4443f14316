"""``bcr bench swingup``: the ``pendulum-swingup`` experiment against the issue's targets.

Every controller plans with the experiment's one set of MPPI settings against a different
model: the true parameters (``oracle``), the posterior's point estimate (``ce``), one
posterior draw per step (``bcr``) or the mean cost over ``mpc.draws`` draws (``bayes-mpc``).
Same task, same plant noise (common random numbers), one torch and one BLAS thread. Printed
per controller: success rate with its Wilson 95% interval, median time to success, mean and
median total cost, mean cost over the oracle's, and milliseconds per closed-loop step for
all runs.
"""

from __future__ import annotations

from bcr_torch.benchmarks.timing import pinned_threads
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import run_experiment
from bcr_torch.running.runtime import intra_op_threads
from bcr_torch.running.swingup import build_swingup_task, format_summary
from bcr_torch.systems.nonlinear import GRAVITY

EXPERIMENT = "pendulum-swingup"
RUNS, QUICK_RUNS = 100, 8
# The targets: success >= 95% for ce, bcr and bayes-mpc, cost <= 1.2x the oracle's,
# <= 50 ms per closed-loop step for 100 runs on one core.
SUCCESS_TARGET, COST_TARGET, MS_TARGET = 0.95, 1.2, 50.0


def compare(experiment: str, runs: int) -> dict[str, dict]:
    """The summary of ``bcr run EXPERIMENT --runs RUNS`` (every controller of the
    experiment, its own [mpc] settings), without an output folder."""
    cfg = load_config(experiment, [f"runs={runs}"])
    return run_experiment(cfg, None, quiet=True, threads=None)["controllers"]


def main(quick: bool = False) -> None:
    runs = QUICK_RUNS if quick else RUNS
    with intra_op_threads(1), pinned_threads() as threads:  # one torch and BLAS thread
        cfg = load_config(EXPERIMENT, [f"runs={runs}"])
        print(f"{EXPERIMENT}, {runs} runs, seed {cfg.seed}; {threads}")
        print(f"MPPI: {cfg.mpc}; posterior: {cfg.posterior.backend}")
        summary = compare(EXPERIMENT, runs)
    print(format_summary(summary))
    print("\ntargets")
    for key in ("ce", "bcr", "bayes-mpc"):
        s = summary[key]
        ok = s["success_rate"] >= SUCCESS_TARGET and s["cost_over_oracle"] <= COST_TARGET
        print(f"  {key:<10} success {s['success_rate']:.2f} (>= {SUCCESS_TARGET}), cost over "
              f"oracle {s['cost_over_oracle']:.3f} (<= {COST_TARGET}): "
              f"{'met' if ok else 'NOT met'}")
    theta = build_swingup_task(cfg).plant.theta  # (m, l, b) per run
    weight = (theta[:, 0] * GRAVITY * theta[:, 1]).numpy()  # m g l: torque to hold it level
    print(f"  m g l over the runs: {weight.min():.1f} to {weight.max():.1f} (torque limit "
          f"{cfg.plant.u_max:g})")
    if "oracle" in summary:
        hard = set(summary["oracle"]["failed_runs"])
        if hard:
            values = ", ".join(f"{weight[i]:.1f}" for i in sorted(hard))
            print(f"  m g l of the runs the oracle fails: {values}")
        print(f"  the oracle (the planner on the true parameters) fails {len(hard)} runs; of "
              "each learner's failures, those the oracle fails too:")
        for key in ("ce", "bcr", "bayes-mpc"):
            failed = set(summary[key]["failed_runs"])
            print(f"    {key:<10} {len(failed & hard)} of {len(failed)}")
    worst = max(summary[key]["ms_per_step"] for key in ("oracle", "ce", "bcr"))
    print(f"  single-model MPC: {worst:.1f} ms per closed-loop step for {runs} runs (<= "
          f"{MS_TARGET:g} ms at 100 runs: {'met' if worst <= MS_TARGET else 'NOT met'})")
    if quick:
        print(f"(--quick: {runs} runs, not the targets' size)")
