"""The compiled Kalman step (``inference._kalman_kernel``) against the pure-torch step of the
KroneckerObservation path and against the independent numpy references; the backend switch.

Every test with the ``backend`` fixture runs with ``BCR_KALMAN_BACKEND`` set to each backend
(cpp skips where the kernel cannot be built here; `make test` builds it first, so there it
runs)."""

from __future__ import annotations

import warnings

import bcr_torch.inference as inf
import numpy as np
import pytest
import torch
from bcr_torch.inference import _kalman_kernel

from tests.inference.helpers import (
    assert_matches_reference,
    information_form_posterior,
    textbook_kalman,
)
from tests.kernels import switched_backend

F64 = torch.float64


@pytest.fixture(params=["cpp", "torch"])
def backend(request):
    with switched_backend(_kalman_kernel.KERNEL, request.param):
        yield request.param


@pytest.fixture
def kernel():
    try:
        _kalman_kernel.load()
    except Exception as exc:  # no compiler
        pytest.skip(f"compiled Kalman kernel unavailable: {exc}")


def _problem(batch, k, c, steps, seed=0, noise=0.3, dtype=F64):
    """A KroneckerObservation (random PD noise), contexts `(steps, *batch, c)` and
    observations `(steps, *batch, k)`."""
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(k, k, generator=gen, dtype=F64)
    model = inf.KroneckerObservation((noise**2 * (a @ a.T / k + torch.eye(k, dtype=F64))).to(dtype),
                                     k, c)
    truth = torch.randn(*batch, k, c, generator=gen, dtype=F64)
    z = torch.randn(steps, *batch, c, generator=gen, dtype=F64)
    y = (truth @ z[..., None])[..., 0] + noise * torch.randn(steps, *batch, k, generator=gen,
                                                              dtype=F64)
    return model, z.to(dtype), y.to(dtype)


def _drift(kind, d, dtype=F64):
    if kind == "rm":
        return inf.RobbinsMonroDrift(1e-3 * torch.eye(d, dtype=dtype), alpha=0.05)
    if kind == "rw":
        gen = torch.Generator().manual_seed(5)
        a = torch.randn(d, d, generator=gen, dtype=F64)
        return inf.RandomWalkDrift((1e-4 * a @ a.T / d).to(dtype))
    return None


def _filter(model, batch, drift, dtype=F64, kernel=None):
    d = model.param_dim
    return inf.KalmanFilter(model, torch.zeros(d, dtype=dtype), torch.eye(d, dtype=dtype),
                            drift=_drift(drift, d, dtype), batch_shape=batch, kernel=kernel)


def _run(choice, model, z, y, batch, drift, masks=None, trusted=False):
    f = _filter(model, batch, drift, kernel=choice)
    for t in range(z.shape[0]):
        mask = None if masks is None else masks[t]
        (f.trusted_update if trusted else f.update)(y[t], z[t], mask)
    return f


@pytest.mark.parametrize("batch", [(1,), (7,), (2, 3)], ids=str)
@pytest.mark.parametrize("drift", [None, "rm", "rw"])
@pytest.mark.parametrize("kc", [(4, 6), (1, 3), (3, 1)], ids=str)
@pytest.mark.parametrize("masked", [False, True])
def test_compiled_step_equals_the_torch_step(kernel, batch, drift, kc, masked):
    k, c = kc
    steps = 60
    model, z, y = _problem(batch, k, c, steps, seed=len(batch) + k)
    masks = None
    if masked:
        gen = torch.Generator().manual_seed(3)
        masks = torch.rand(steps, *batch, generator=gen) < 0.7
        z = torch.where(masks[..., None], z, torch.nan)  # masked-out runs may carry NaN
        y = torch.where(masks[..., None], y, torch.inf)
    for trusted in (False, True):
        fast = _run("cpp", model, z, y, batch, drift, masks, trusted)
        slow = _run("torch", model, z, y, batch, drift, masks, trusted)
        assert bool(fast.ok.all()) and bool(slow.ok.all())
        for a, b in ((fast.mean, slow.mean), (fast.covariance, slow.covariance)):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
        assert torch.equal(fast.covariance, fast.covariance.mT)
        if drift == "rm":
            torch.testing.assert_close(fast._state["drift_cov"], slow._state["drift_cov"],
                                       rtol=0, atol=1e-12)


