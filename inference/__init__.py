"""Generic Bayesian filtering of slowly drifting parameters (knows nothing about control).

One protocol, five backends: ``KalmanFilter`` (exact, linear models), ``UnscentedKalmanFilter``,
``ParticleFilter``, ``SVIFilter`` (Pyro SVI) and ``NaturalGradientFilter``; see
``docs/inference.md``.
"""

from .base import Filter, GaussianFilter
from .drift import Drift, RandomWalkDrift, RobbinsMonroDrift
from .errors import InferenceInputError
from .kalman import KalmanFilter
from .models import (
    FunctionObservation,
    KroneckerObservation,
    LinearObservation,
    ObservationModel,
)
from .ngvi import NaturalGradientFilter, NGVIOptions
from .options import BackendOptions
from .particle import ParticleFilter, ParticleOptions, systematic_resample
from .particle_moves import MOVES, ExactGaussianMH, GaussianTarget, LiuWest, Move
from .registry import BACKENDS, make_filter
from .svi import SVIFilter, SVIOptions
from .transforms import CholeskyTransform
from .ukf import SIGMA_POINT_PRESETS, UKFOptions, UnscentedKalmanFilter

__all__ = [
    "BACKENDS",
    "MOVES",
    "BackendOptions",
    "SIGMA_POINT_PRESETS",
    "CholeskyTransform",
    "Drift",
    "ExactGaussianMH",
    "Filter",
    "FunctionObservation",
    "GaussianFilter",
    "GaussianTarget",
    "InferenceInputError",
    "KalmanFilter",
    "KroneckerObservation",
    "LinearObservation",
    "LiuWest",
    "Move",
    "NGVIOptions",
    "NaturalGradientFilter",
    "ObservationModel",
    "ParticleFilter",
    "ParticleOptions",
    "RandomWalkDrift",
    "RobbinsMonroDrift",
    "SVIFilter",
    "SVIOptions",
    "UKFOptions",
    "UnscentedKalmanFilter",
    "make_filter",
    "systematic_resample",
]
