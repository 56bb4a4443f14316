"""How a learning controller builds its posterior: backend, prior and drift, as plain data.

The spec is a plain, picklable dataclass so an experiment config maps onto it one to one and a
sweep can ship it to another process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from bcr_torch.errors import InputError
from bcr_torch.inference import BACKENDS, Filter, RandomWalkDrift, RobbinsMonroDrift, make_filter
from bcr_torch.support.registry import did_you_mean

DRIFTS = ("robbins_monro", "random_walk", "none")


@dataclass
class PosteriorSpec:
    """Backend, Gaussian prior ``N(prior_mean, diag(prior_std^2))`` and drift of the parameters.

    Attributes:
        backend: ``kalman``, ``ukf``, ``pf`` or ``svi`` (see ``inference.BACKENDS``).
        prior_mean: a number for every parameter, a list of ``param_dim`` numbers, or a matrix
            (list of lists) read row-major. For the indirect case the matrix is the nominal
            model ``[F0 G0]`` `(n, n+m)`: w = vec([F G]) row by row, so row i holds row i of
            F0 followed by row i of G0.
        prior_std: prior standard deviation: one number for every parameter, or per parameter
            as ``prior_mean`` is (a list or the ``[F0 G0]`` matrix, entries > 0): e.g. a tiny
            std on the F entries pins F to the nominal model and leaves only G to learn.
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
    prior_mean: float | list = 0.0
    prior_std: float | list = 1.0
    drift: str = "robbins_monro"
    drift_std: float = 1e-3
    alpha: float = 0.05
    options: dict = field(default_factory=dict)

    def __post_init__(self):
        # Checked here, not where the filter is built: a typo must fail before a run starts.
        self._check_names()
        self.backend_options(check_values=True)
        std, flat = self.prior_std, None
        if isinstance(std, (int, float, list)) and not isinstance(std, bool):
            try:
                flat = torch.as_tensor(std, dtype=torch.float64).reshape(-1)
            except (TypeError, ValueError, RuntimeError):  # ragged rows, words
                flat = None
        if flat is None or flat.numel() == 0 or not bool((torch.isfinite(flat)
                                                           & (flat > 0)).all()):
            if isinstance(std, (int, float)) and not isinstance(std, bool):
                raise InputError(f"posterior.prior_std must be > 0 and finite, got {std!r}")
            raise InputError(f"posterior.prior_std must be a number > 0 or a list (or matrix) "
                             f"of numbers > 0, all finite; got {std!r}")
        for name, value, low in (("drift_std", self.drift_std, ">= 0"),
                                 ("alpha", self.alpha, "> 0")):
            fits = isinstance(value, (int, float)) and not isinstance(value, bool) \
                and math.isfinite(value) and (value >= 0 if low == ">= 0" else value > 0)
            if not fits:
                raise InputError(f"posterior.{name} must be a finite number {low}, got "
                                 f"{value!r}")

    def _check_names(self) -> None:
        for name, value, valid in (("backend", self.backend, BACKENDS),
                                   ("drift", self.drift, DRIFTS)):
            if not isinstance(value, str) or value not in valid:  # a list is unhashable
                raise InputError(f"posterior.{name} must be one of {', '.join(valid)}; "
                                 f"got {value!r}{did_you_mean(value, valid)}")

    def backend_options(self, check_values: bool = False) -> dict:
        """The options for ``backend``, checked against its constructor's parameters (with
        ``check_values``, every table's values too, by the backend's own options class)."""
        self._check_names()  # fields may have been set after construction
        tables = self.options
        if not (tables and set(tables) <= set(BACKENDS)):
            tables = {self.backend: tables}  # a flat table is the active backend's
        for backend, options in tables.items():
            if not isinstance(options, dict):
                raise InputError(f"posterior.options.{backend} must be a table of options, "
                                 f"got {options!r}")
            valid = BACKENDS[backend].Options.names()  # the backend's declared options
            for name in options:
                if name not in valid:
                    raise InputError(f"posterior.options: backend {backend!r} has no option "
                                     f"{name!r}{did_you_mean(name, valid)}; valid: "
                                     f"{', '.join(valid) or 'none'}")
            if check_values:
                try:
                    BACKENDS[backend].Options(**options)  # its own checks name the option
                except InputError as error:
                    raise InputError(f"posterior.options.{backend}.{error}") from None
        return dict(tables.get(self.backend, {}))

    def prior_mean_vector(self, d: int, dtype: torch.dtype,
                          shape: tuple[int, int] | None = None) -> torch.Tensor:
        """``prior_mean`` as a `(d,)` vector; a matrix must have ``shape`` if given."""
        return _parameter_vector("posterior.prior_mean", self.prior_mean, d, dtype, shape)

    def prior_std_vector(self, d: int, dtype: torch.dtype,
                         shape: tuple[int, int] | None = None) -> torch.Tensor:
        """``prior_std`` as a `(d,)` vector of positive entries, laid out as ``prior_mean``."""
        std = _parameter_vector("posterior.prior_std", self.prior_std, d, dtype, shape)
        if not bool((std > 0).all()):
            raise InputError(f"posterior.prior_std must be > 0 everywhere, got minimum "
                             f"{float(std.min()):g}")
        return std

    def build(self, model, batch: int, dtype: torch.dtype,
              generator: torch.Generator | None = None,
              prior: tuple[torch.Tensor, torch.Tensor] | None = None) -> Filter:
        """The filter for ``batch`` runs of ``model`` (an ``inference.ObservationModel``).

        ``prior``: (mean `(batch, d)`, covariance `(batch, d, d)`) in place of the spec's
        ``N(prior_mean, diag(prior_std^2))``, for a prior derived from it (the direct case's
        whitened prior).

        ``generator``: the controller's own stream. A stochastic backend (one with a ``seed``
        option: pf, svi, ngvi) draws its filter's seed from it, one draw whether or not
        ``posterior.options.<backend>.seed`` is set (so the controller's later draws do not
        depend on that option); an explicit seed wins over the drawn one. Without
        ``generator`` an unset seed stays unset (the backend's default, seed 0). A
        deterministic backend (kalman, ukf) draws nothing.
        """
        options = self.backend_options()  # checks backend and drift first
        d = model.param_dim
        if prior is None:
            mean = self.prior_mean_vector(d, dtype)
            cov = torch.diag(self.prior_std_vector(d, dtype).square())
        else:
            mean, cov = prior
        omega = self.drift_std**2 * torch.eye(d, dtype=dtype)
        drift = {"robbins_monro": lambda: RobbinsMonroDrift(omega, self.alpha),
                 "random_walk": lambda: RandomWalkDrift(omega),
                 "none": lambda: None}[self.drift]()
        seed = filter_seed(self.backend, generator)
        if seed is not None and options.get("seed") is None:
            options["seed"] = seed
        return make_filter(self.backend, model, mean, cov, drift, (batch,), **options)


