"""Plants: shapes, the paper's constructors, frozen noise, singular noise, bad input."""

import re

import numpy as np
import pytest
import torch

from bcr_torch import InputError, LinearGaussianPlant, massless_particle, point_mass, random_plants


def test_point_mass_matches_the_paper():
    plant = point_mass()
    assert plant.F[0, 1] == 0.01 and plant.F[2, 3] == 0.01
    assert plant.G[1, 0] == 0.01 and plant.G[3, 1] == 0.01
    assert torch.allclose(torch.diag(plant.noise_cov),
                          0.1 * torch.tensor([0, 0.25, 0, 0.25], dtype=torch.float64))
    assert plant.state_dim == 4 and plant.control_dim == 2


def test_singular_noise_leaves_noiseless_rows_exact():
    plant = point_mass()
    noise = plant.sample_noise((1000,), torch.Generator().manual_seed(0))
    assert noise.shape == (1000, 4)
    assert bool((noise[:, [0, 2]] == 0).all())
    var = noise[:, [1, 3]].var(0)
    # 1000 samples: relative s.e. of a variance is sqrt(2/1000) = 4.5%; allow 4 s.e.
    assert torch.allclose(var, torch.full((2,), 0.1 * 0.25, dtype=torch.float64), rtol=0.18)


def test_same_seed_same_noise():
    plant = point_mass()
    a = plant.sample_noise((7,), torch.Generator().manual_seed(3))
    b = plant.sample_noise((7,), torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_random_plants_batch_and_range():
    plants = random_plants((10,), 4, 2, torch.Generator().manual_seed(1))
    assert plants.F.shape == (10, 4, 4) and plants.G.shape == (10, 4, 2)
    assert bool(((plants.F >= 0) & (plants.F <= 1)).all())
    again = random_plants((10,), 4, 2, torch.Generator().manual_seed(1))
    assert torch.equal(plants.F, again.F)


def test_step_is_batched():
    plants = random_plants((3,), 2, 1, torch.Generator().manual_seed(2))
    x, u = torch.ones(3, 2, dtype=torch.float64), torch.ones(3, 1, dtype=torch.float64)
    nxt = plants.step(x, u, torch.zeros(3, 2, dtype=torch.float64))
    expected = plants.F.sum(-1) + plants.G.sum(-1)
    assert torch.allclose(nxt, expected)


@pytest.mark.parametrize("shared", [True, False])
def test_step_is_the_linear_model_in_numpy(shared):
    """``F x + G u + noise`` against numpy, for one plant shared by every run (the fused
    path) and for one plant per run."""
    gen = torch.Generator().manual_seed(4)
    plants = random_plants(() if shared else (5,), 3, 2, gen)
    x = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    u = torch.randn(5, 2, generator=gen, dtype=torch.float64)
    noise = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    F, G = (np.broadcast_to(t.numpy(), (5, *t.shape[-2:])) for t in (plants.F, plants.G))
    expected = (np.einsum("bij,bj->bi", F, x.numpy()) + np.einsum("bij,bj->bi", G, u.numpy())
                + noise.numpy())
    np.testing.assert_allclose(plants.step(x, u, noise).numpy(), expected, rtol=1e-14,
                               atol=1e-15)


def test_step_broadcasts_and_promotes_like_the_formula():
    """Shapes and dtypes the fused path does not take go through F x + G u + noise."""
    plant = point_mass()
    x, u = torch.ones(5, 4, dtype=torch.float64), torch.ones(1, 2, dtype=torch.float64)
    noise = torch.zeros(5, 4, dtype=torch.float32)
    expected = plant.mean_next(x, u.expand(5, 2))
    assert torch.equal(plant.step(x, u, noise), expected)
    assert plant.step(x[:1], u, noise.double()).shape == (5, 4)


def test_massless_particle_is_identity():
    p = massless_particle()
    assert torch.equal(p.F, torch.eye(2, dtype=torch.float64))
    assert torch.equal(p.G, torch.eye(2, dtype=torch.float64))


def test_bad_input():
    eye = torch.eye(2, dtype=torch.float64)
    with pytest.raises(InputError, match="noise_cov must be positive semi-definite"):
        LinearGaussianPlant(eye, eye, -eye)
    with pytest.raises(InputError, match=r"G must have shape \(\*batch, 2, m\)"):
        LinearGaussianPlant(eye, torch.ones(3, 1, dtype=torch.float64), eye)
    with pytest.raises(InputError, match="dt must be positive"):
        point_mass(dt=0)


def test_numpy_arrays_and_lists_are_accepted_as_float64():
    import numpy as np

    from bcr_torch.systems.tasks import LQTask

    F = np.array([[1.0, 0.1], [0.0, 1.0]])
    plant = LinearGaussianPlant(F, [[0.0], [0.1]], np.eye(2, dtype=np.float32))
    assert all(t.dtype == torch.float64 for t in (plant.F, plant.G, plant.noise_cov))
    assert torch.equal(plant.F, torch.from_numpy(F))
    task = LQTask(plant, np.eye(2), [[1.0]], num_runs=2, trial_length=5)
    assert task.Q.dtype == torch.float64 and task.R.shape == (1, 1)
    with pytest.raises(InputError, match=r"Q must be a \(2, 2\) matrix .* got the number 1.0"):
        LQTask(plant, 1.0, [[1.0]], num_runs=2, trial_length=5)
    with pytest.raises(InputError, match=r"R must have shape \(\*batch, 1, 1\)"):
        LQTask(plant, np.eye(2), np.eye(2), num_runs=2, trial_length=5)
    with pytest.raises(TypeError, match="G must be a torch.Tensor, numpy array or nested list"):
        LinearGaussianPlant(F, "G", np.eye(2))


def test_from_statespace_discretises_by_zero_order_hold_like_python_control():
    control = pytest.importorskip("control")
    import numpy as np

    dt = 0.1
    continuous = control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], np.eye(2), 0)
    plant = LinearGaussianPlant.from_statespace(continuous, 0.01 * np.eye(2), dt=dt)
    # The double integrator's ZOH in closed form, and python-control's own c2d.
    np.testing.assert_allclose(plant.F.numpy(), [[1.0, dt], [0.0, 1.0]], atol=1e-14)
    np.testing.assert_allclose(plant.G.numpy(), [[dt**2 / 2], [dt]], atol=1e-14)
    reference = control.c2d(continuous, dt, "zoh")
    np.testing.assert_allclose(plant.F.numpy(), reference.A, atol=1e-13)
    np.testing.assert_allclose(plant.G.numpy(), reference.B, atol=1e-13)
    discrete = plant.to_statespace(dt=dt)
    assert discrete.dt == dt
    again = LinearGaussianPlant.from_statespace(discrete, plant.noise_cov)
    assert torch.equal(again.F, plant.F) and torch.equal(again.G, plant.G)
    # The sampling time survives both ways without being passed again.
    assert plant.dt == dt and again.dt == dt
    assert plant.to_statespace().dt == dt and again.to_statespace().dt == dt
    assert LinearGaussianPlant(plant.F, plant.G, plant.noise_cov).to_statespace().dt is True
    with pytest.raises(InputError, match="dt: expected a positive number"):
        LinearGaussianPlant(plant.F, plant.G, plant.noise_cov, dt=-1.0)
    K = np.array([[1.0, 1.5]])
    closed = plant.to_statespace(K, dt=dt)
    np.testing.assert_allclose(closed.A, plant.F.numpy() - plant.G.numpy() @ K)
    with pytest.raises(InputError, match="continuous-time .* pass dt"):
        LinearGaussianPlant.from_statespace(continuous, np.eye(2))
    with pytest.raises(InputError, match="disagrees with the discrete sys.dt"):
        LinearGaussianPlant.from_statespace(discrete, np.eye(2), dt=0.2)
    with pytest.raises(InputError, match=r"K must have shape \(1, 2\)"):
        plant.to_statespace(np.eye(2))


