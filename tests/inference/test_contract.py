"""The protocol every backend must satisfy, over batch shapes and dtypes (one shared class)."""

from __future__ import annotations

import dataclasses
import math

import bcr_torch.inference as inf
import pytest
import torch
from bcr_torch.inference import BACKENDS, InferenceInputError, RobbinsMonroDrift, make_filter

from tests.inference.helpers import information_form_posterior, random_linear_problem

D, K = 3, 2
SMALL_OPTIONS = {"kalman": {}, "ukf": {}, "pf": {"num_particles": 64},
                 "svi": {"num_samples": 4, "num_steps": 2, "elbo_draws": 2},
                 "ngvi": {"num_samples": 4}}


@pytest.fixture(params=sorted(BACKENDS))
def backend(request):
    return request.param


@pytest.fixture(params=[(), (3,), (2, 3)], ids=["batch()", "batch(3)", "batch(2,3)"])
def batch(request):
    return request.param


@pytest.fixture(params=[torch.float64, torch.float32], ids=["f64", "f32"])
def dtype(request):
    return request.param


class TestFilterContract:
    """Shapes, masks, validation, checkpointing and determinism for every backend."""

    def build(self, backend, batch, dtype, drift=True):
        model, contexts, observations = random_linear_problem(D, K, 4, batch, dtype=dtype)
        rm = RobbinsMonroDrift(1e-3 * torch.eye(D, dtype=dtype), alpha=0.05) if drift else None
        f = make_filter(
            backend,
            model,
            torch.zeros(D, dtype=dtype),
            torch.eye(D, dtype=dtype),
            drift=rm,
            batch_shape=batch,
            **SMALL_OPTIONS[backend],
        )
        return f, contexts, observations

    def test_shapes(self, backend, batch, dtype):
        f, z, y = self.build(backend, batch, dtype)
        f.update(y[0], z[0])
        assert f.batch_shape == torch.Size(batch) and f.param_dim == D
        assert f.mean.shape == (*batch, D) and f.mean.dtype == dtype
        assert f.covariance.shape == (*batch, D, D)
        gen = torch.Generator().manual_seed(0)
        assert f.sample(gen).shape == (*batch, D)
        assert f.sample(gen, (5,)).shape == (5, *batch, D)
        assert f.sample(gen, (2, 4)).shape == (2, 4, *batch, D)
        cov = f.covariance.to(torch.float64)
        assert torch.allclose(cov, cov.mT)
        assert bool((torch.linalg.eigvalsh(cov) > 0).all())

    def test_mask_leaves_runs_untouched(self, backend, batch, dtype):
        if not batch:
            pytest.skip("needs at least two runs")
        f, z, y = self.build(backend, batch, dtype)
        f.update(y[0], z[0])
        before = f.state_dict()
        mask = torch.zeros(batch, dtype=torch.bool)
        mask.view(-1)[0] = True
        y_bad = y[1].clone()
        y_bad.view(-1, K)[1:] = float("nan")  # masked-out runs may carry garbage
        f.load_state_dict(before)
        mean_before = f.mean.clone()
        f.update(y_bad, z[1], mask=mask)
        for key, old in before["state"].items():
            assert torch.equal(f.state_dict()["state"][key][~mask], old[~mask]), key
        assert not torch.equal(f.mean[mask], mean_before[mask])
        assert bool(f.ok.all())

    @pytest.mark.parametrize(
        "bad",
        ["obs_shape", "ctx_shape", "obs_nan", "ctx_inf", "mask_dtype", "mask_shape"],
    )
    def test_bad_input_raises_and_keeps_state(self, backend, batch, dtype, bad):
        f, z, y = self.build(backend, batch, dtype)
        f.update(y[0], z[0])
        before = f.state_dict()
        obs, ctx, mask = y[1].clone(), z[1].clone(), None
        if bad == "obs_shape":
            obs = torch.zeros(*batch, K + 1, dtype=dtype)
        elif bad == "ctx_shape":
            ctx = torch.zeros(*batch, 1, dtype=dtype)
        elif bad == "obs_nan":
            obs.view(-1)[0] = float("nan")
        elif bad == "ctx_inf":
            ctx.view(-1)[0] = float("inf")
        elif bad == "mask_dtype":
            mask = torch.ones(batch, dtype=torch.int64)
        else:
            mask = torch.ones(*batch, 7, dtype=torch.bool)
        name = {"obs": "observation", "ctx": "context", "mas": "mask"}[bad[:3]]
        with pytest.raises(InferenceInputError, match=name):
            f.update(obs, ctx, mask)
        after = f.state_dict()
        for key, value in before["state"].items():
            assert torch.equal(after["state"][key], value)
        assert _same_extra(before["extra"], after["extra"])

    def test_finite_inputs_whose_sum_overflows_are_not_refused(self, backend, batch, dtype):
        """The finiteness check sums first: a sum that overflows (every entry finite) must
        fall through to the entry-by-entry test, not raise."""
        f, z, y = self.build(backend, batch, dtype)
        obs = y[0].clone()
        obs.view(-1)[:2] = torch.finfo(dtype).max  # finite, their sum is not
        f.update(obs, z[0])  # no error; the runs it breaks are flagged in ok, not raised
        assert f.ok.shape == tuple(batch)

    def test_bad_prior_raises(self, backend, batch, dtype):
        f, _, _ = self.build(backend, batch, dtype)
        not_pd = -torch.eye(D, dtype=dtype)
        with pytest.raises(InferenceInputError, match="prior_cov"):
            make_filter(backend, f.model, torch.zeros(D, dtype=dtype), not_pd)
        with pytest.raises(InferenceInputError, match="prior_mean"):
            make_filter(backend, f.model, torch.zeros(D + 1, dtype=dtype), torch.eye(D))

    def test_state_dict_round_trip_is_exact(self, backend, batch, dtype):
        f, z, y = self.build(backend, batch, dtype)
        f.update(y[0], z[0])
        checkpoint = f.state_dict()
        f.update(y[1], z[1])
        f.update(y[2], z[2])
        expected_mean, expected_cov = f.mean.clone(), f.covariance.clone()
        g, _, _ = self.build(backend, batch, dtype)
        g.load_state_dict(checkpoint)
        g.update(y[1], z[1])
        g.update(y[2], z[2])
        assert torch.equal(g.mean, expected_mean)
        assert torch.equal(g.covariance, expected_cov)
        with pytest.raises(InferenceInputError, match="state_dict"):
            g.load_state_dict({"backend": "nope"})

    def test_load_state_dict_checks_every_part(self, backend, batch, dtype):
        f, z, y = self.build(backend, batch, dtype)
        good = f.state_dict()
        wrong_ok = {**good, "ok": torch.ones(7, dtype=torch.bool)}
        with pytest.raises(InferenceInputError, match="ok"):
            f.load_state_dict(wrong_ok)
        key = sorted(good["state"])[0]
        wrong_shape = {**good, "state": {**good["state"], key: torch.zeros(1, 2, 3)}}
        with pytest.raises(InferenceInputError, match=key):
            f.load_state_dict(wrong_shape)
        if good["extra"]:
            with pytest.raises(InferenceInputError, match="extra"):
                f.load_state_dict({**good, "extra": {}})
        f.update(y[0], z[0])  # the failed loads changed nothing: the filter still works
        assert bool(f.ok.all())

    def test_complex_and_empty_inputs_are_rejected(self, backend, batch, dtype):
        f, z, y = self.build(backend, batch, dtype)
        with pytest.raises(InferenceInputError, match="observation: expected real"):
            f.update(y[0].to(torch.complex128), z[0])
        with pytest.raises(InferenceInputError, match="batch_shape"):
            make_filter(backend, f.model, torch.zeros(D, dtype=dtype), torch.eye(D, dtype=dtype),
                        batch_shape=(0,), **SMALL_OPTIONS[backend])

    def test_extreme_context_flags_only_its_run(self, backend, batch, dtype):
        """One run fed a huge finite context is flagged (``ok`` False) and keeps its state;
        the other runs end exactly as in a batch without it, and later updates never raise.

        The particle filter's extra tempering stages for the flagged run draw from the shared
        generator, so its other runs see other random numbers: for it the test checks that
        they stay ok and finite instead of bit-equal."""
        if not batch:
            pytest.skip("needs at least two runs")
        huge = 1e200 if dtype == torch.float64 else 1e30  # finite, S overflows to inf
        clean, z, y = self.build(backend, batch, dtype)
        poisoned, _, _ = self.build(backend, batch, dtype)
        others = torch.ones(batch, dtype=torch.bool)
        others.view(-1)[1] = False
        for t in range(4):
            clean.update(y[t], z[t])
            ctx = z[t].clone()
            if t == 1:
                ctx.view(-1, ctx.shape[-1])[1] = huge
                before = poisoned.mean.clone()
            poisoned.update(y[t], ctx)
            if t == 1:
                assert not bool(poisoned.ok.view(-1)[1]) and bool(poisoned.ok[others].all())
                assert torch.equal(poisoned.mean.view(-1, D)[1], before.view(-1, D)[1])
        assert bool(torch.isfinite(poisoned.mean).all())
        if backend == "pf":
            assert bool(poisoned.ok[others].all())
            return
        assert torch.equal(poisoned.mean[others], clean.mean[others])
        assert torch.equal(poisoned.covariance[others], clean.covariance[others])

    def test_determinism_with_fixed_generator(self, backend, batch, dtype):
        runs = []
        for _ in range(2):
            f, z, y = self.build(backend, batch, dtype)
            for t in range(3):
                f.update(y[t], z[t])
            runs.append((f.mean, f.sample(torch.Generator().manual_seed(5), (3,))))
        assert torch.equal(runs[0][0], runs[1][0])
        assert torch.equal(runs[0][1], runs[1][1])

    @pytest.mark.parametrize("shape", [(), (4,)], ids=["one", "sample(4)"])
    def test_temperature_scales_the_spread(self, backend, batch, dtype, shape):
        f, z, y = self.build(backend, batch, dtype)
        for t in range(3):
            f.update(y[t], z[t])
        draws = {T: f.sample(torch.Generator().manual_seed(7), shape, temperature=T)
                 for T in (0.0, 0.25, 1.0)}
        # T = 0 is the posterior mean itself, bit for bit; other T scale the same draw's
        # deviation from the mean by sqrt(T) (same generator: the same random numbers).
        assert torch.equal(draws[0.0], f.mean.expand_as(draws[1.0]))
        tol = {torch.float64: 1e-12, torch.float32: 1e-5}[dtype]
        torch.testing.assert_close(draws[0.25] - f.mean, 0.5 * (draws[1.0] - f.mean),
                                   rtol=tol, atol=tol)
        per_run = torch.full(batch, 0.25, dtype=dtype)  # one temperature per run
        torch.testing.assert_close(
            f.sample(torch.Generator().manual_seed(7), shape, temperature=per_run),
            draws[0.25], rtol=tol, atol=tol)

    @pytest.mark.parametrize("bad", [-0.5, float("nan"), float("inf"), "1", True])
    def test_bad_temperature_names_the_argument(self, backend, bad):
        f, _, _ = self.build(backend, (), torch.float64)
        with pytest.raises(InferenceInputError, match="temperature"):
            f.sample(torch.Generator().manual_seed(0), temperature=bad)


