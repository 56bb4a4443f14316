"""``bcr bench lqg``: output feedback (adaptive LQG), issue 37's measurements.

1. J* of every output-feedback system from the library's two batched DAREs against scipy's
   (``scipy.linalg.solve_discrete_are`` for the control and the filter equations).
2. The RBPF's update time for 100 runs x 1000 particles (an update without resampling, and
   one resample-move at t = 50 outputs: a Kalman pass over the history per MH step).
3. The closed loop on ``laplacian-partial`` (the Laplacian seeing nodes 1 and 2 through
   V = I), unprimed, from x = 0: the oracle (the true model's LQG controller), CE, TS and BCR
   on the RBPF posterior (prior N(0, I) over vec([F G]), 1000 particles), all on the same
   plant and output noise; regret against the oracle per run, ``sum_t (c_t - c_t of the
   oracle)``, mean +- s.e. and median with its bootstrap 95% interval. ``--quick``: 8 runs x
   150 steps, 300 particles; else 50 runs x 1000 steps.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg
import torch


def _system_task(name: str, runs: int):
    from bcr_torch.running.output_feedback import system_task

    return system_task(name, runs)


def _scipy_j_star(F, G, C, W, V, Q, R) -> float:
    X = scipy.linalg.solve_discrete_are(F, G, Q, R)
    K = np.linalg.solve(R + G.T @ X @ G, G.T @ X @ F)
    P = scipy.linalg.solve_discrete_are(F.T, C.T, W, V)
    L = P @ C.T @ np.linalg.inv(C @ P @ C.T + V)
    return float(np.trace(X @ W) + np.trace(K.T @ (R + G.T @ X @ G) @ K @ (P - L @ C @ P)))


def references() -> None:
    from bcr_torch.running.output_feedback import lqg_reference
    from bcr_torch.systems.catalogue import output_feedback_systems

    print("J* (output feedback) from the library's batched DAREs against scipy's:")
    for name in output_feedback_systems():
        task = _system_task(name, 1)
        mine = float(lqg_reference(task).cost[0])
        plant = task.plant
        ref = _scipy_j_star(*(a.numpy() for a in (plant.F, plant.G, plant.C, plant.noise_cov,
                                                   plant.obs_noise_cov, task.Q, task.R)))
        print(f"  {name:<18} J* = {mine:.12g}  scipy {ref:.12g}  |difference| "
              f"{abs(mine - ref):.2e} (relative {abs(mine - ref) / abs(ref):.1e}; target 1e-10)")


def update_time(quick: bool) -> None:
    from bcr_torch.inference.rbpf import RaoBlackwellizedParticleFilter

    runs, particles = (20, 300) if quick else (100, 1000)
    task = _system_task("laplacian-partial", runs)
    plant = task.plant
    n, m = plant.state_dim, plant.control_dim
    d = n * (n + m)
    rbpf = RaoBlackwellizedParticleFilter(n, m, plant.C, plant.noise_cov, plant.obs_noise_cov,
                                          torch.zeros(d), torch.eye(d), runs=runs,
                                          num_particles=particles, seed=0)
    gen = torch.Generator().manual_seed(0)
    rbpf.ess_threshold = 0.0  # plain updates first: no resampling
    u = None
    for _ in range(50):
        y = torch.randn(runs, plant.output_dim, generator=gen, dtype=torch.float64)
        rbpf.update(y, u)
        u = torch.randn(runs, m, generator=gen, dtype=torch.float64)
    y = torch.randn(runs, plant.output_dim, generator=gen, dtype=torch.float64)
    start = time.perf_counter()
    for _ in range(5):
        saved = (rbpf.theta, rbpf.log_weights, rbpf.log_lik, rbpf.state, list(rbpf.history))
        rbpf.update(y, u)
        rbpf.theta, rbpf.log_weights, rbpf.log_lik, rbpf.state, rbpf.history = saved
    plain = (time.perf_counter() - start) / 5
    start = time.perf_counter()
    rbpf._resample_move(torch.ones(runs, dtype=torch.bool))
    move = time.perf_counter() - start
    print(f"RBPF, {runs} runs x {particles} particles (d = {d}): an update {1e3 * plain:.1f} "
          f"ms; a resample-move at t = 50 ({2 * rbpf.mh_sweeps} Kalman passes over the "
          f"history) {1e3 * move:.0f} ms")


def closed_loop(quick: bool) -> dict:
    from bcr_torch.control.metrics import run_stats
    from bcr_torch.controllers.output_feedback import (
        OutputBayesianControlRule,
        OutputCertaintyEquivalent,
        OutputThompsonSampling,
    )
    from bcr_torch.running.output_feedback import OracleLQG, simulate_output_feedback

    runs, steps, particles = (8, 150, 300) if quick else (50, 1000, 1000)
    task = _system_task("laplacian-partial", runs)
    controllers = {"oracle": OracleLQG(), "ce": OutputCertaintyEquivalent(particles),
                   "ts": OutputThompsonSampling(particles),
                   "bcr": OutputBayesianControlRule(particles)}
    costs, seconds = {}, {}
    for key, controller in controllers.items():
        start = time.perf_counter()
        trace = simulate_output_feedback(task, controller, steps, seed=0, stream=key)
        seconds[key] = time.perf_counter() - start
        costs[key] = trace.cost.numpy()
    print(f"closed loop on laplacian-partial, {runs} runs x {steps} steps, unprimed from x = "
          f"0, {particles} particles; regret against the oracle on the same noise:")
    for key in ("ce", "ts", "bcr"):
        stats = run_stats((costs[key] - costs["oracle"]).sum(0))
        low, high = stats["median_ci95"]
        print(f"  {key:<4} mean {stats['mean']:10.1f} +- {stats['sem']:8.1f}  median "
              f"{stats['median']:10.1f} [{low:.1f}, {high:.1f}]  runs {stats['runs']} of "
              f"{runs}  {seconds[key]:6.1f} s")
    print(f"  oracle: mean cost per step {costs['oracle'].mean():.4f} (J* "
          f"{float(_reference_cost(task)):.4f})")
    return costs


def _reference_cost(task):
    from bcr_torch.running.output_feedback import lqg_reference

    return lqg_reference(task).cost[0]


def main(quick: bool = False) -> None:
    from bcr_torch.running.runtime import intra_op_threads, thread_counts

    with intra_op_threads(1, blas=True):
        print(f"bcr bench lqg ({thread_counts()})")
        references()
        update_time(quick)
        closed_loop(quick)