def test_extreme_context_flags_only_its_run(backend):
    """A run fed a huge finite context (S overflows) is flagged and keeps its state; the others
    end bit-equal to a batch without it (the Kronecker twin of the contract test)."""
    batch, k, c = (2, 3), 2, 3
    model, z, y = _problem(batch, k, c, 4, seed=9)
    clean, poisoned = _filter(model, batch, "rm"), _filter(model, batch, "rm")
    others = torch.ones(batch, dtype=torch.bool)
    others.view(-1)[1] = False
    for t in range(4):
        clean.update(y[t], z[t])
        ctx = z[t].clone()
        if t == 1:
            ctx.view(-1, c)[1] = 1e200
            before = poisoned.mean.clone()
        poisoned.update(y[t], ctx)
        if t == 1:
            assert not bool(poisoned.ok.view(-1)[1]) and bool(poisoned.ok[others].all())
            assert torch.equal(poisoned.mean.view(-1, k * c)[1], before.view(-1, k * c)[1])
    assert bool(torch.isfinite(poisoned.mean).all())
    assert torch.equal(poisoned.mean[others], clean.mean[others])
    assert torch.equal(poisoned.covariance[others], clean.covariance[others])
    assert torch.equal(poisoned._state["drift_cov"][others], clean._state["drift_cov"][others])


@pytest.mark.parametrize("kc", [(1, 3), (4, 6)], ids=str)
@pytest.mark.parametrize("drift", [False, True])
def test_the_compiled_step_is_the_closed_form_posterior(backend, kc, drift):
    """Against numpy: the information form (no drift) or a textbook Kalman loop with the same
    Robbins-Monro drift, 300 steps; round-off only."""
    k, c = kc
    d, runs, steps = k * c, 8, 300
    model, z, y = _problem((runs,), k, c, steps, seed=1, noise=0.5)
    f = _filter(model, (runs,), "rm" if drift else None)
    for t in range(steps):
        f.update(y[t], z[t])
    args = (model.matrix(z).numpy(), y.numpy(), model.noise_cov.numpy(), np.zeros(d), np.eye(d))
    if drift:
        mean, cov = textbook_kalman(*args, drift_cov=1e-3 * np.eye(d), rm_alpha=0.05)
    else:
        mean, cov = information_form_posterior(*args)
    assert_matches_reference(f.mean.numpy(), f.covariance.numpy(), mean, cov, 1e-8)


def test_float32_and_other_models_run_the_torch_step(kernel, monkeypatch):
    calls = []
    real = _kalman_kernel.kron_step
    monkeypatch.setattr(_kalman_kernel, "kron_step", lambda *a: calls.append(1) or real(*a))
    model32, z, y = _problem((3,), 2, 3, 2, dtype=torch.float32)
    f = _filter(model32, (3,), "rm", dtype=torch.float32, kernel="cpp")
    f.update(y[0], z[0])
    assert calls == [] and f.mean.dtype == torch.float32 and bool(f.ok.all())
    model, z, y = _problem((3,), 2, 3, 2)
    f = _filter(model, (3,), "rm", kernel="cpp")
    f.update(y[0], z[0])
    assert calls == [1]


def test_backend_switch_and_fallback_warn_once(monkeypatch):
    model, z, y = _problem((3,), 2, 3, 1)
    reference = _filter(model, (3,), None)
    state = _kalman_kernel.KERNEL.state
    monkeypatch.setitem(state, "warned", set())  # earlier tests warned
    monkeypatch.setitem(state, "default", None)  # read the variable afresh
    monkeypatch.setenv("BCR_KALMAN_BACKEND", "torch")
    with pytest.warns(RuntimeWarning, match="BCR_KALMAN_BACKEND=torch"):
        reference.update(y[0], z[0])
    monkeypatch.setattr(_kalman_kernel.KERNEL, "state", {"loaded": False, "warned": set(),
                                                         "error": RuntimeError("no compiler"),
                                                         "default": None})
    monkeypatch.setenv("BCR_KALMAN_BACKEND", "auto")
    f = _filter(model, (3,), None)
    with pytest.warns(RuntimeWarning, match="Kalman kernel unavailable .no compiler.; the "
                                            "Kalman filter and the Cholesky factorisations "
                                            "run on torch"):
        f.update(y[0], z[0])
    assert torch.equal(f.mean, reference.mean)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once: the second update is silent
        _filter(model, (3,), None).update(y[0], z[0])
        _filter(model, (3,), None, kernel="torch").update(y[0], z[0])  # asked: no warning
    with pytest.raises(RuntimeError, match="kernel='cpp' but the Kalman kernel"):
        _filter(model, (3,), None, kernel="cpp").update(y[0], z[0])
    with pytest.raises(inf.InferenceInputError, match="kernel: expected one of auto, cpp, "
                                                      "torch, got 'fortran'"):
        _filter(model, (3,), None, kernel="fortran")  # at construction, not mid-run
    monkeypatch.setitem(_kalman_kernel.KERNEL.state, "default", None)
    monkeypatch.setenv("BCR_KALMAN_BACKEND", "fortran")
    with pytest.raises(inf.InferenceInputError, match="BCR_KALMAN_BACKEND must be one of"):
        _filter(model, (3,), None)


