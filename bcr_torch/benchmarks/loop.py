"""``bcr bench loop``: closed-loop BCR throughput, batched library vs a one-run-at-a-time loop.

Both sides do the same work per run and step on the point mass (Table 1 settings): sample w
from the Gaussian posterior (a Cholesky factor of its covariance), solve the Riccati equation
of the sampled (F, G) and keep the gain only if it stabilises the sampled model (redrawing a
failing sample up to ``max_resamples`` times, else keeping the previous gain), act, step the
plant, record the gain error and the cost, update the posterior with the same exact Kalman
step (whitened downdate ``P - W^T W``, symmetrised) under the Robbins-Monro drift, and restart
trials. The library runs 100 runs in one batch; the baseline is the straightforward
numpy/scipy code a researcher would write for one run (``scipy.linalg.solve_discrete_are``),
looped over runs. Common random numbers: the baseline consumes the library's own random
numbers (starts, plant noise, posterior draws) for the runs it times. numpy/scipy BLAS threads
are pinned to torch's thread count; both are printed. Timing ratios come from one process.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg
import torch

from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_controller, build_task
from bcr_torch.running.simulate import CONTROLLER_STREAM, PLANT_STREAM, simulate

TARGET = 100.0  # issue 12: the batched loop >= 100x the numpy/scipy loop, 100 runs


def library_random_numbers(runs: int, steps: int, n: int, d: int, seed: int) -> dict:
    """The random numbers the library's loop draws, in its order (for common random numbers).

    Returns numpy arrays: ``angle`` `(steps + 1, runs)` start angles (row 0: the first start,
    row t + 1: the fresh start drawn at step t), ``noise`` `(steps, runs, n)` standard normals
    of the plant noise, ``draw`` `(steps, runs, d)` the posterior sample's standard normals
    (the first draw of each step).
    """
    plant = torch.Generator().manual_seed(seed + PLANT_STREAM)
    ctrl = torch.Generator().manual_seed(seed + CONTROLLER_STREAM)
    f64 = torch.float64
    angle = [2 * np.pi * torch.rand(runs, generator=plant, dtype=f64).numpy()]
    noise, draw = [], []
    for _ in range(steps):
        draw.append(torch.randn(runs, d, generator=ctrl, dtype=f64).numpy())
        noise.append(torch.randn(runs, n, generator=plant, dtype=f64).numpy())
        torch.randn(runs, generator=plant, dtype=f64)  # the cost noise (unused here)
        angle.append(2 * np.pi * torch.rand(runs, generator=plant, dtype=f64).numpy())
    return {"angle": np.stack(angle), "noise": np.stack(noise), "draw": np.stack(draw)}


def baseline_run(cfg, numbers: dict, run: int, steps: int) -> tuple[float, np.ndarray]:
    """One run of indirect BCR in plain numpy/scipy on the library's random numbers.

    Returns the seconds spent and the gain error per step `(steps,)`.
    """
    rng = np.random.default_rng(run)  # redraws only (the library's come from its stream)
    dt, n, m = cfg.plant.dt, 4, 2
    k, d = n + m, n * (n + m)
    F = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1.0]])
    G = np.array([[0, 0], [dt, 0], [0, 0], [0, dt]]) / cfg.plant.mass
    scale = dt if cfg.plant.noise_reading == "std" else np.sqrt(dt)
    noise_cov = scale * cfg.plant.noise_scale * np.diag([0, 1.0, 0, 1.0])
    evals, evecs = np.linalg.eigh(noise_cov)
    noise_factor = evecs * np.sqrt(np.clip(evals, 0, None))
    Q, R = np.array(cfg.cost.Q), np.array(cfg.cost.R)
    X = scipy.linalg.solve_discrete_are(F, G, Q, R)
    optimal = np.linalg.solve(R + G.T @ X @ G, G.T @ X @ F)
    obs_cov = noise_cov + cfg.bcr.noise_floor * np.eye(n)
    mean = np.full(d, float(cfg.posterior.prior_mean))
    cov = cfg.posterior.prior_std**2 * np.eye(d)
    omega = cfg.posterior.drift_std**2 * np.eye(d)
    alpha, radius = cfg.posterior.alpha, cfg.task.start_radius
    angle, noise, draw = numbers["angle"][:, run], numbers["noise"][:, run], numbers["draw"][:, run]

    def start(a):
        return np.array([radius * np.cos(a), 0.0, radius * np.sin(a), 0.0])

    def stabilising_gain(w):
        fg = w.reshape(n, k)
        A, B = fg[:, :n], fg[:, n:]
        try:
            X = scipy.linalg.solve_discrete_are(A, B, Q, R)
        except (np.linalg.LinAlgError, ValueError):
            return None
        K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
        if not (np.isfinite(K).all() and np.abs(np.linalg.eigvals(A - B @ K)).max() < 1):
            return None
        return K

    x = start(angle[0])
    gain = np.zeros((m, n))
    gain_error, cost = np.zeros(steps), np.zeros(steps)
    begin = time.perf_counter()
    for t in range(steps):
        tril = np.linalg.cholesky(cov)
        new = stabilising_gain(mean + tril @ draw[t])
        for _ in range(cfg.bcr.max_resamples):
            if new is not None:
                break
            new = stabilising_gain(mean + tril @ rng.standard_normal(d))
        if new is not None:
            gain = new
        u = -gain @ x
        x_next = F @ x + G @ u + noise_factor @ noise[t]
        gain_error[t] = np.abs(gain - optimal).mean()
        cost[t] = x @ Q @ x + u @ R @ u
        # Kalman step on w, as the library does it: predict with the drift, then the
        # whitened downdate with H = kron(I_n, z^T).
        P = cov + omega
        H = np.kron(np.eye(n), np.concatenate([x, u])[None, :])
        HP = H @ P
        L = np.linalg.cholesky(HP @ H.T + obs_cov)
        W = scipy.linalg.solve_triangular(L, HP, lower=True)
        white_nu = scipy.linalg.solve_triangular(L, x_next - H @ mean, lower=True)
        shift = W.T @ white_nu
        mean = mean + shift
        cov = P - W.T @ W
        cov = 0.5 * (cov + cov.T)
        omega = (1 - alpha) * omega + alpha * np.outer(shift, shift)
        restart = np.linalg.norm(x_next) > cfg.task.reset_bound
        x = start(angle[t + 1]) if restart or (t + 1) % cfg.task.trial_length == 0 else x_next
    return time.perf_counter() - begin, gain_error


def main(quick: bool = False) -> None:
    from bcr_torch.benchmarks.timing import pinned_threads

    with pinned_threads() as threads:
        _main(quick, threads)


def _main(quick: bool, threads: str) -> None:
    runs, steps = 100, (100 if quick else 300)
    base_runs = 2 if quick else 5
    rounds = 2 if quick else 3
    cfg = load_config("pointmass", [f"runs={runs}", f"steps={steps}"])
    task = build_task(cfg)

    controller = None

    def library():
        nonlocal controller
        # The numpy loop does not price the executed gains (J(L_t)): neither does this side.
        controller = build_controller("bcr", cfg)
        start = time.perf_counter()
        trace = simulate(task, controller, steps, seed=0, expected_cost=False,
                         progress=False, threads=None)
        return time.perf_counter() - start, trace

    simulate(task, build_controller("bcr", cfg), 20, seed=0, expected_cost=False,
             progress=False, threads=None)  # warm up
    numbers = library_random_numbers(runs, steps, 4, 24, seed=0)
    # Both sides are timed in interleaved rounds and each keeps its best round (per baseline
    # run): the minimum is the estimate least disturbed by other load on a shared machine,
    # and interleaving exposes both sides to the same periods of load.
    ours, base, errors = float("inf"), [float("inf")] * base_runs, [None] * base_runs
    for _ in range(rounds):
        seconds, trace = library()
        ours = min(ours, seconds)
        for run in range(base_runs):
            seconds, errors[run] = baseline_run(cfg, numbers, run, steps)
            base[run] = min(base[run], seconds)
    base = sum(base)
    agree = 0
    for run in range(base_runs):
        # Same random numbers, same algorithm: the two agree until the early, chaotic steps
        # of BCR amplify round-off (see tests/bcr_torch/running/test_loop_reference.py).
        close = np.isclose(errors[run], trace.gain_error[:, run].numpy(), rtol=1e-6)
        agree += int(np.argmin(close)) if not close.all() else steps
    ours_rate = runs * steps / ours
    base_rate = base_runs * steps / base
    speedup = ours_rate / base_rate
    print(f"indirect BCR on the point mass (Kalman, Robbins-Monro drift), float64, {threads}; "
          f"best of {rounds} interleaved rounds per side")
    print(f"{'implementation':<44} {'run-steps/s':>12} {'ms per step':>12}")
    print(f"{'bcr_torch, ' + str(runs) + ' runs in one batch':<44} {ours_rate:>12.0f} "
          f"{1e3 * ours / steps:>12.2f}")
    print(f"{'numpy/scipy loop, one run at a time':<44} {base_rate:>12.0f} "
          f"{1e3 * base / (base_runs * steps):>12.3f}")
    print(f"common random numbers: the {base_runs} timed baseline runs follow the library's "
          f"gain error for {agree / base_runs:.0f} of {steps} steps on average (rtol 1e-6)")
    print(f"speed-up: {speedup:.1f}x   target: >= {TARGET:.0f}x   "
          f"met: {'yes' if speedup >= TARGET else 'NO'}")
    floor = compute_floor(controller, task)
    total = sum(floor.values())
    parts = ", ".join(f"{name} {1e3 * seconds:.3f}" for name, seconds in floor.items())
    print(f"compiled work alone, ms per step: {1e3 * total:.3f} ({parts}); with nothing else "
          f"the speed-up would be at most {runs * base / (base_runs * steps) / total:.0f}x")


def compute_floor(controller, task) -> dict[str, float]:
    """Seconds per step of the loop's irreducible numerical work for its B runs, each timed
    alone (best of rounds) on the controller's final posterior, through the same backends as
    the loop (compiled where available): the posterior draw (its normals, factor and sample),
    the Riccati solves of the sampled models, the Kalman step with the drift update, and the
    step's other random numbers (plant noise, cost noise, fresh starts). What the loop spends
    beyond their sum is dispatch and bookkeeping."""
    from bcr_torch.benchmarks.timing import best_time
    from bcr_torch.control.riccati import solve_dare_trusted
    from bcr_torch.systems.observation_models import unpack_dynamics

    f, B, n, m = controller.filter, task.num_runs, task.state_dim, task.control_dim
    gen, f64 = torch.Generator().manual_seed(1), torch.float64
    dynamics = [t.contiguous() for t in unpack_dynamics(f.sample(gen), n, m)]
    context = torch.randn(B, n + m, generator=gen, dtype=f64)
    observation = torch.randn(B, n, generator=gen, dtype=f64)
    drift_cov = f.drift.covariance(f._state)

    def randoms():
        torch.randn(B, n, generator=gen, dtype=f64)
        torch.randn(B, generator=gen, dtype=f64)
        torch.rand(B, generator=gen, dtype=f64)

    def kalman():  # the filter's step and its drift update, fused or not
        new_state, shift, *_ = f._step(f._state, observation, context, drift_cov)
        if "drift_cov" not in new_state:
            f.drift.adapt(f._state, shift)

    with torch.no_grad():
        return {
            "posterior draw": best_time(lambda: f.sample(gen)),
            "Riccati": best_time(lambda: solve_dare_trusted(*dynamics, task.Q, task.R,
                                                            max_iter=50)),
            "Kalman": best_time(kalman),
            "random numbers": best_time(randoms),
        }
