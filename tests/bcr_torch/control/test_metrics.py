"""Metrics against independent references: closed forms, scipy and hand-computed cases."""

import math

import numpy as np
import pytest
import scipy.linalg
import torch

from bcr_torch import LinearGaussianPlant
from bcr_torch.control.metrics import loglog_slope, regret_slope, run_stats, stationary_cost
from bcr_torch.controllers import Controller, feedback
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_controller, build_task, summarise
from bcr_torch.running.simulate import simulate
from bcr_torch.storage.trace import Trace
from bcr_torch.systems.tasks import LQTask

F64 = torch.float64


def _scalar(v):
    return torch.tensor([[v]], dtype=F64)


@pytest.mark.parametrize("a, b, k", [(0.9, 1.0, 0.0), (1.2, 0.5, 1.0), (-0.5, 2.0, -0.2)])
def test_stationary_cost_of_a_scalar_plant_has_the_closed_form(a, b, k):
    q, r, var = 2.0, 0.5, 0.3
    J = stationary_cost(_scalar(a), _scalar(b), _scalar(q), _scalar(r), _scalar(k), _scalar(var))
    closed = (a - b * k) ** 2
    expected = (q + r * k * k) * var / (1 - closed)  # P = (q + r k^2) / (1 - (a - bk)^2)
    assert float(J) == pytest.approx(expected, rel=1e-12)


def test_stationary_cost_is_infinite_for_an_unstable_closed_loop():
    J = stationary_cost(_scalar(1.5), _scalar(1.0), _scalar(1.0), _scalar(1.0), _scalar(0.4),
                        _scalar(1.0))
    assert math.isinf(float(J))


@pytest.mark.parametrize("noise", [[[0.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 1.0]]])
def test_an_unstable_loop_has_infinite_cost_even_without_noise(noise):
    """rho(F) = 1.1 with K = 0: a zero or singular noise must not hide the instability."""
    F = torch.tensor([[1.1, 0.2], [0.0, 0.9]], dtype=F64)
    eye = torch.eye(2, dtype=F64)
    J = stationary_cost(F, eye, eye, eye, torch.zeros(2, 2, dtype=F64),
                        torch.tensor(noise, dtype=F64))
    assert math.isinf(float(J))


def test_runs_without_j_star_or_a_stable_step_are_left_out_of_regret():
    steps, runs = 3, 3
    trace = Trace.empty(steps, _scalar_task(runs))
    trace.cost = torch.ones(steps, runs, dtype=F64)
    trace.gain_error = torch.zeros(steps, runs, dtype=F64)
    trace.expected_cost = torch.tensor([[2.0, float("nan"), 2.0]] * steps, dtype=F64)
    s = summarise(trace, 1, torch.tensor([0.5, 0.5, float("nan")], dtype=F64))
    assert s["regret"]["runs"] == 2 and s["regret"]["mean"] == pytest.approx(1.5)
    # Run 1 was never stable: no expected regret; run 2 has no J*: left out.
    assert s["expected_regret"]["runs"] == 1 and s["expected_regret"]["mean"] == 4.5
    assert s["unstable_steps"] == 3


def test_regret_vs_oracle_leaves_out_runs_the_oracle_lost():
    steps, runs = 2, 2
    trace, oracle = Trace.empty(steps, _scalar_task(runs)), Trace.empty(steps, _scalar_task(runs))
    trace.cost = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=F64)
    trace.gain_error = torch.zeros(steps, runs, dtype=F64)
    oracle.cost = torch.tensor([[0.0, 0.0], [0.0, float("nan")]], dtype=F64)
    oracle.diverged = torch.tensor([False, True])
    s = summarise(trace, 1, None, oracle)
    assert s["regret_vs_oracle"]["runs"] == 1 and s["regret_vs_oracle"]["mean"] == 2.0


@pytest.mark.parametrize("n", [3, 8])  # the Kronecker solve and the doubling path
def test_stationary_cost_agrees_with_scipy_lyapunov(n):
    g = np.random.default_rng(3)
    F = g.normal(size=(n, n)) * (0.4 if n == 3 else 0.08)
    G = g.normal(size=(n, 2))
    K = g.normal(size=(2, n)) * 0.1
    Q, R = np.diag(np.linspace(0.5, 2.0, n)), np.diag([0.3, 1.0])
    W = g.normal(size=(n, n))
    noise = W @ W.T
    closed = F - G @ K
    assert max(abs(np.linalg.eigvals(closed))) < 1
    # P = Q + K'RK + Acl' P Acl, J = trace(P noise)
    P = scipy.linalg.solve_discrete_lyapunov(closed.T, Q + K.T @ R @ K)
    t = [torch.tensor(v, dtype=F64) for v in (F, G, Q, R, K, noise)]
    assert float(stationary_cost(*t)) == pytest.approx(np.trace(P @ noise), rel=1e-10)


def test_run_stats_against_numpy_with_invalid_runs():
    values = np.array([1.0, 2.0, 4.0, 100.0, np.nan])
    valid = np.array([True, True, True, False, True])
    s = run_stats(values, valid)
    kept = np.array([1.0, 2.0, 4.0])
    assert s["mean"] == pytest.approx(kept.mean())
    assert s["sem"] == pytest.approx(kept.std(ddof=1) / math.sqrt(3))
    assert s["median"] == 2.0 and s["runs"] == 3
    assert s["median_all"] == 4.0  # 1, 2, 4, inf, inf
    assert s["ci95"][0] <= s["mean"] <= s["ci95"][1]


