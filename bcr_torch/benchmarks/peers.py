"""``bcr bench peers``: bcr-torch against a numpy per-run reference on Dean et al.'s protocol.

The protocol of ``experiments/laplacian.toml`` (Dean, Mania, Matni, Recht & Tu 2018): the
graph Laplacian, 100 priming steps under a known stabilizing gain with input noise N(0, I),
the state reset to 0, then ``steps`` steps of the controller; the exact Kalman posterior
over ``w = vec([F G])`` (prior N(0, I), no drift). The reference is written here as a
researcher writes it in numpy/scipy, one run at a time: a textbook Kalman update with the
dense ``H = kron(I_n, [x u]^T)`` per step, scipy's ``solve_discrete_are`` where a gain is
renewed, for the same controllers and the same schedules as the library's:

* ``ce-explore``: the posterior mean's gain every step, plus N(0, sigma_t^2 I) exploration,
  ``sigma_t = 0.1 (1 + t)^(-1/4)`` (the noise scale of the Laplacian's W = I is 1);
* ``ts``: a posterior draw's gain, renewed when the precision's log-determinant grew by log 2
  or 100 steps passed (the lazy schedule);
* ``bcr``: a posterior draw's gain every step;
* ``ofu``: on the lazy schedule, 64 draws, those inside the 95% credible ellipsoid with a
  stabilizing solution, the one of least ``trace(X W)``.

A draw or mean without a stabilizing solution keeps the previous gain (bcr and ts redraw up
to 3 times first, as the library does). Both sides are timed in this process, with one torch
and one BLAS thread (printed), best of ``rounds``; the library runs all B runs as one batch
(priming included), the reference its runs one after another, timed on ``min(B, cap)`` of
them (its cost per run-step does not depend on B). The mean stage cost per step of each side
is printed beside its time, so a reference that did less work would show.
"""

from __future__ import annotations

import math
import time

import numpy as np

from bcr_torch.benchmarks.numpy_loop import stabilising_lqr

CONTROLLERS = ("ce-explore", "ts", "bcr", "ofu")
BATCHES = (1, 10, 50, 500)
PRIME_STEPS, MAX_PERIOD, NUM_SAMPLES, DELTA, MAX_RESAMPLES = 100, 100, 64, 0.05, 3


def _unpack(w, n):
    fg = w.reshape(n, -1)
    return fg[:, :n], fg[:, n:]


class _Reference:
    """One run of the numpy reference (its own numpy generator: timing, not pairing)."""

    def __init__(self, F, G, W, Q, R, controller, rng, chi2):
        self.F, self.G, self.W, self.Q, self.R = F, G, W, Q, R
        self.n, self.m = G.shape
        self.d = self.n * (self.n + self.m)
        self.controller, self.rng, self.chi2 = controller, rng, chi2
        self.mean, self.cov = np.zeros(self.d), np.eye(self.d)
        self.W_chol = np.linalg.cholesky(W)
        self.K = np.zeros((self.m, self.n))
        self.last_logdet, self.age = -math.inf, 0

    def update(self, x, u, x_next):
        """The Kalman update of w from x_next = [F G] (x, u) + noise (no drift)."""
        H = np.kron(np.eye(self.n), np.concatenate([x, u])[None, :])  # (n, d)
        PHt = self.cov @ H.T
        S = H @ PHt + self.W
        gain = np.linalg.solve(S, PHt.T).T
        self.mean = self.mean + gain @ (x_next - H @ self.mean)
        self.cov = self.cov - gain @ S @ gain.T
        self.cov = 0.5 * (self.cov + self.cov.T)

    def _draw(self):
        return self.mean + np.linalg.cholesky(self.cov) @ self.rng.standard_normal(self.d)

    def _sampled_gain(self):
        for _ in range(1 + MAX_RESAMPLES):
            solved = stabilising_lqr(*_unpack(self._draw(), self.n), self.Q, self.R)
            if solved is not None:
                return solved[0]
        return self.K

    def _due(self):
        logdet = -np.linalg.slogdet(self.cov)[1]  # of the precision
        if math.isinf(self.last_logdet) or logdet - self.last_logdet >= math.log(2.0) \
                or self.age >= MAX_PERIOD:
            self.last_logdet, self.age = logdet, 0
            return True
        return False

    def _optimistic_gain(self):
        tril = np.linalg.cholesky(self.cov)
        best, best_cost = None, math.inf
        for _ in range(NUM_SAMPLES):
            z = self.rng.standard_normal(self.d)
            if z @ z > self.chi2:
                continue  # outside the credible ellipsoid
            F, G = _unpack(self.mean + tril @ z, self.n)
            solved = stabilising_lqr(F, G, self.Q, self.R)
            if solved is not None and np.trace(solved[1] @ self.W) < best_cost:
                best, best_cost = solved[0], np.trace(solved[1] @ self.W)
        return self.K if best is None else best

    def act(self, x, t):
        """u for state x at step t after priming."""
        if self.controller == "ce-explore":
            solved = stabilising_lqr(*_unpack(self.mean, self.n), self.Q, self.R)
            if solved is not None:
                self.K = solved[0]
            std = 0.1 * (1.0 + t) ** -0.25
            return -self.K @ x + std * self.rng.standard_normal(self.m)
        if self.controller == "bcr":
            self.K = self._sampled_gain()
        elif self._due():
            self.K = self._sampled_gain() if self.controller == "ts" else \
                self._optimistic_gain()
        self.age += 1
        return -self.K @ x

    def run(self, steps):
        """Priming, the reset, then ``steps`` steps; the mean stage cost after priming."""
        K0 = stabilising_lqr(self.F, self.G, 1e-3 * np.eye(self.n), np.eye(self.m))[0]
        x, total = np.zeros(self.n), 0.0
        for t in range(PRIME_STEPS + steps):
            if t < PRIME_STEPS:
                u = -K0 @ x + self.rng.standard_normal(self.m)
            else:
                u = self.act(x, t - PRIME_STEPS)
                total += x @ self.Q @ x + u @ self.R @ u
            x_next = self.F @ x + self.G @ u + self.W_chol @ self.rng.standard_normal(self.n)
            self.update(x, u, x_next)
            x = np.zeros(self.n) if t == PRIME_STEPS - 1 else x_next
        return total / steps