def _spd(batch, d, seed):
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(*batch, d, d + 3, generator=gen, dtype=F64)
    return a @ a.mT / (d + 3)


@pytest.mark.parametrize("d", [1, 2, 5, 24, 40])
@pytest.mark.parametrize("batch", [(), (3,), (2, 3)], ids=str)
def test_compiled_cholesky_is_lapacks(kernel, d, batch):
    """Against torch.linalg.cholesky_ex (LAPACK): the same lower factor to round-off, exact
    zeros above the diagonal, and LAPACK's info (first failing pivot + 1) where a matrix is
    indefinite or holds a NaN."""
    a = _spd(batch, d, seed=d)
    factor, info = _kalman_kernel.cholesky(a)
    lapack, lapack_info = torch.linalg.cholesky_ex(a)
    assert factor.shape == a.shape and info.shape == batch and info.dtype == torch.int32
    assert bool((info == 0).all()) and bool((lapack_info == 0).all())
    torch.testing.assert_close(factor, lapack, rtol=1e-12, atol=1e-13)
    assert torch.equal(factor.triu(1), torch.zeros_like(factor))
    if d < 5:
        return
    bad = a.clone().reshape(-1, d, d)
    bad[0, 3, 3] = -1.0  # indefinite at pivot 3 at the latest
    bad[-1, 0, 0] = torch.nan
    bad = bad.reshape(a.shape)
    _, info = _kalman_kernel.cholesky(bad)
    _, lapack_info = torch.linalg.cholesky_ex(bad)
    assert torch.equal(info, lapack_info) and int(info.reshape(-1)[0]) in (1, 2, 3, 4)


def test_robust_cholesky_uses_the_kernel_where_it_applies(kernel, monkeypatch):
    """float64 CPU without gradients: the kernel; float32, or a matrix that needs gradients:
    torch (which differentiates); the jittered retry of an indefinite matrix still works."""
    from bcr_torch.inference import _linalg

    calls = []
    real = _kalman_kernel.cholesky
    monkeypatch.setattr(_kalman_kernel, "cholesky", lambda a: calls.append(1) or real(a))
    a = _spd((4,), 6, seed=0)
    torch.testing.assert_close(_linalg.robust_cholesky(a, kernel="cpp"),
                               torch.linalg.cholesky(a), rtol=1e-12, atol=1e-13)
    assert calls == [1]
    _linalg.robust_cholesky(a.float(), kernel="cpp")
    leaf = a.clone().requires_grad_()
    _linalg.robust_cholesky(leaf, kernel="cpp").sum().backward()
    assert calls == [1] and leaf.grad is not None
    with torch.no_grad():
        _linalg.robust_cholesky(leaf, kernel="cpp")
    assert calls == [1, 1]
    singular = torch.ones(2, 3, 3, dtype=F64)  # rank one: positive semi-definite
    factor = _linalg.robust_cholesky(singular, kernel="cpp")
    assert bool(torch.isfinite(factor).all())
    torch.testing.assert_close(factor @ factor.mT, singular, rtol=0, atol=1e-5)


def test_compiled_draw_is_mean_plus_factor_times_z(kernel):
    """Against numpy: mean + cholesky(cov) z per run; NaN and LAPACK's info for a run whose
    covariance has no factor."""
    batch, d = (2, 3), 24
    cov = _spd(batch, d, seed=1)
    gen = torch.Generator().manual_seed(2)
    mean = torch.randn(*batch, d, generator=gen, dtype=F64)
    z = torch.randn(*batch, d, generator=gen, dtype=F64)
    w, info = _kalman_kernel.gaussian_draw(mean, cov, z)
    expected = mean.numpy() + np.einsum("...ij,...j->...i", np.linalg.cholesky(cov.numpy()),
                                        z.numpy())
    assert w.shape == mean.shape and bool((info == 0).all())
    np.testing.assert_allclose(w.numpy(), expected, rtol=1e-12, atol=1e-13)
    cov[1, 2, 0, 0] = -1.0
    w, info = _kalman_kernel.gaussian_draw(mean, cov, z)
    assert int(info[1, 2]) == 1 and int(info.sum()) == 1
    assert bool(w[1, 2].isnan().all()) and bool(torch.isfinite(w[0]).all())


