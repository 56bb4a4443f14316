"""Generic Bayesian filtering of slowly drifting parameters (knows nothing about control).

One protocol, five backends: ``KalmanFilter`` (exact, linear models), ``UnscentedKalmanFilter``,
``ParticleFilter``, ``SVIFilter`` (Pyro SVI) and ``NaturalGradientFilter``; see
``docs/inference.md``.
"""

from inference.base import Filter, GaussianFilter
from inference.drift import Drift, RandomWalkDrift, RobbinsMonroDrift
from inference.errors import InferenceInputError
from inference.kalman import KalmanFilter
from inference.models import (
    FunctionObservation,
    KroneckerObservation,
    LinearObservation,
    ObservationModel,
)
from inference.ngvi import NaturalGradientFilter
from inference.particle import ParticleFilter, systematic_resample
from inference.particle_moves import MOVES, ExactGaussianMH, GaussianTarget, LiuWest, Move
from inference.registry import BACKENDS, make_filter
from inference.svi import SVIFilter
from inference.transforms import CholeskyTransform
from inference.ukf import SIGMA_POINT_PRESETS, UnscentedKalmanFilter

__all__ = [
    "BACKENDS",
    "MOVES",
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
    "NaturalGradientFilter",
    "ObservationModel",
    "ParticleFilter",
    "RandomWalkDrift",
    "RobbinsMonroDrift",
    "SVIFilter",
    "UnscentedKalmanFilter",
    "make_filter",
    "systematic_resample",
]
