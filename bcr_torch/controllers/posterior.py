"""How a learning controller builds its posterior: backend, prior and drift, as plain data.

The spec is a plain, picklable dataclass so an experiment config maps onto it one to one and a
sweep can ship it to another process.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field

import torch

from bcr_torch.errors import InputError
from inference import BACKENDS, Filter, RandomWalkDrift, RobbinsMonroDrift, make_filter

DRIFTS = ("robbins_monro", "random_walk", "none")
# Constructor arguments every backend shares; the rest are its options.
_FILTER_ARGS = ("self", "model", "prior_mean", "prior_cov", "drift", "batch_shape")


@dataclass
class PosteriorSpec:
    """Backend, Gaussian prior ``N(prior_mean, prior_std^2 I)`` and drift of the parameters.

    Attributes:
        backend: ``kalman``, ``ukf``, ``pf`` or ``svi`` (see ``inference.BACKENDS``).
        prior_mean: scalar for every parameter, or a list of ``param_dim`` numbers.
        prior_std: prior standard deviation of every parameter.
        drift: ``robbins_monro`` (the paper's adaptive Omega), ``random_walk`` (fixed Omega)
            or ``none`` (static parameters).
        drift_std: standard deviation of the initial (or fixed) drift per step.
        alpha: Robbins-Monro step size (the paper: 0.05).
        options: keyword options of the backends, either one table per backend
            (``{"ukf": {"preset": "unweighted"}, "pf": {"num_particles": 1000}}``: switching
            ``backend`` picks that backend's table, so ``--backend`` is one flag) or a flat
            table for ``backend`` alone (``{"preset": "unweighted"}``).
    """

    backend: str = "kalman"
    prior_mean: float | list[float] = 0.0
    prior_std: float = 1.0
    drift: str = "robbins_monro"
    drift_std: float = 1e-3
    alpha: float = 0.05
    options: dict = field(default_factory=dict)

    def backend_options(self) -> dict:
        """The options for ``backend``, checked against its constructor's parameters."""
        if self.backend not in BACKENDS:
            raise InputError(f"posterior.backend must be one of {', '.join(BACKENDS)}; "
                             f"got {self.backend!r}")
        tables = self.options
        if not (tables and set(tables) <= set(BACKENDS)):
            tables = {self.backend: tables}  # a flat table is the active backend's
        for backend, options in tables.items():
            if not isinstance(options, dict):
                raise InputError(f"posterior.options.{backend} must be a table of options, "
                                 f"got {options!r}")
            params = inspect.signature(BACKENDS[backend].__init__).parameters
            valid = [p for p in params if p not in _FILTER_ARGS]
            for name in options:
                if name not in valid:
                    raise InputError(f"posterior.options: backend {backend!r} has no option "
                                     f"{name!r}; valid: {', '.join(valid)}")
        return dict(tables.get(self.backend, {}))

    def build(self, model, batch: int, dtype: torch.dtype) -> Filter:
        """The filter for ``batch`` runs of ``model`` (an ``inference.ObservationModel``)."""
        d = model.param_dim
        mean = torch.as_tensor(self.prior_mean, dtype=dtype)
        mean = mean.expand(d).clone() if mean.dim() == 0 else mean
        cov = self.prior_std**2 * torch.eye(d, dtype=dtype)
        omega = self.drift_std**2 * torch.eye(d, dtype=dtype)
        drift = {"robbins_monro": lambda: RobbinsMonroDrift(omega, self.alpha),
                 "random_walk": lambda: RandomWalkDrift(omega),
                 "none": lambda: None}[self.drift]()
        return make_filter(self.backend, model, mean, cov, drift, (batch,),
                           **self.backend_options())
