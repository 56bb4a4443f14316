"""Generic Bayesian filtering of slowly drifting parameters (knows nothing about control).

One protocol, five backends: ``KalmanFilter`` (exact, linear models), ``UnscentedKalmanFilter``,
``ParticleFilter``, ``SVIFilter`` (Pyro SVI) and ``NaturalGradientFilter``; see
``docs/inference.md``.
"""

# The public names, imported on first use (PEP 562): importing the package (or one of its
# light modules, such as the kernel switch) does not load Pyro and every backend.
_EXPORTS = {
    "Filter": ".base",
    "GaussianFilter": ".base",
    "Drift": ".drift",
    "RandomWalkDrift": ".drift",
    "RobbinsMonroDrift": ".drift",
    "InferenceInputError": ".errors",
    "KalmanFilter": ".kalman",
    "FunctionObservation": ".models",
    "KroneckerObservation": ".models",
    "LinearObservation": ".models",
    "ObservationModel": ".models",
    "NaturalGradientFilter": ".ngvi",
    "NGVIOptions": ".ngvi",
    "BackendOptions": ".options",
    "ParticleFilter": ".particle",
    "ParticleOptions": ".particle",
    "systematic_resample": ".particle",
    "MOVES": ".particle_moves",
    "ExactGaussianMH": ".particle_moves",
    "GaussianTarget": ".particle_moves",
    "HistoryMH": ".particle_moves",
    "HistoryTarget": ".history",
    "LiuWest": ".particle_moves",
    "Move": ".particle_moves",
    "PROPOSALS": ".particle_proposals",
    "Bootstrap": ".particle_proposals",
    "Linearized": ".particle_proposals",
    "LocallyOptimal": ".particle_proposals",
    "Proposal": ".particle_proposals",
    "BACKENDS": ".registry",
    "make_filter": ".registry",
    "SVIFilter": ".svi",
    "SVIOptions": ".svi",
    "CholeskyTransform": ".transforms",
    "SIGMA_POINT_PRESETS": ".ukf",
    "UKFOptions": ".ukf",
    "UnscentedKalmanFilter": ".ukf",
}


__all__ = [
    "BACKENDS",
    "MOVES",
    "PROPOSALS",
    "BackendOptions",
    "SIGMA_POINT_PRESETS",
    "Bootstrap",
    "CholeskyTransform",
    "Drift",
    "ExactGaussianMH",
    "Filter",
    "FunctionObservation",
    "GaussianFilter",
    "GaussianTarget",
    "HistoryMH",
    "HistoryTarget",
    "InferenceInputError",
    "KalmanFilter",
    "KroneckerObservation",
    "LinearObservation",
    "Linearized",
    "LiuWest",
    "LocallyOptimal",
    "Move",
    "NGVIOptions",
    "NaturalGradientFilter",
    "ObservationModel",
    "ParticleFilter",
    "ParticleOptions",
    "Proposal",
    "RandomWalkDrift",
    "RobbinsMonroDrift",
    "SVIFilter",
    "SVIOptions",
    "UKFOptions",
    "UnscentedKalmanFilter",
    "make_filter",
    "systematic_resample",
]

from bcr_torch.support.lazy import lazy_exports  # noqa: E402

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