@pytest.mark.parametrize("backend", ["kalman", "pf"])
def test_tempered_draws_have_scaled_covariance(backend):
    """20000 draws at T = 0.3: their covariance is 0.3 times the posterior's (seeded; the
    tolerance is ~6 standard errors of a sample covariance entry)."""
    model, contexts, observations = random_linear_problem(D, K, 4, (), dtype=torch.float64)
    options = {"pf": {"num_particles": 4000}}.get(backend, {})
    f = make_filter(backend, model, torch.zeros(D, dtype=torch.float64),
                    torch.eye(D, dtype=torch.float64), **options)
    for t in range(3):
        f.update(observations[t], contexts[t])
    draws = f.sample(torch.Generator().manual_seed(3), (20000,), temperature=0.3)
    cov = torch.cov(draws.T)
    scale = f.covariance.diagonal().max()
    assert torch.allclose(cov, 0.3 * f.covariance, atol=6 * 0.3 * scale * (2 / 20000) ** 0.5)
    assert torch.allclose(draws.mean(0), f.mean, atol=6 * (0.3 * scale / 20000) ** 0.5)


def _same_extra(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_make_filter_lists_valid_names():
    model, _, _ = random_linear_problem(D, K, 1)
    with pytest.raises(InferenceInputError, match="kalman"):
        make_filter("nope", model, torch.zeros(D), torch.eye(D))


def test_kalman_rejects_nonlinear_model():
    from bcr_torch.inference import FunctionObservation, KalmanFilter

    model = FunctionObservation(lambda th, z: th[..., :1] ** 2, torch.eye(1), 2, 1)
    with pytest.raises(InferenceInputError, match="LinearObservation"):
        KalmanFilter(model, torch.zeros(2), torch.eye(2))


# ---------------------------------------------------------------- what broke once, per backend
def test_one_drift_object_serves_filters_of_two_dtypes(backend):
    """A drift shared by a float64 and a float32 filter (built in that order, updated in
    turn) gives each filter the numbers it gets with a drift of its own."""
    k, c = 2, 3
    d = k * c
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(d, d, generator=gen, dtype=torch.float64)
    omega = 1e-3 * a @ a.T / d

    def build(dtype, drift):
        model = inf.KroneckerObservation(0.1 * torch.eye(k, dtype=dtype), obs_dim=k,
                                         context_dim=c)
        return make_filter(backend, model, torch.zeros(d, dtype=dtype),
                           torch.eye(d, dtype=dtype), drift, (4,), **SMALL_OPTIONS[backend])

    shared = inf.RandomWalkDrift(omega)
    pair = [build(torch.float64, shared), build(torch.float32, shared)]
    alone = [build(torch.float64, inf.RandomWalkDrift(omega)),
             build(torch.float32, inf.RandomWalkDrift(omega))]
    for _ in range(3):
        y = torch.randn(4, k, generator=gen, dtype=torch.float64)
        z = torch.randn(4, c, generator=gen, dtype=torch.float64)
        for f in (*pair, *alone):
            f.update(y.to(f.dtype), z.to(f.dtype))
    for f, g in zip(pair, alone, strict=True):
        assert bool(f.ok.all()) and f.mean.dtype == g.mean.dtype
        assert torch.equal(f.mean, g.mean) and torch.equal(f.covariance, g.covariance)


EXACT_ON_LINEAR = {"kalman", "ukf", "ngvi"}  # exact posterior of a linear-Gaussian model


@pytest.mark.parametrize("noise_batch", [(2, 1), (1, 3), (2, 3)])
def test_a_batched_noise_covariance_lines_up_run_by_run(backend, noise_batch):
    """A noise covariance of batch (2, 1), (1, 3) or (2, 3) for runs (2, 3): each run sees its
    own R. The exact backends match the information-form posterior of every run with its own R
    (numpy); every backend gives the numbers of the same noise written out to (2, 3, k, k)."""
    batch, steps = (2, 3), 3
    base, z, y = random_linear_problem(D, K, steps, batch)
    scales = torch.linspace(0.2, 1.5, 6, dtype=torch.float64).reshape(batch)
    full_scales = scales[:, :1].expand(batch) if noise_batch == (2, 1) else \
        scales[:1, :].expand(batch) if noise_batch == (1, 3) else scales
    eye = torch.eye(K, dtype=torch.float64)
    given = (full_scales[:noise_batch[0], :noise_batch[1]])[..., None, None] * eye
    written_out = full_scales[..., None, None] * eye

    def run(noise):
        model = inf.LinearObservation(base.matrix_fn, noise, D, K, K * D)
        f = make_filter(backend, model, torch.zeros(D, dtype=torch.float64),
                        torch.eye(D, dtype=torch.float64), batch_shape=batch,
                        **SMALL_OPTIONS[backend])
        for t in range(steps):
            f.update(y[t], z[t])
        return f

    f, g = run(given), run(written_out)
    assert bool(f.ok.all()) and bool(torch.isfinite(f.mean).all())
    assert torch.allclose(f.mean, g.mean, rtol=0, atol=1e-12)
    assert torch.allclose(f.covariance, g.covariance, rtol=0, atol=1e-12)
    if backend in EXACT_ON_LINEAR:
        h = base.matrix_fn(z).numpy()
        for i in range(batch[0]):
            for j in range(batch[1]):
                mean, cov = information_form_posterior(
                    h[:, i, j], y[:, i, j].numpy(), written_out[i, j].numpy(),
                    torch.zeros(D).numpy(), torch.eye(D).numpy())
                assert torch.allclose(f.mean[i, j], torch.from_numpy(mean), atol=1e-8)
                assert torch.allclose(f.covariance[i, j], torch.from_numpy(cov), atol=1e-8)


def _number_options(backend):
    return [field.name for field in dataclasses.fields(BACKENDS[backend].Options)
            if isinstance(field.default, float)]


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_every_number_option_refuses_nan_and_inf(backend, value):
    """A NaN or infinite hyper-parameter is refused at construction, naming it (else every
    update may be rejected forever and the controller runs on its prior without a word)."""
    model, _, _ = random_linear_problem(D, K, 1)
    for name in _number_options(backend):
        with pytest.raises(InferenceInputError, match=name):
            make_filter(backend, model, torch.zeros(D), torch.eye(D), **{name: value})


def test_an_option_table_the_backend_does_not_declare_is_refused(backend):
    """An option written for another backend (the table of a TOML's ``[posterior.options]``)
    is an error naming it and this backend, never another backend's setting taken silently."""
    model, _, _ = random_linear_problem(D, K, 1)
    foreign = {name for other, cls in BACKENDS.items() if other != backend
               for name in cls.Options.names()} - set(BACKENDS[backend].Options.names())
    for name in sorted(foreign):
        with pytest.raises(InferenceInputError, match=f"{name}.*{backend}"):
            make_filter(backend, model, torch.zeros(D), torch.eye(D), **{name: 1})
