"""The closed loop by hand in numpy/scipy: the one reference the library's loop is held to.

Indirect CE or BCR on the planar point mass with the exact Kalman filter and the
Robbins-Monro drift, written as a researcher would write it for one run at a time: per run
and step, scipy's ``solve_discrete_are`` on the (sampled or mean) model, the gain kept only
where it stabilises that model (BCR redraws a failing sample up to ``max_resamples`` times,
else keeps the previous gain), act, step the plant, record, then a textbook Kalman update with
the dense ``H = kron(I_n, [x u]^T)``, ``K = P H^T S^-1``, ``P - K S K^T`` after the drift's
prediction, and the trial restarts. It draws its random numbers from the library's generators
in the library's order (common random numbers), so its traces equal the library's to
round-off wherever the loop is well conditioned.

Two users: tests/bcr_torch/running/test_loop_reference.py holds the library to it, and
``bcr bench loop`` times it as the baseline (on a subset of the runs: ``runs``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import scipy.linalg
import torch

from bcr_torch.running.simulate import PLANT_STREAM, PRIMING_STREAM
from bcr_torch.running.streams import stream_generator

__all__ = ["numpy_loop"]


def stabilising_lqr(F, G, Q, R):
    """``(K, X)``: the LQR gain and DARE root of the model (F, G) by scipy, or None where
    scipy fails or the gain does not stabilise that model (the numpy references' one home)."""
    try:
        X = scipy.linalg.solve_discrete_are(F, G, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return None
    K = np.linalg.solve(R + G.T @ X @ G, G.T @ X @ F)
    if not (np.isfinite(K).all() and np.abs(np.linalg.eigvals(F - G @ K)).max() < 1):
        return None
    return K, X


def _stabilising_gain(F, G, Q, R):
    """The gain of :func:`stabilising_lqr`, or None."""
    solved = stabilising_lqr(F, G, Q, R)
    return None if solved is None else solved[0]


def numpy_loop(cfg, controller: str, steps: int, seed: int = 0,
               runs: Sequence[int] | None = None) -> dict:
    """Run ``controller`` (``"ce"`` or ``"bcr"``) of the ``pointmass`` config ``cfg``.

    Args:
        cfg: a point-mass experiment config (``noise_reading = "std"``, ``start =
            "periphery"``), priming included.
        controller: ``"ce"`` (the posterior mean's gain) or ``"bcr"`` (a sample's).
        steps: steps after priming.
        seed: the experiment seed (the library's streams are derived from it).
        runs: the runs to compute (default all ``cfg.runs``); random numbers are drawn for
            every run, as the library draws them, so a subset sees the same numbers.

    Returns:
        numpy arrays ``gain_first``, ``gain_error``, ``cost``, ``param_mean``, ``param_std``
        `(steps, B)` and ``states`` `(steps, B, n)` (NaN for runs not computed), ``failed``
        (draws without a stabilising gain, summed) and ``seconds`` (wall time of the loop,
        its random numbers included).
    """
    B, n, m = cfg.runs, 4, 2
    k, d = n + m, n * (n + m)
    dt, s = cfg.plant.dt, cfg.plant.noise_scale
    if cfg.plant.noise_reading != "std" or cfg.task.start != "periphery":
        raise ValueError("numpy_loop: a point-mass config with noise_reading = 'std' and "
                         "start = 'periphery' (as the pointmass experiment)")
    computed = list(range(B)) if runs is None else list(runs)
    F = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1.0]])
    G = np.array([[0, 0], [dt / cfg.plant.mass, 0], [0, 0], [0, dt / cfg.plant.mass]])
    noise_cov = dt * np.diag([0, s, 0, s])
    evals, evecs = np.linalg.eigh(noise_cov)
    noise_factor = evecs * np.sqrt(np.clip(evals, 0, None))
    Q, R = np.array(cfg.cost.Q), np.array(cfg.cost.R)
    optimal = _stabilising_gain(F, G, Q, R)
    obs_cov = noise_cov + cfg.bcr.noise_floor * np.eye(n)
    post = cfg.posterior
    mean = np.full((B, d), float(post.prior_mean))
    cov = np.stack([post.prior_std**2 * np.eye(d)] * B)
    omega = np.stack([post.drift_std**2 * np.eye(d)] * B)

    plant_gen = torch.Generator().manual_seed(seed + PLANT_STREAM)
    ctrl_gen = stream_generator(seed, controller, "controller")  # simulate's, for this key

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

    begin = time.perf_counter()
    x = starts()
    prime_gen = torch.Generator().manual_seed(seed + PRIMING_STREAM)
    prime_gain = _stabilising_gain(F, G, cfg.task.prime_cost_scale * np.eye(n), np.eye(m))
    for _ in range(cfg.task.prime_steps):
        excitation, z, _ = randn(prime_gen, B, m), randn(prime_gen, B, n), randn(prime_gen, B)
        for b in computed:
            u = -prime_gain @ x[b] + cfg.task.prime_excitation * excitation[b]
            x_next = F @ x[b] + G @ u + noise_factor @ z[b]
            learn(b, x[b], u, x_next)
            x[b] = x_next

    gain = np.zeros((B, m, n))
    out = {key: np.full((steps, B), np.nan) for key in ("gain_first", "gain_error", "cost",
                                                        "param_mean", "param_std")}
    out["states"] = np.full((steps, B, n), np.nan)
    failed = 0
    for t in range(steps):
        if controller == "ce":
            for b in computed:
                fg = mean[b].reshape(n, k)
                new = _stabilising_gain(fg[:, :n], fg[:, n:], Q, R)
                if new is not None:
                    gain[b] = new
                else:
                    failed += 1
        else:  # every draw covers all runs; failing runs redraw, up to max_resamples times
            todo = list(computed)
            for _ in range(1 + cfg.bcr.max_resamples):
                if not todo:
                    break
                eps = randn(ctrl_gen, B, d)
                for b in list(todo):
                    fg = (mean[b] + np.linalg.cholesky(cov[b]) @ eps[b]).reshape(n, k)
                    new = _stabilising_gain(fg[:, :n], fg[:, n:], Q, R)
                    if new is not None:
                        gain[b] = new
                        todo.remove(b)
            failed += len(todo)
        z, _ = randn(plant_gen, B, n), randn(plant_gen, B)
        for b in computed:
            u = -gain[b] @ x[b]
            x_next = F @ x[b] + G @ u + noise_factor @ z[b]
            out["cost"][t, b] = x[b] @ Q @ x[b] + u @ R @ u
            out["states"][t, b] = x[b]
            out["gain_error"][t, b] = np.abs(gain[b] - optimal).mean()
            out["gain_first"][t, b] = gain[b, 0, 0]
            learn(b, x[b], u, x_next)
            x[b] = x_next
            out["param_mean"][t, b] = mean[b, 0]
            out["param_std"][t, b] = np.sqrt(cov[b, 0, 0])
        fresh = starts()
        restart = np.linalg.norm(x, axis=-1) > cfg.task.reset_bound
        if (t + 1) % cfg.task.trial_length == 0:
            restart[:] = True
        x[restart] = fresh[restart]
    out["failed"] = failed
    out["seconds"] = time.perf_counter() - begin
    return out