def reference_seconds(controller: str, runs: int, steps: int, seed: int = 0):
    """``(seconds, mean stage cost)`` of the numpy reference for ``runs`` runs."""
    from bcr_torch.controllers.indirect import chi2_upper_quantile
    from bcr_torch.systems.catalogue import SYSTEMS

    system = SYSTEMS["laplacian"].matrices
    F, G, W = (np.asarray(a, dtype=np.float64) for a in (system.F, system.G, system.noise()))
    n, m = G.shape
    Q, R = 1e-3 * np.eye(n), np.eye(m)
    chi2 = chi2_upper_quantile(n * (n + m), DELTA)
    start, costs = time.perf_counter(), []
    for run in range(runs):
        rng = np.random.default_rng([seed, run])
        costs.append(_Reference(F, G, W, Q, R, controller, rng, chi2).run(steps))
    return time.perf_counter() - start, float(np.mean(costs))


def library_seconds(controller: str, runs: int, steps: int, seed: int = 0):
    """``(seconds, mean stage cost)`` of bcr-torch's ``controller`` on ``runs`` runs as one
    batch (the task built outside the timing, priming inside it)."""
    from bcr_torch.controllers import build_controller
    from bcr_torch.running.config import load_config
    from bcr_torch.running.experiment import build_task
    from bcr_torch.running.simulate import simulate

    cfg = load_config("laplacian", [f"runs={runs}", f"steps={steps}", "window=1",
                                    f'controllers=["{controller}"]'])
    task = build_task(cfg)
    built = build_controller(controller, cfg)
    start = time.perf_counter()
    trace = simulate(task, built, steps, seed=seed, progress=False, threads=1)
    seconds = time.perf_counter() - start
    return seconds, float(trace.cost.mean())


def measure(steps: int, cap: int, rounds: int, batches=BATCHES, controllers=CONTROLLERS):
    """``{(controller, B): {"library": us per run-step, "numpy": ..., costs}}``."""
    out = {}
    for controller in controllers:
        for runs in batches:
            lib = min((library_seconds(controller, runs, steps) for _ in range(rounds)),
                      key=lambda r: r[0])
            ref_runs = min(runs, cap)
            ref = min((reference_seconds(controller, ref_runs, steps) for _ in range(rounds)),
                      key=lambda r: r[0])
            per_step = steps + PRIME_STEPS
            out[(controller, runs)] = {
                "library_us": 1e6 * lib[0] / (runs * per_step), "library_cost": lib[1],
                "numpy_us": 1e6 * ref[0] / (ref_runs * per_step), "numpy_cost": ref[1],
                "numpy_runs": ref_runs}
    return out


def main(quick: bool = False) -> None:
    from bcr_torch.benchmarks.timing import pinned_threads
    from bcr_torch.running.runtime import intra_op_threads

    steps, cap, rounds = (200, 3, 1) if quick else (1000, 10, 2)
    with intra_op_threads(1, blas=True), pinned_threads() as threads:
        print(f"bcr bench peers: Dean et al.'s Laplacian protocol, {PRIME_STEPS} priming + "
              f"{steps} steps; {threads}; best of {rounds}; the numpy reference timed on "
              f"min(B, {cap}) runs one after another")
        results = measure(steps, cap, rounds)
    print(f"{'controller':<11}{'B':>5}{'bcr-torch us':>14}{'numpy us':>10}{'ratio':>8}"
          f"{'cost bcr-torch':>16}{'cost numpy':>12}")
    for (controller, runs), r in results.items():
        ratio = r["numpy_us"] / r["library_us"]
        print(f"{controller:<11}{runs:>5}{r['library_us']:>14.1f}{r['numpy_us']:>10.1f}"
              f"{ratio:>7.2f}x{r['library_cost']:>16.4f}{r['numpy_cost']:>12.4f}")
    print("ratio: numpy's time per run-step over bcr-torch's (> 1: bcr-torch faster); "
          "targets: >= 1 at every B, >= 5 at B = 50")
