"""The closed loop against an independent numpy/scipy implementation of the same algorithm.

The reference is the textbook code one would write by hand: per run, scipy's
``solve_discrete_are``, a Kalman update built from the dense ``H = kron(I_n, z^T)`` with
``K = P H^T S^-1`` and ``P - K S K^T``, and the Robbins-Monro drift. It draws its random
numbers from the library's generators in the library's order (common random numbers), so
the traces must agree to round-off.

Why priming: unprimed BCR on the point mass is chaotic in its first steps (posterior samples
from the wide prior give LQR gains that amplify a round-off difference about tenfold per
step: the library against itself with ``prior_std`` moved by one ulp differs by O(1) in the
gains after ~10 steps), so no two implementations agree there beyond a few steps. After
priming, the loop is well conditioned and round-off stays round-off; the unprimed loop is
compared over its first steps.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_controller, build_task
from bcr_torch.running.simulate import CONTROLLER_STREAM, PLANT_STREAM, PRIMING_STREAM, simulate


def _gain(F, G, Q, R):
    """LQR gain of one model by scipy, or None where scipy fails."""
    try:
        X = scipy.linalg.solve_discrete_are(F, G, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return None
    return np.linalg.solve(R + G.T @ X @ G, G.T @ X @ F)


def reference_loop(cfg, controller: str, steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Indirect CE or BCR on the point mass (Kalman, Robbins-Monro drift), run by run."""
    B, n, m = cfg.runs, 4, 2
    k, d = n + m, n * (n + m)
    dt, s = cfg.plant.dt, cfg.plant.noise_scale
    assert cfg.plant.noise_reading == "std" and cfg.task.start == "periphery"
    F = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1.0]])
    G = np.array([[0, 0], [dt / cfg.plant.mass, 0], [0, 0], [0, dt / cfg.plant.mass]])
    noise_cov = dt * np.diag([0, s, 0, s])
    evals, evecs = np.linalg.eigh(noise_cov)
    noise_factor = evecs * np.sqrt(np.clip(evals, 0, None))
    Q, R = np.array(cfg.cost.Q), np.array(cfg.cost.R)
    obs_cov = noise_cov + cfg.bcr.noise_floor * np.eye(n)
    post = cfg.posterior
    mean = np.full((B, d), float(post.prior_mean))
    cov = np.stack([post.prior_std**2 * np.eye(d)] * B)
    omega = np.stack([post.drift_std**2 * np.eye(d)] * B)

    plant_gen = torch.Generator().manual_seed(seed + PLANT_STREAM)
    ctrl_gen = torch.Generator().manual_seed(seed + CONTROLLER_STREAM)

    def randn(gen, *shape):
        return torch.randn(*shape, generator=gen, dtype=torch.float64).numpy()

    def starts():
        angle = 2 * np.pi * torch.rand(B, generator=plant_gen, dtype=torch.float64).numpy()
        x = np.zeros((B, n))
        x[:, 0] = cfg.task.start_radius * np.cos(angle)
        x[:, 2] = cfg.task.start_radius * np.sin(angle)
        return x

    def learn(b, x, u, x_next):
        P = cov[b] + omega[b]
        H = np.kron(np.eye(n), np.concatenate([x, u])[None, :])
        S = H @ P @ H.T + obs_cov
        K = np.linalg.solve(S, H @ P).T
        shift = K @ (x_next - H @ mean[b])
        mean[b] += shift
        new = P - K @ S @ K.T
        cov[b] = 0.5 * (new + new.T)
        omega[b] = (1 - post.alpha) * omega[b] + post.alpha * np.outer(shift, shift)

    x = starts()
    prime_gen = torch.Generator().manual_seed(seed + PRIMING_STREAM)
    scale = cfg.task.prime_cost_scale
    prime_gain = _gain(F, G, scale * np.eye(n), np.eye(m))
    for _ in range(cfg.task.prime_steps):
        excitation, z, _ = randn(prime_gen, B, m), randn(prime_gen, B, n), randn(prime_gen, B)
        for b in range(B):
            u = -prime_gain @ x[b] + cfg.task.prime_excitation * excitation[b]
            x_next = F @ x[b] + G @ u + noise_factor @ z[b]
            learn(b, x[b], u, x_next)
            x[b] = x_next

    gain = np.zeros((B, m, n))
    out = {key: np.zeros((steps, B)) for key in ("gain_first", "cost", "param_mean",
                                                   "param_std")}
    out["states"] = np.zeros((steps, B, n))
    failed = 0
    for t in range(steps):
        if controller == "ce":
            for b in range(B):
                fg = mean[b].reshape(n, k)
                new = _gain(fg[:, :n], fg[:, n:], Q, R)
                if new is not None:
                    gain[b] = new
                else:
                    failed += 1
        else:  # every draw covers all runs; failing runs redraw, up to max_resamples times
            todo = list(range(B))
            for _ in range(1 + cfg.bcr.max_resamples):
                if not todo:
                    break
                eps = randn(ctrl_gen, B, d)
                for b in list(todo):
                    fg = (mean[b] + np.linalg.cholesky(cov[b]) @ eps[b]).reshape(n, k)
                    new = _gain(fg[:, :n], fg[:, n:], Q, R)
                    if new is not None:
                        gain[b] = new
                        todo.remove(b)
            failed += len(todo)
        z, _ = randn(plant_gen, B, n), randn(plant_gen, B)
        fresh = None
        for b in range(B):
            u = -gain[b] @ x[b]
            x_next = F @ x[b] + G @ u + noise_factor @ z[b]
            out["cost"][t, b] = x[b] @ Q @ x[b] + u @ R @ u
            out["states"][t, b] = x[b]
            learn(b, x[b], u, x_next)
            x[b] = x_next
        fresh = starts()
        restart = np.linalg.norm(x, axis=-1) > cfg.task.reset_bound
        if (t + 1) % cfg.task.trial_length == 0:
            restart[:] = True
        x[restart] = fresh[restart]
        out["gain_first"][t] = gain[:, 0, 0]
        out["param_mean"][t] = mean[:, 0]
        out["param_std"][t] = np.sqrt(cov[:, 0, 0])
    out["failed"] = np.array(failed)
    return out


