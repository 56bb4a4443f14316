"""Plants: shapes, the paper's constructors, frozen noise, singular noise, bad input."""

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
