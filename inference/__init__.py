"""Generic Bayesian filtering of slowly drifting parameters (knows nothing about control).

One protocol, four backends: ``KalmanFilter`` (exact, linear models), ``UnscentedKalmanFilter``,
``ParticleFilter`` and ``SVIFilter``; see ``docs/inference.md``.
"""

from inference.base import Filter, GaussianFilter
from inference.drift import Drift, RandomWalkDrift, RobbinsMonroDrift
from inference.errors import InferenceInputError
from inference.kalman import KalmanFilter
from inference.models import FunctionObservation, LinearObservation, ObservationModel
from inference.particle import ParticleFilter, systematic_resample
from inference.registry import BACKENDS, make_filter
from inference.svi import SVIFilter
from inference.transforms import CholeskyTransform
from inference.ukf import SIGMA_POINT_PRESETS, UnscentedKalmanFilter

__all__ = [
    "BACKENDS",
    "SIGMA_POINT_PRESETS",
    "CholeskyTransform",
    "Drift",
    "Filter",
    "FunctionObservation",
    "GaussianFilter",
    "InferenceInputError",
    "KalmanFilter",
    "LinearObservation",
    "ObservationModel",
    "ParticleFilter",
    "RandomWalkDrift",
    "RobbinsMonroDrift",
    "SVIFilter",
    "UnscentedKalmanFilter",
    "make_filter",
    "systematic_resample",
]