def is_stochastic(backend: str) -> bool:
    """Whether ``backend`` has a random stream of its own (a ``seed`` option): pf, svi, ngvi."""
    return "seed" in BACKENDS[backend].Options.names()


def filter_seed(backend: str, generator: torch.Generator | None) -> int | None:
    """The seed a stochastic ``backend``'s filter draws from its controller's ``generator``
    (one draw, in ``[0, 2**63 - 1)``); None for a deterministic backend or no generator."""
    if generator is None or not is_stochastic(backend):
        return None
    return int(torch.randint(0, 2**63 - 1, (), generator=generator))


def _parameter_vector(name: str, value, d: int, dtype: torch.dtype,
                      shape: tuple[int, int] | None) -> torch.Tensor:
    """A number (every parameter), a list of ``d`` numbers or a matrix read row-major, as a
    `(d,)` vector; a matrix must have ``shape`` if given. Errors name ``name``."""
    expected = f"a number, a list of {d} numbers or a matrix with {d} entries"
    if shape is not None:
        expected = f"a number, a list of {d} numbers or the {shape[0]}x{shape[1]} matrix"
    try:
        vector = torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError):
        raise InputError(f"{name} must be {expected}, got {value!r}") from None
    if vector.dim() == 0:
        vector = vector.expand(d).clone()
    if vector.dim() > 2 or vector.numel() != d or (
            vector.dim() == 2 and shape is not None and tuple(vector.shape) != shape):
        raise InputError(f"{name} must be {expected}, got shape {tuple(vector.shape)}")
    if not bool(torch.isfinite(vector).all()):
        raise InputError(f"{name} must be finite, got non-finite entries")
    return vector.reshape(d)