def test_a_draw_from_an_indefinite_covariance_takes_the_jittered_factor(kernel):
    """Where round-off made one run's covariance slightly indefinite, sample() falls back to
    robust_cholesky (jitter) for the batch: finite draws, the other runs as numpy's."""
    model, _, _ = _problem((3,), 2, 2, 1)
    f = _filter(model, (3,), None, kernel="cpp")
    cov = _spd((3,), 4, seed=3)
    evals, evecs = torch.linalg.eigh(cov[1])
    evals[0] = -1e-13 * evals[-1]  # indefinite by round-off
    cov[1] = evecs @ torch.diag(evals) @ evecs.T
    f._state["cov"] = cov
    assert int(_kalman_kernel.cholesky(cov)[1][1]) != 0  # the compiled draw cannot take it
    draw = f.sample(torch.Generator().manual_seed(0))
    z = torch.randn(3, 4, generator=torch.Generator().manual_seed(0), dtype=F64)
    assert bool(torch.isfinite(draw).all())
    for run in (0, 2):
        expected = np.linalg.cholesky(cov[run].numpy()) @ z[run].numpy()
        np.testing.assert_allclose(draw[run].numpy(), expected, rtol=1e-12, atol=1e-14)


class _CountingDrift(inf.RandomWalkDrift):
    """A stateless drift whose adapt() has a side effect (a count)."""

    calls = 0

    def adapt(self, state, mean_shift):
        type(self).calls += 1
        return state


class _ClampedDrift(inf.RobbinsMonroDrift):
    """Robbins-Monro with a changed adapt(): the fused step must not replace it."""

    def adapt(self, state, mean_shift):
        return {"drift_cov": torch.full_like(state["drift_cov"], 0.0)
                + 0.5 * torch.eye(mean_shift.shape[-1], dtype=mean_shift.dtype)}


class _InfiniteWhereStillDrift(inf.Drift):
    """A stateful drift whose adapted covariance is inf where a run's mean did not move."""

    def initial_state(self, batch_shape, param_dim, dtype, device):
        return {"drift_cov": 1e-3 * torch.eye(param_dim, dtype=dtype).expand(
            *batch_shape, param_dim, param_dim).clone()}

    def covariance(self, state):
        return state["drift_cov"]

    def adapt(self, state, mean_shift):
        still = (mean_shift == 0).all(-1)[..., None, None]
        return {"drift_cov": torch.where(still, torch.inf, state["drift_cov"])}


def _filter_with(model, batch, drift):
    d = model.param_dim
    return inf.KalmanFilter(model, torch.zeros(d, dtype=F64), torch.eye(d, dtype=F64),
                            drift=drift, batch_shape=batch)


def test_a_custom_drift_is_adapted_and_tested_on_every_backend(backend):
    """The fused step adapts plain Robbins-Monro only: a subclass's adapt() runs, a stateless
    drift's adapt() is called, and a custom drift's non-finite adaptation rejects its run
    (ok False, state kept), as on the torch step."""
    model, z, y = _problem((3,), 2, 3, 2, seed=4)
    d = model.param_dim
    f = _filter_with(model, (3,), _ClampedDrift(1e-3 * torch.eye(d, dtype=F64)))
    f.update(y[0], z[0])
    torch.testing.assert_close(f._state["drift_cov"],
                               0.5 * torch.eye(d, dtype=F64).expand(3, d, d))
    _CountingDrift.calls = 0
    f = _filter_with(model, (3,), _CountingDrift(1e-3 * torch.eye(d, dtype=F64)))
    f.update(y[0], z[0])
    f.update(y[1], z[1])
    assert _CountingDrift.calls == 2
    f = _filter_with(model, (3,), _InfiniteWhereStillDrift())
    before = f.mean.clone()
    zero_z, zero_y = z[0].clone(), y[0].clone()
    zero_z[1], zero_y[1] = 0.0, 0.0  # run 1 learns nothing: its mean shift is 0
    f.update(zero_y, zero_z)
    assert f.ok.tolist() == [True, False, True]
    assert torch.equal(f.mean[1], before[1])
    assert bool(torch.isfinite(f._state["drift_cov"]).all())


