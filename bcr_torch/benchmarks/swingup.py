"""``bcr bench swingup``: the ``pendulum-swingup`` experiment against the issue's targets.

Every learner plans with the experiment's one set of MPPI settings against a different
model: the true parameters (``oracle``), the posterior's point estimate (``ce``), one
posterior draw per step (``bcr``) or the mean cost over ``mpc.draws`` draws (``bayes-mpc``);
``energy-oracle`` is the energy-pumping swing-up with a saturated LQR catch on the true
parameters (:mod:`bcr_torch.controllers.energy`), the strongest true-parameter reference.
Same task, same plant noise (common random numbers), one torch and one BLAS thread. Printed
per controller: success over all runs and over the runs the strongest reference solves
(``on solved``), each with its Wilson 95% interval, median time to success, mean and median
total cost, mean cost over the MPPI oracle's on the runs both solve (paired), and
milliseconds per closed-loop step for all runs; then each target, met or missed, with its
measurement.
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
LEARNERS = ("ce", "bcr", "bayes-mpc")
# The targets: energy-oracle up on >= 97% of the runs; ce, bcr and bayes-mpc up on
# >= 95% of the runs the strongest reference solves, at a mean cost <= 1.2x the MPPI
# oracle's (on the runs both solve); <= 50 ms per closed-loop step for 100 runs on one core.
REFERENCE_TARGET, SUCCESS_TARGET, COST_TARGET, MS_TARGET = 0.97, 0.95, 1.2, 50.0


def compare(experiment: str, runs: int) -> dict[str, dict]:
    """The summary of ``bcr run EXPERIMENT --runs RUNS`` (every controller of the
    experiment, its own [mpc] settings), without an output folder."""
    cfg = load_config(experiment, [f"runs={runs}"])
    return run_experiment(cfg, None, quiet=True, threads=None)["controllers"]


def _interval(pair) -> str:
    return f"[{pair[0]:.2f}, {pair[1]:.2f}]"


def target_lines(summary: dict[str, dict]) -> list[str]:
    """One line per target of the issue: the measurement, its interval, met or NOT met."""
    lines = []
    if "energy-oracle" in summary:
        s = summary["energy-oracle"]
        ok = s["success_rate"] >= REFERENCE_TARGET
        lines.append(f"  energy-oracle success {s['success_rate']:.2f} "
                     f"{_interval(s['success_ci'])} of all runs (>= {REFERENCE_TARGET}): "
                     f"{'met' if ok else 'NOT met'}")
    for key in LEARNERS:
        if key not in summary:
            continue
        s = summary[key]
        rate, ratio = s.get("success_on_solved"), s.get("cost_over_oracle")
        if rate is None or ratio is None:
            lines.append(f"  {key:<13} no reference ran: target not measured")
            continue
        ok = rate >= SUCCESS_TARGET and ratio <= COST_TARGET
        lines.append(f"  {key:<13} success on solved {rate:.2f} "
                     f"{_interval(s['success_on_solved_ci'])} of {s['solved_runs']} "
                     f"(>= {SUCCESS_TARGET}), cost over {s['cost_reference']} {ratio:.3f} "
                     f"{_interval(s['cost_over_oracle_ci'])} on {s['cost_compared_runs']} runs "
                     f"(<= {COST_TARGET}): {'met' if ok else 'NOT met'}")
    return lines


def main(quick: bool = False) -> None:
    runs = QUICK_RUNS if quick else RUNS
    with intra_op_threads(1), pinned_threads() as threads:  # one torch and BLAS thread
        cfg = load_config(EXPERIMENT, [f"runs={runs}"])
        print(f"{EXPERIMENT}, {runs} runs, seed {cfg.seed}; {threads}")
        print(f"MPPI: {cfg.mpc}; posterior: {cfg.posterior.backend}")
        summary = compare(EXPERIMENT, runs)
    print(format_summary(summary))
    print("\ntargets")
    for line in target_lines(summary):
        print(line)
    strongest = next((s.get("solved_by") for s in summary.values()), None)
    if strongest is not None and any("cost_over_reference" in summary[key]
                                     for key in LEARNERS if key in summary):
        print(f"  (not a target) mean cost over {strongest}'s on the runs both solve:")
        for key in (*LEARNERS, "oracle"):
            s = summary.get(key, {})
            if "cost_over_reference" in s:
                print(f"    {key:<10} {s['cost_over_reference']:.3f} "
                      f"{_interval(s['cost_over_reference_ci'])} on "
                      f"{s['cost_reference_runs']} runs")
    theta = build_swingup_task(cfg).plant.theta  # (m, l, b) per run
    weight = (theta[:, 0] * GRAVITY * theta[:, 1]).numpy()  # m g l: torque to hold it level
    print(f"  m g l over the runs: {weight.min():.1f} to {weight.max():.1f} (torque limit "
          f"{cfg.plant.u_max:g})")
    references = [key for key in ("energy-oracle", "oracle") if key in summary]
    for key in references:
        failed = sorted(summary[key]["failed_runs"])
        values = ", ".join(f"{weight[i]:.1f}" for i in failed) or "none"
        print(f"  {key} fails {len(failed)} runs; their m g l: {values}")
    if references:
        unsolved = set.intersection(*(set(summary[key]["failed_runs"]) for key in references))
        print(f"  runs no reference solves within the limit: {sorted(unsolved) or 'none'}")
        print("  of each learner's failures, those no reference solves:")
        for key in LEARNERS:
            if key in summary:
                failed = set(summary[key]["failed_runs"])
                print(f"    {key:<10} {len(failed & unsolved)} of {len(failed)}")
    planners = [key for key in ("oracle", "ce", "bcr") if key in summary]
    if planners:
        worst = max(summary[key]["ms_per_step"] for key in planners)
        print(f"  single-model MPC: {worst:.1f} ms per closed-loop step for {runs} runs (<= "
              f"{MS_TARGET:g} ms at 100 runs: {'met' if worst <= MS_TARGET else 'NOT met'})")
    if quick:
        print(f"(--quick: {runs} runs, not the targets' size)")