def test_bootstrap_interval_covers_like_a_t_interval():
    values = np.random.default_rng(0).normal(5.0, 2.0, size=400)
    lo, hi = run_stats(values)["ci95"]
    half = 1.96 * values.std(ddof=1) / math.sqrt(values.size)
    assert lo == pytest.approx(values.mean() - half, abs=0.1 * half)
    assert hi == pytest.approx(values.mean() + half, abs=0.1 * half)


def test_loglog_slope_of_powers_of_t():
    t = np.arange(1.0, 1001.0)
    curves = np.stack([3 * t**0.5, 0.1 * t, 7 * t**2])
    assert np.allclose(loglog_slope(curves[:, 500:], t[500:]), [0.5, 1.0, 2.0], atol=1e-12)
    assert math.isnan(float(loglog_slope(-t, t)))
    noisy = 2 * t**0.5 * np.exp(np.random.default_rng(1).normal(0, 0.01, size=(30, 1000)))
    s = regret_slope(noisy)
    assert s["mean"] == pytest.approx(0.5, abs=0.01) and s["ci95"][0] <= s["mean"] <= s["ci95"][1]


def test_regret_of_a_hand_made_trace():
    steps, runs = 2, 2
    trace = Trace.empty(steps, _scalar_task(runs))
    trace.cost = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=F64)
    trace.expected_cost = torch.tensor([[1.5, math.inf], [1.5, 2.5]], dtype=F64)
    trace.gain_error = torch.zeros(steps, runs, dtype=F64)
    oracle = Trace.empty(steps, _scalar_task(runs))
    oracle.cost = torch.tensor([[0.5, 2.0], [1.0, 1.0]], dtype=F64)
    s = summarise(trace, 1, torch.tensor([1.0, 2.0], dtype=F64), oracle)
    assert s["regret"]["mean"] == 2.0  # run 0: 0 + 2, run 1: 0 + 2
    assert s["expected_regret"]["mean"] == pytest.approx((1.0 + 0.5) / 2)  # inf step left out
    assert s["unstable_steps"] == 1
    assert s["regret_vs_oracle"]["mean"] == pytest.approx((2.5 + 3.0) / 2)


def _scalar_task(runs, a=0.9, start="zero"):
    plant = LinearGaussianPlant(_scalar(a), _scalar(1.0), _scalar(1.0))
    return LQTask(plant, _scalar(1.0), _scalar(1.0), num_runs=runs, trial_length=10**6,
                  start=start)


class FixedGain(Controller):
    key = "fixed"

    def __init__(self, k):
        self.k = k

    def _start(self):
        self.gain = torch.full_like(self.gain, self.k)

    def act(self, x):
        return feedback(self.gain, x), self.gain


def test_regret_of_a_fixed_gain_matches_its_closed_form():
    """x' = 0.9 x + u + w, w ~ N(0, 1), Q = R = 1, u = 0 from x0 = 0: E[x_t^2] =
    (1 - 0.81^t) / 0.19, so E[regret] = sum_t E[x_t^2] - T J* with J* = X* the DARE root
    X^2 = 1 + 0.81 X; expected regret T (J(0) - J*). Seeded, 400 runs x 400 steps, 4 s.e."""
    runs, steps, a = 400, 400, 0.9
    task = _scalar_task(runs, a)
    trace = simulate(task, FixedGain(0.0), steps, seed=1)
    s = summarise(trace, steps, task.optimal_cost)
    x_star = (a * a + math.sqrt(a**4 + 4)) / 2
    t = np.arange(steps)
    mean_regret = ((1 - a ** (2 * t)) / (1 - a * a)).sum() - steps * x_star
    assert s["regret"]["mean"] == pytest.approx(mean_regret, abs=4 * s["regret"]["sem"])
    expected = steps * (1 / (1 - a * a) - x_star)
    assert s["expected_regret"]["mean"] == pytest.approx(expected, rel=1e-10)
    assert float(task.optimal_cost[0]) == pytest.approx(x_star, rel=1e-10)


def test_the_oracle_has_zero_expected_regret():
    cfg = load_config("laplacian-q10", ["runs=3", "steps=20", "task.prime_steps=5"])
    task = build_task(cfg)
    trace = simulate(task, build_controller("oracle", cfg), cfg.steps, cfg.seed)
    s = summarise(trace, cfg.window, task.optimal_cost)
    scale = cfg.steps * float(task.optimal_cost.max())
    assert abs(s["expected_regret"]["mean"]) < 1e-10 * scale
    assert s["unstable_steps"] == 0


def test_docs_price_of_sampling_snippet_runs(capsys):
    import re
    from pathlib import Path

    text = Path(__file__).resolve().parents[3].joinpath("docs", "regret.md").read_text()
    block = re.search(r"<!-- price-of-sampling -->\n```python\n(.*?)```", text, re.S)
    assert block, "docs/regret.md lost its price-of-sampling snippet"
    code = block.group(1).replace('load_config("laplacian-q10")',
                                  'load_config("laplacian-q10", ["runs=3", "steps=30"])')
    threads = torch.get_num_threads()
    try:
        exec(compile(code, "docs snippet", "exec"), {})
    finally:
        torch.set_num_threads(threads)
    assert "posterior-mean gains" in capsys.readouterr().out


def test_a_non_finite_gain_has_infinite_cost_and_does_not_reach_lapack():
    eye = torch.eye(2, dtype=F64)
    K = torch.stack([torch.full((2, 2), float("nan"), dtype=F64), torch.full((2, 2), math.inf,
                                                                               dtype=F64),
                     0.5 * eye])
    J = stationary_cost(0.9 * eye, eye, eye, eye, K, eye)
    assert math.isinf(float(J[0])) and math.isinf(float(J[1])) and math.isfinite(float(J[2]))