def test_a_continuous_linear_plant_in_toml_is_sampled_by_zero_order_hold():
    import numpy as np

    from bcr_torch.errors import ConfigError
    from bcr_torch.running.config import load_config
    from bcr_torch.running.experiment import build_task

    over = ["plant.F=[[0.0, 1.0], [0.0, 0.0]]", "plant.G=[[0.0], [1.0]]", "plant.dt=0.1",
            "plant.noise_cov=[[0.01, 0], [0, 0.01]]", "plant.continuous=true", "runs=2"]
    task = build_task(load_config("laplacian", over))
    np.testing.assert_allclose(task.plant.F.numpy(), [[1.0, 0.1], [0.0, 1.0]], atol=1e-14)
    np.testing.assert_allclose(task.plant.G.numpy(), [[0.005], [0.1]], atol=1e-14)
    with pytest.raises(ConfigError, match="plant.continuous = true is for type"):
        load_config("pointmass", ["plant.continuous=true"])


def test_trial_length_zero_is_one_episode_as_in_a_config():
    from bcr_torch.systems.tasks import LQTask

    plant = LinearGaussianPlant(np.eye(1) * 0.5, [[1.0]], [[0.01]])
    task = LQTask(plant, [[1.0]], [[1.0]], num_runs=2, trial_length=0)
    assert task.trial_length > 10**15
    with pytest.raises(InputError, match="trial_length must be an integer >= 0"):
        LQTask(plant, [[1.0]], [[1.0]], num_runs=2, trial_length=-1)


