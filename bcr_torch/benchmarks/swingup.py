"""``bcr bench swingup``: pendulum swing-up under unknown (m, l, b), MPC on sampled models.

Every controller plans with the same MPPI settings (:class:`~bcr_torch.controllers.mpc.
MPPISettings` defaults) against a different model: the true parameters (``oracle``), the
posterior's point estimate (``ce``), one posterior draw per step (``bcr``) or the mean cost
over eight draws (``bayes-mpc``). The posterior is the ``pendulum`` experiment's (UKF over
``log theta``, prior around the nominal, no drift). Same task, same plant noise (common random
numbers), one torch and one BLAS thread. Printed per controller: success rate with its Wilson
95% interval, median time to success, mean and median total cost, mean cost over the
oracle's, and milliseconds per closed-loop step for all runs.
"""

from __future__ import annotations

import torch

from bcr_torch.benchmarks.timing import pinned_threads
from bcr_torch.controllers.mpc import MPC_MODES, MPPISettings, SampledModelMPC
from bcr_torch.running.config import load_config
from bcr_torch.running.swingup import simulate_swingup, summarise_swingup
from bcr_torch.systems.swingup import pendulum_swingup

RUNS, QUICK_RUNS = 100, 8
SEED = 0
# The targets: success >= 95% for ce, bcr and bayes-mpc, cost <= 1.2x the oracle's,
# <= 50 ms per closed-loop step for 100 runs on one core.
SUCCESS_TARGET, COST_TARGET, MS_TARGET = 0.95, 1.2, 50.0


def compare(runs: int, seed: int = SEED, modes=MPC_MODES, settings: MPPISettings | None = None,
            dt: float = 0.05) -> dict[str, dict]:
    """The summary of :func:`~bcr_torch.running.swingup.summarise_swingup` per mode."""
    task = pendulum_swingup(runs, seed, dt=dt)
    posterior = load_config("pendulum", []).posterior
    results = {mode: simulate_swingup(task, SampledModelMPC(mode, posterior, settings), seed)
               for mode in modes}
    return summarise_swingup(results, dt)


def main(quick: bool = False) -> None:
    runs = QUICK_RUNS if quick else RUNS
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with pinned_threads() as threads:
            print(f"pendulum swing-up, {runs} runs, seed {SEED}; {threads}")
            settings = MPPISettings()
            print(f"MPPI: {settings}")
            summary = compare(runs, settings=settings)
    finally:
        torch.set_num_threads(previous)
    print(f"{'controller':<10} {'success':>8} {'95% CI':>15} {'t_up med':>9} {'cost mean':>10}"
          f" {'cost med':>9} {'/oracle':>8} {'ms/step':>8}")
    for key, s in summary.items():
        low, high = s["success_ci"]
        print(f"{key:<10} {s['success_rate']:>8.2f} [{low:5.2f}, {high:5.2f}] "
              f"{s['time_to_success_median']:>8.2f}s {s['cost_mean']:>10.1f} "
              f"{s['cost_median']:>9.1f} {s.get('cost_over_oracle', float('nan')):>8.3f} "
              f"{s['ms_per_step']:>8.1f}")
    print("\ntargets")
    for key in ("ce", "bcr", "bayes-mpc"):
        s = summary[key]
        ok = s["success_rate"] >= SUCCESS_TARGET and s["cost_over_oracle"] <= COST_TARGET
        print(f"  {key:<10} success {s['success_rate']:.2f} (>= {SUCCESS_TARGET}), cost over "
              f"oracle {s['cost_over_oracle']:.3f} (<= {COST_TARGET}): "
              f"{'met' if ok else 'NOT met'}")
    worst = max(summary[key]["ms_per_step"] for key in ("oracle", "ce", "bcr"))
    print(f"  single-model MPC: {worst:.1f} ms per closed-loop step for {runs} runs (<= "
          f"{MS_TARGET:g} ms at 100 runs: {'met' if worst <= MS_TARGET else 'NOT met'})")
    if quick:
        print(f"(--quick: {runs} runs, not the targets' size)")
