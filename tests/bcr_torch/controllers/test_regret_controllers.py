"""The regret baselines (ce-explore, lazy ts, ofu) and priming, against brute-force references."""

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.stats import chi2

from bcr_torch.controllers import (
    ExploringCertaintyEquivalent,
    OptimisticSampling,
    PosteriorSpec,
    ThompsonSampling,
    build_controller,
    feedback,
)
from bcr_torch.controllers.registry import controller_keys
from bcr_torch.running.config import load_config
from bcr_torch.running.experiment import build_task
from bcr_torch.running.simulate import prime, simulate

F64 = torch.float64


def _laplacian(*over):
    cfg = load_config("laplacian-q10", ["runs=4", "steps=40", "task.prime_steps=10", *over])
    return cfg, build_task(cfg)


def test_the_laplacian_optimal_costs_are_the_literatures():
    """J* = trace(X* I) = 0.1373 (Q = 1e-3 I) and 32.80 (Q = 10 I), X* from scipy."""
    for name, q, literature in (("laplacian", 1e-3, 0.1373), ("laplacian-q10", 10.0, 32.80)):
        task = build_task(load_config(name, ["runs=2"]))
        A = np.array([[1.01, 0.01, 0], [0.01, 1.01, 0.01], [0, 0.01, 1.01]])
        X = scipy.linalg.solve_discrete_are(A, np.eye(3), q * np.eye(3), np.eye(3))
        assert float(task.optimal_cost[0]) == pytest.approx(np.trace(X), rel=1e-10)
        assert float(task.optimal_cost[0]) == pytest.approx(literature, abs=0.00006 * 10**(
            int(math.log10(literature)) + 1))