def test_a_matrix_without_a_factor_gets_lapacks_partial_factor(kernel):
    """cholesky_ex (robust_cholesky's first try) gives a matrix without a factor LAPACK's
    partial factor and info, so a covariance that no jitter fixes gives the same numbers as
    before the compiled factorisation; the other matrices keep the compiled factor they get
    alone (a run never depends on its neighbours)."""
    from bcr_torch.inference import _linalg

    a = _spd((3,), 5, seed=6)
    a[1, 1, 1] = -4.0
    factor, info = _linalg.cholesky_ex(a, "cpp")
    lapack, lapack_info = torch.linalg.cholesky_ex(a)
    assert torch.equal(info, lapack_info) and int(info[1]) != 0
    assert torch.equal(factor[1], lapack[1])
    for run in (0, 2):
        assert torch.equal(factor[run], _kalman_kernel.cholesky(a[run])[0])
        torch.testing.assert_close(factor[run], lapack[run], rtol=1e-12, atol=1e-13)


def test_a_neighbours_fallback_leaves_a_runs_draw_bit_equal(kernel):
    """Only the run without a factor takes the jittered fallback (d = 24, where another
    summation order shows): the others' draws are bit-equal to their draws alone."""
    model, _, _ = _problem((3,), 4, 6, 1)
    f = _filter(model, (3,), None, kernel="cpp")
    cov = _spd((3,), 24, seed=8)
    evals, evecs = torch.linalg.eigh(cov[1])
    evals[0] = -1e-13 * evals[-1]
    cov[1] = evecs @ torch.diag(evals) @ evecs.T
    f._state["cov"] = cov
    draw = f.sample(torch.Generator().manual_seed(0))
    z = torch.randn(3, 24, generator=torch.Generator().manual_seed(0), dtype=F64)
    assert bool(torch.isfinite(draw).all())
    for run in (0, 2):
        alone = _kalman_kernel.gaussian_draw(f.mean[run], cov[run], z[run])[0]
        assert torch.equal(draw[run], alone)


def test_the_kernel_cache_key_covers_flags_and_compiler(tmp_path, monkeypatch):
    """A library built with other flags or another compiler is never loaded as this one."""
    import os

    from bcr_torch.support import cpp_build as _cpp_build

    source = tmp_path / "k.cpp"
    source.write_text("// a kernel\n")
    monkeypatch.setenv("BCR_TORCH_CACHE", str(tmp_path / "cache"))
    before = os.environ.get("CXX")
    try:
        _cpp_build._compiler_identity.cache_clear()
        plain = _cpp_build.cache_dir(source, "k")
        os.environ["CXX"] = "another-compiler-that-is-not-here"
        _cpp_build._compiler_identity.cache_clear()
        other_compiler = _cpp_build.cache_dir(source, "k")
        monkeypatch.setattr(_cpp_build, "CFLAGS", ("-O0",))
        other_flags = _cpp_build.cache_dir(source, "k")
    finally:
        if before is None:
            os.environ.pop("CXX", None)
        else:
            os.environ["CXX"] = before
        _cpp_build._compiler_identity.cache_clear()  # the real compiler for later loads
    assert len({plain, other_compiler, other_flags}) == 3


@pytest.mark.parametrize("torch_threads", [2, 4])
def test_the_compiled_step_under_several_threads_and_concurrent_callers(kernel, torch_threads):
    """With several torch threads, and from four Python threads at once (each its own
    filter), the compiled step gives the bits of one thread, run alone."""
    import concurrent.futures

    batch = (16,)
    problems = [_problem(batch, 3, 4, 30, seed=seed) for seed in range(4)]
    alone = [_run("cpp", model, z, y, batch, "rm") for model, z, y in problems]
    previous = torch.get_num_threads()
    torch.set_num_threads(torch_threads)
    try:
        with concurrent.futures.ThreadPoolExecutor(4) as pool:
            together = list(pool.map(lambda p: _run("cpp", *p, batch, "rm"), problems))
    finally:
        torch.set_num_threads(previous)
    for a, b in zip(alone, together, strict=True):
        assert torch.equal(a.mean, b.mean) and torch.equal(a.covariance, b.covariance)
        assert torch.equal(a._state["drift_cov"], b._state["drift_cov"])
