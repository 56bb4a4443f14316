"""Named backends (like torchdiffeq's ``SOLVERS``), in the project's one :class:`Registry`."""

from __future__ import annotations

from bcr_torch.support.registry import Registry

from .base import Filter
from .errors import InferenceInputError
from .kalman import KalmanFilter
from .ngvi import NaturalGradientFilter
from .particle import ParticleFilter
from .svi import SVIFilter
from .ukf import UnscentedKalmanFilter

__all__ = ["BACKENDS", "make_filter"]

BACKENDS: Registry[type[Filter]] = Registry("backend", InferenceInputError, {
    "kalman": KalmanFilter,
    "ukf": UnscentedKalmanFilter,
    "pf": ParticleFilter,
    "svi": SVIFilter,
    "ngvi": NaturalGradientFilter,
})


def make_filter(name: str, model, prior_mean, prior_cov, drift=None, batch_shape=None, **options):
    """Build the backend called ``name`` (one of :data:`BACKENDS`) with its options.

    Example: the posterior of theta in ``y = H theta + noise`` after one observation, for a
    batch of three runs (every backend takes the same arguments; ``pf`` here with 500
    particles, an option only it declares).

        >>> import torch
        >>> from bcr_torch.inference import KroneckerObservation, make_filter
        >>> model = KroneckerObservation(0.1 * torch.eye(1, dtype=torch.float64), 1, 2)
        >>> f = make_filter("kalman", model, torch.zeros(2), torch.eye(2), batch_shape=(3,))
        >>> f.update(torch.ones(3, 1), torch.ones(3, 2))
        >>> f.mean.shape, f.covariance.shape, bool(f.ok.all())
        (torch.Size([3, 2]), torch.Size([3, 2, 2]), True)
        >>> make_filter("pf", model, torch.zeros(2), torch.eye(2), num_particles=500).name
        'pf'
        >>> make_filter("kalman", model, torch.zeros(2), torch.eye(2), num_particles=500)
        Traceback (most recent call last):
        ...
        bcr_torch.errors.InferenceInputError: num_particles: backend 'kalman' has no ...
    """
    return BACKENDS.lookup(name)(model, prior_mean, prior_cov, drift, batch_shape, **options)