def _compare(trace, ref, steps, rtol):
    for key in ("gain_first", "cost", "param_mean", "param_std", "states"):
        ours = getattr(trace, key)[:steps].numpy()
        theirs = ref[key][:steps]
        scale = np.abs(theirs).max(axis=0, keepdims=True) + 1e-300
        worst = float((np.abs(ours - theirs) / scale).max())
        assert worst <= rtol, f"{key}: relative difference {worst:.2e} > {rtol:.0e}"


@pytest.mark.parametrize("controller", ["bcr", "ce"])
def test_primed_closed_loop_matches_numpy_reference(controller):
    """5 runs x 200 steps after 200 priming steps: the whole trace to round-off."""
    cfg = load_config("pointmass", ["runs=5", "steps=200", "task.prime_steps=200"])
    trace = simulate(build_task(cfg), build_controller(controller, cfg), 200, seed=0,
                     progress=False, expected_cost=False)
    ref = reference_loop(cfg, controller, 200)
    assert int(trace.failed_solves[-1]) == int(ref["failed"]) == 0
    _compare(trace, ref, 200, rtol=1e-8)  # measured: 1e-9 at worst


@pytest.mark.parametrize(("controller", "steps"), [("bcr", 8), ("ce", 100)])
def test_unprimed_closed_loop_matches_numpy_reference_early(controller, steps):
    """The paper's unprimed loop: BCR's first steps (later, chaos: see above); CE, whose
    gain never leaves zero under the paper's prior, over 100 steps."""
    cfg = load_config("pointmass", ["runs=5", f"steps={steps}"])
    trace = simulate(build_task(cfg), build_controller(controller, cfg), steps, seed=0,
                     progress=False, expected_cost=False)
    ref = reference_loop(cfg, controller, steps)
    _compare(trace, ref, steps, rtol=1e-8)  # measured: 6e-11 at worst