def test_a_plant_without_states_or_inputs_is_refused():
    eye = torch.eye(2, dtype=torch.float64)
    empty = torch.zeros(0, 0, dtype=torch.float64)
    with pytest.raises(InputError, match=r"F: expected at least one state \(n >= 1\)"):
        LinearGaussianPlant(empty, torch.zeros(0, 1, dtype=torch.float64), empty)
    with pytest.raises(InputError, match=r"G: expected at least one input \(m >= 1\), got "
                                         r"shape \(2, 0\)"):
        LinearGaussianPlant(eye, torch.zeros(2, 0, dtype=torch.float64), eye)


def test_a_statespace_without_inputs_is_refused_naming_sys_b():
    control = pytest.importorskip("control")
    sys = control.ss(np.eye(2), np.zeros((2, 0)), np.eye(2), np.zeros((2, 0)), True)
    with pytest.raises(InputError, match=r"sys.B: expected at least one input"):
        LinearGaussianPlant.from_statespace(sys, np.eye(2))


def test_half_precision_is_refused_before_the_cholesky():
    """float16 used to end in cholesky's NotImplementedError."""
    for dtype in (torch.float16, torch.bfloat16):
        eye = torch.eye(2, dtype=dtype)
        with pytest.raises(InputError, match=f"F, G and noise_cov: expected dtype torch.float32 "
                                             f"or torch.float64, got {dtype}"):
            LinearGaussianPlant(eye, eye, eye)
    eye = torch.eye(2, dtype=torch.float32)
    assert LinearGaussianPlant(eye, eye, eye).dtype == torch.float32


def test_step_names_an_argument_of_the_wrong_shape():
    plant, gen = point_mass(), torch.Generator().manual_seed(0)
    x, noise = torch.zeros(3, 4, dtype=torch.float64), plant.sample_noise((3,), gen)
    for u in (torch.zeros(3, 3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)):
        with pytest.raises(InputError, match=r"u: expected shape \(\*batch, 2\) for this plant "
                                             r"\(n = 4, m = 2\), got " + re.escape(
                                                 str(tuple(u.shape)))):
            plant.step(x, u, noise)
    with pytest.raises(InputError, match=r"x: expected shape \(\*batch, 4\)"):
        plant.step(x[:, :3], torch.zeros(3, 2, dtype=torch.float64), noise)
    assert plant.step(x, torch.zeros(3, 2, dtype=torch.float64), noise).shape == (3, 4)


def test_a_task_refuses_what_is_not_a_plant_or_not_float():
    from bcr_torch.systems.nonlinear import log_normal_plant, pendulum_dynamics
    from bcr_torch.systems.tasks import LQTask

    with pytest.raises(InputError, match="plant: expected a plant .* got str"):
        LQTask("plant", np.eye(4), np.eye(2), num_runs=2)
    half = log_normal_plant(pendulum_dynamics(0.05), (1.0, 1.0, 0.1), ("m", "l", "b"), 2, 2,
                            torch.Generator().manual_seed(0), 5.0, 0.01, 0.3, torch.float16)
    with pytest.raises(InputError, match="plant: expected dtype torch.float32 or torch.float64"):
        LQTask(half, np.eye(2), np.eye(1), num_runs=2)


def test_a_task_too_large_for_memory_is_refused_by_the_clis_estimate(monkeypatch):
    """num_runs = 10^9 used to allocate 32 GB at simulate time, 10^30 to be a TypeError."""
    from bcr_torch import memory as resources
    from bcr_torch.systems.tasks import LQTask

    monkeypatch.setattr(resources, "available_memory", lambda: 16 * 2**30)
    eye4, eye2 = np.eye(4), np.eye(2)
    for runs in (10**9, 10**30):
        with pytest.raises(resources.MemoryRefused, match=rf"num_runs = {runs} runs with n = 4 "
                                                          r"states .* GiB are available"):
            LQTask(point_mass(), eye4, eye2, num_runs=runs)
    # The task's share of the CLI's estimate: one model and its Riccati solve per run, less
    # the interpreter's base (already in use, so outside what is available).
    need = resources.estimate_bytes(10**6, 4, models=1) - resources._BASE_BYTES
    assert resources.check_task_memory(10**6, 4, 2) == need < 16 * 2**30
    LQTask(point_mass(), eye4, eye2, num_runs=10**6)  # refused only where it cannot fit
