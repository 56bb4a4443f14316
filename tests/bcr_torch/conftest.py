"""Small tasks shared by the control tests."""

import pytest
import torch

from bcr_torch import LinearGaussianPlant
from bcr_torch.systems.tasks import LQTask

F64 = torch.float64


@pytest.fixture
def scalar_task():
    """Eight runs of x' = a x + b u + noise with a in [0.9, 1.3), b = 1: small and fast."""
    a = torch.linspace(0.9, 1.3, 8, dtype=F64)[:, None, None]
    plant = LinearGaussianPlant(a, torch.ones(8, 1, 1, dtype=F64),
                                0.01 * torch.eye(1, dtype=F64))
    return LQTask(plant, torch.eye(1, dtype=F64), torch.eye(1, dtype=F64), num_runs=8,
                  trial_length=20, start="sphere", start_radius=1.0)
