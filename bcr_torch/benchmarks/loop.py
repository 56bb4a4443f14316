"""``bcr bench loop``: closed-loop BCR throughput, batched library vs a one-run-at-a-time loop.

Both sides do the same work per run and step on the point mass (Table 1 settings): sample w
from the Gaussian posterior, solve the Riccati equation of the sampled (F, G), act, step the
plant, and update the posterior with an exact Kalman step under Robbins-Monro drift. The
library runs 100 runs in one batch; the baseline is the straightforward numpy/scipy code a
researcher would write for one run, looped over runs.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg
import torch

from bcr_torch.config import load_config
from bcr_torch.experiment import build_controller, build_task
from bcr_torch.simulate import simulate


def baseline_run(steps: int, seed: int, cfg) -> float:
    """One run of indirect BCR in plain numpy/scipy; returns seconds spent."""
    rng = np.random.default_rng(seed)
    dt, n, m = cfg.plant.dt, 4, 2
    F = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1.0]])
    G = np.array([[0, 0], [dt, 0], [0, 0], [0, dt]])
    noise_cov = np.sqrt(dt) * np.diag([0, 0.25, 0, 0.25])
    noise_sd = np.sqrt(np.diag(noise_cov))
    Q, R = np.array(cfg.cost.Q), np.array(cfg.cost.R)
    obs_cov = noise_cov + cfg.bcr.noise_floor * np.eye(n)
    d = n * (n + m)
    mean = np.zeros(d)
    cov = cfg.posterior.prior_std**2 * np.eye(d)
    omega = cfg.posterior.drift_std**2 * np.eye(d)
    alpha = cfg.posterior.alpha
    x = np.array([cfg.task.start_radius, 0, 0, 0])
    gain = np.zeros((m, n))
    start = time.perf_counter()
    for t in range(steps):
        w = mean + np.linalg.cholesky(cov + 1e-12 * np.eye(d)) @ rng.standard_normal(d)
        fg = w.reshape(n, n + m)
        try:
            X = scipy.linalg.solve_discrete_are(fg[:, :n], fg[:, n:], Q, R)
            gain = np.linalg.solve(R + fg[:, n:].T @ X @ fg[:, n:], fg[:, n:].T @ X @ fg[:, :n])
        except (np.linalg.LinAlgError, ValueError):
            pass  # keep the previous gain
        u = -gain @ x
        x_next = F @ x + G @ u + noise_sd * rng.standard_normal(n)
        # Kalman step on w: predict with drift, correct with x_next = H w + noise.
        cov = cov + omega
        H = np.kron(np.eye(n), np.concatenate([x, u])[None, :])
        S = H @ cov @ H.T + obs_cov
        K = np.linalg.solve(S, H @ cov).T
        shift = K @ (x_next - H @ mean)
        mean = mean + shift
        IKH = np.eye(d) - K @ H
        cov = IKH @ cov @ IKH.T + K @ obs_cov @ K.T
        omega = (1 - alpha) * omega + alpha * np.outer(shift, shift)
        x = x_next if (t + 1) % cfg.task.trial_length else np.array([cfg.task.start_radius,
                                                                      0, 0, 0])
    return time.perf_counter() - start


def main(quick: bool = False) -> None:
    runs, steps = 100, (100 if quick else 300)
    base_runs, base_steps = (2, 100) if quick else (5, 300)
    cfg = load_config("pointmass", [f"runs={runs}", f"steps={steps}"])
    task = build_task(cfg)
    # The numpy loop does not price the executed gains: neither does this side.
    simulate(task, build_controller("bcr", cfg), 20, seed=0, expected_cost=False,
             progress=False, threads=None)  # warm up
    start = time.perf_counter()
    simulate(task, build_controller("bcr", cfg), steps, seed=0, expected_cost=False,
             progress=False, threads=None)
    ours = time.perf_counter() - start
    base = sum(baseline_run(base_steps, seed, cfg) for seed in range(base_runs))
    ours_rate = runs * steps / ours
    base_rate = base_runs * base_steps / base
    print(f"indirect BCR on the point mass (Kalman, Robbins-Monro drift), float64, "
          f"torch threads={torch.get_num_threads()}")
    print(f"{'implementation':<44} {'run-steps/s':>12} {'ms per step':>12}")
    print(f"{'bcr_torch, ' + str(runs) + ' runs in one batch':<44} {ours_rate:>12.0f} "
          f"{1e3 * ours / steps:>12.2f}")
    print(f"{'numpy/scipy loop, one run at a time':<44} {base_rate:>12.0f} "
          f"{1e3 * base / (base_runs * base_steps):>12.3f}")
    print(f"speed-up: {ours_rate / base_rate:.1f}x")