def test_exploration_std_decays_as_specified():
    """Seeded: 20000 runs, so the sample std of the exploration noise is within 3%."""
    cfg, task = _laplacian("runs=20000", "task.prime_steps=0")
    ce = ExploringCertaintyEquivalent(PosteriorSpec(drift="none"), sigma0=2.0, tau=5.0,
                                      scale="absolute")
    ce.start(task, torch.Generator().manual_seed(0))
    x = torch.randn(20000, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    for t in range(41):
        u, gain = ce.act(x)
        if t in (0, 10, 40):
            noise = u - feedback(gain, x)
            expected = 2.0 * (1 + t / 5.0) ** -0.25
            assert float(noise.std()) == pytest.approx(expected, rel=0.03)


def test_exploration_in_noise_units_scales_with_the_root_mean_noise_eigenvalue():
    """sigma0 = 0.5 in units of sqrt(tr W / n): with W = diag(1, 4, 16) that is sqrt(7) (numpy),
    and the same level at W * 100 explores 10x more. Seeded, 20000 runs: within 3%."""
    W = np.diag([1.0, 4.0, 16.0])
    for factor in (1.0, 100.0):
        cov = (factor * W).tolist()
        cfg, task = _laplacian("runs=20000", "task.prime_steps=0",
                               f"plant.noise_cov={cov}")
        ce = build_controller("ce-explore(sigma0=0.5)", cfg)
        assert ce.scale == "noise" and ce.sigma0 == 0.5
        ce.start(task, torch.Generator().manual_seed(0))
        x = torch.zeros(20000, 3, dtype=F64)
        u, gain = ce.act(x)
        expected = 0.5 * np.sqrt(np.trace(factor * W) / 3)
        assert float(u.std()) == pytest.approx(expected, rel=0.03)


class RecordingTS(ThompsonSampling):
    """Records, per step, log det of the precision (by slogdet, independently of the
    controller) and which runs adopted a new sample; counts the posterior draws."""

    def _start(self):
        super()._start()
        self.logdets, self.adopted, self.draws = [], [], 0
        sample = self.filter.sample

        def counted(*args, **kwargs):
            self.draws += 1
            return sample(*args, **kwargs)

        self.filter.sample = counted

    def _update_gain(self):
        self.logdets.append(-torch.linalg.slogdet(self.filter.covariance)[1])
        before = self.new_models.clone()
        super()._update_gain()
        self.adopted.append(self.new_models - before)


def test_lazy_thompson_sampling_samples_only_on_its_schedule():
    cfg, task = _laplacian("steps=200")
    ts = RecordingTS(cfg.posterior, max_period=25)
    simulate(task, ts, cfg.steps, cfg.seed)
    logdets = torch.stack(ts.logdets).numpy()  # (T, B)
    adopted = torch.stack(ts.adopted).numpy()
    # Brute force: due on the first step, when log det has grown by log 2 since the last
    # sample, or after max_period steps.
    expected = np.zeros_like(adopted)
    for run in range(task.num_runs):
        last, age = None, 0
        for t in range(cfg.steps):
            if last is None or logdets[t, run] - last >= math.log(2) - 1e-9 or age >= 25:
                expected[t, run], last, age = 1, logdets[t, run], 0
            age += 1
    assert (adopted == expected).all()
    assert ts.failed_solves.sum() == 0
    due_steps = int(expected.any(1).sum())
    assert ts.draws == due_steps  # a draw only on steps where some run is due (no redraws)
    assert 4 * 2 <= expected.sum() < 0.5 * expected.size  # lazy: far fewer than every step


def test_optimism_picks_the_cheapest_model_inside_the_credible_ellipsoid():
    # A non-isotropic noise, so that trace(X Omega) and trace(X) pick different models.
    noise = np.diag([0.1, 5.0, 1.0])
    cfg, task = _laplacian("runs=3", f"plant.noise_cov={noise.tolist()}")
    ofu = OptimisticSampling(cfg.posterior, num_samples=16, delta=0.3)
    ofu.start(task, torch.Generator().manual_seed(4))
    x = torch.zeros(3, 3, dtype=F64)
    for _ in range(20):  # some data, so the posterior is not the prior
        x_next = x + torch.randn(3, 3, generator=torch.Generator().manual_seed(_), dtype=F64)
        u = torch.randn(3, 3, generator=torch.Generator().manual_seed(99 + _), dtype=F64)
        ofu.observe(x, u, x_next, torch.zeros(3, dtype=F64), torch.ones(3, dtype=torch.bool))
        x = x_next
    replay = torch.Generator().set_state(ofu.generator.get_state())
    draws = ofu.filter.sample(replay, (16,)).numpy()  # the draws OFU is about to make
    mean, cov = ofu.filter.mean.numpy(), ofu.filter.covariance.numpy()
    _, gain = ofu.act(x)
    for run in range(3):
        best, best_cost = None, math.inf
        for w in draws[:, run]:
            diff = w - mean[run]
            if diff @ np.linalg.solve(cov[run], diff) > chi2.ppf(0.7, 18):
                continue
            F, G = w.reshape(3, 6)[:, :3], w.reshape(3, 6)[:, 3:]
            try:
                X = scipy.linalg.solve_discrete_are(F, G, 10 * np.eye(3), np.eye(3))
            except (np.linalg.LinAlgError, ValueError):
                continue
            K = np.linalg.solve(np.eye(3) + G.T @ X @ G, G.T @ X @ F)
            if max(abs(np.linalg.eigvals(F - G @ K))) >= 1:
                continue
            if np.trace(X @ noise) < best_cost:
                best, best_cost = K, np.trace(X @ noise)
        assert best is not None
        assert np.allclose(gain[run].numpy(), best, rtol=1e-8, atol=1e-10)


class Recorder:
    """Wraps a controller's ``prime`` to keep what it was shown."""

    @staticmethod
    def wrap(controller):
        controller.primed = []
        original = controller.prime

        def prime(x, u, x_next, cost, alive):
            controller.primed.append(torch.cat([x, u, x_next, cost[:, None]], -1).clone())
            original(x, u, x_next, cost, alive)

        controller.prime = prime
        return controller


def test_priming_data_are_identical_for_every_controller_and_stabilizing():
    cfg, task = _laplacian()
    seen = {}
    for key in ("oracle", "ce", "bcr", "ofu"):
        controller = Recorder.wrap(build_controller(key, cfg))
        trace = simulate(task, controller, cfg.steps, cfg.seed)
        seen[key] = torch.stack(controller.primed)  # (prime_steps, B, n + m + n + 1)
        assert trace.cost.shape[0] == cfg.steps  # priming is not in the trace
    for key in ("ce", "bcr", "ofu"):
        assert torch.equal(seen[key], seen["oracle"])
    # The priming input is -K x + N(0, 1) with K the LQR gain for (1e-3 I, I) (scipy), as in
    # Dean et al.'s code.
    A = np.array([[1.01, 0.01, 0], [0.01, 1.01, 0.01], [0, 0.01, 1.01]])
    X = scipy.linalg.solve_discrete_are(A, np.eye(3), 1e-3 * np.eye(3), np.eye(3))
    K = np.linalg.solve(np.eye(3) + X, X @ A)
    data = seen["oracle"].numpy()
    excitation = data[..., 3:6] + data[..., :3] @ K.T
    assert excitation.std() == pytest.approx(1.0, rel=0.15)
    assert excitation.shape[0] == 10


def test_prime_reset_starts_the_controller_at_zero():
    cfg, task = _laplacian()
    assert task.prime_reset and task.prime_steps > 0
    firsts = {}
    for reset in (True, False):
        task.prime_reset = reset
        controller = build_controller("ce", cfg)
        original = controller.act

        def act(x, controller=controller, original=original, reset=reset):
            firsts.setdefault(reset, x.clone())
            return original(x)

        controller.act = act
        simulate(task, controller, 2, cfg.seed)
    assert torch.equal(firsts[True], torch.zeros_like(firsts[True]))
    assert bool((firsts[False].norm(dim=-1) > 0).all())  # where priming left the state


def test_priming_data_give_the_closed_form_posterior():
    """After priming, the Kalman posterior of every row of [F G] is the Bayesian linear
    regression posterior of the priming data: precision I + Z'Z / s2, mean from Z'X'."""
    cfg, task = _laplacian()
    ce = Recorder.wrap(build_controller("ce", cfg))
    ce.start(task, torch.Generator().manual_seed(0))
    prime(task, ce, task.initial_states(torch.Generator().manual_seed(1)), cfg.seed)
    data = torch.stack(ce.primed).numpy()  # (T, B, 3 + 3 + 3 + 1)
    s2 = 1.0 + cfg.bcr.noise_floor
    for run in range(task.num_runs):
        Z, X_next = data[:, run, :6], data[:, run, 6:9]
        cov = np.linalg.inv(np.eye(6) + Z.T @ Z / s2)
        mean = cov @ Z.T @ X_next / s2  # (6, 3): column i is row i of [F G]
        got_cov = ce.filter.covariance[run].numpy()
        got_mean = ce.filter.mean[run].numpy().reshape(3, 6)
        for i in range(3):
            block = got_cov[6 * i:6 * i + 6, 6 * i:6 * i + 6]
            assert np.allclose(block, cov, rtol=1e-9, atol=1e-12)
            assert np.allclose(got_mean[i], mean[:, i], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("backend", ["kalman", "ukf", "pf", "svi"])
def test_every_controller_runs_with_every_backend(backend):
    cfg, task = _laplacian("runs=2", "steps=6", "task.prime_steps=5",
                           f'posterior.backend="{backend}"',
                           "posterior.options.pf.num_particles=64", "ofu.num_samples=8")
    for key in controller_keys("indirect"):
        trace = simulate(task, build_controller(key, cfg), cfg.steps, cfg.seed)
        assert torch.isfinite(trace.cost).all(), (key, backend)
        # J(L_t) is a number, or NaN where the executed closed loop was unstable; never inf.
        assert not torch.isinf(trace.expected_cost).any(), (key, backend)


@pytest.mark.parametrize("key", ["ce-explore", "ts", "ofu"])
def test_a_resumed_run_ends_with_the_numbers_of_an_uninterrupted_one(tmp_path, key):
    cfg, task = _laplacian("steps=30", "ts.max_period=7", "ofu.num_samples=8")
    whole = simulate(task, build_controller(key, cfg), cfg.steps, cfg.seed)
    path = str(tmp_path / "checkpoint.pt")
    simulate(task, build_controller(key, cfg), cfg.steps, cfg.seed, path, checkpoint_every=12)
    # The checkpoint of step 24 is still there: a second call resumes from it.
    calls = []
    resumed = simulate(task, build_controller(key, cfg), cfg.steps, cfg.seed, path,
                       progress=calls.append)
    assert calls[0] == 24  # it did resume, from the checkpoint
    assert torch.equal(resumed.cost, whole.cost)
    assert torch.equal(resumed.gain_first, whole.gain_first)
    assert torch.equal(resumed.new_models, whole.new_models)
