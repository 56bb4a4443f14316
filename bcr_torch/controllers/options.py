"""The controllers' settings as typed data: one frozen options class per config table.

A table (``[bcr]``, ``[ts]``, ...) is a frozen dataclass whose fields are its settings, with
their defaults and their own checks (``__post_init__``: each field's type, no NaN, ranges,
choices), raising :class:`~bcr_torch.errors.ConfigError` that names ``table.field``, as the
inference backends' :class:`~bcr_torch.inference.options.BackendOptions` do for theirs. A
table is registered once (:func:`register_table`) and becomes a field of the experiment config
(``cfg.bcr``) and a TOML table of the same name; a controller's registration names the table
a label's parameters set (``ce-explore(sigma0=0.3)`` sets ``explore.sigma0``).

A table may serve several controllers: ``bcr.noise_floor`` and ``ts.max_period`` configure
every indirect learner.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from dataclasses import dataclass
from typing import ClassVar

from bcr_torch.controllers.indirect import EXPLORE_SCALES
from bcr_torch.errors import ConfigError
from bcr_torch.support.registry import Registry

__all__ = ["TABLES", "ControllerOptions", "register_table"]

#: table name -> options class, in registration order (the config's field order).
TABLES: Registry[type] = Registry("controller table", ConfigError)

# The most a float setting may be: far beyond any real setting, and safely below overflow.
LARGEST = 1e300


def register_table(name: str):
    """Class decorator: register an options class as the config table ``name``."""

    def register(cls):
        cls.TABLE = name
        TABLES.register(name, cls)
        return cls

    return register


@dataclass(frozen=True)
class ControllerOptions:
    """Base of a controller table: every field checked at construction.

    Class attributes a table declares (all optional):
        RANGES: ``{field: (low, inclusive)}``: a number >= low (> low if not inclusive).
        BELOW: ``{field: high}``: a number < high (the credible ellipsoids' delta < 1).
        CHOICES: ``{field: (allowed, ...)}`` for strings.
        TEMPERATURES: fields that take a number >= 0 or ``"information"``.
    """

    TABLE: ClassVar[str] = ""
    RANGES: ClassVar[dict] = {}
    BELOW: ClassVar[dict] = {}
    CHOICES: ClassVar[dict] = {}
    TEMPERATURES: ClassVar[tuple] = ()

    def __post_init__(self):
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            self._check_field(f.name, getattr(self, f.name), hints[f.name])

    def _name(self, field: str) -> str:
        return f"{self.TABLE}.{field}" if self.TABLE else field

    def _check_field(self, field: str, value, hint) -> None:
        name = self._name(field)
        if field in self.TEMPERATURES:
            if value == "information":
                return
            if not _is_number(value) or not 0 <= value <= LARGEST:
                raise ConfigError(f"{name} must be a finite number >= 0 or \"information\", "
                                  f"got {value!r}")
            object.__setattr__(self, field, float(value))
            return
        if hint is bool:
            if not isinstance(value, bool):
                raise ConfigError(f"{name} must be true or false, got {value!r}")
            return
        if hint is str:
            if not isinstance(value, str):
                raise ConfigError(f"{name} must be a string, got {value!r}")
            allowed = self.CHOICES.get(field)
            if allowed is not None and value not in allowed:
                from bcr_torch.support.registry import did_you_mean

                raise ConfigError(f"{name} must be one of {', '.join(allowed)}; got {value!r}"
                                  f"{did_you_mean(value, allowed)}")
            return
        if hint is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{name} must be an integer, got {value!r}")
        elif hint is float:
            if not _is_number(value) or math.isnan(value):
                raise ConfigError(f"{name} must be a number, got {value!r}")
            if not -LARGEST <= value <= LARGEST:
                raise ConfigError(f"{name} must be finite and at most {LARGEST:g}, got {value}")
            object.__setattr__(self, field, float(value))  # an int in TOML is this float
        self._check_range(field, getattr(self, field))

    def _check_range(self, field: str, value) -> None:
        name = self._name(field)
        low, inclusive = self.RANGES.get(field, (None, True))
        if field in self.BELOW:  # an open interval, (low, high)
            if not (low is None or value > low) or not value < self.BELOW[field]:
                raise ConfigError(f"{name} must be in ({low}, {self.BELOW[field]}), got "
                                  f"{value}")
        elif low is not None and (value < low or (value == low and not inclusive)):
            raise ConfigError(f"{name} must be {'>=' if inclusive else '>'} {low}, got {value}")


@functools.cache
def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


# ------------------------------------------------------------------ the library's tables
@register_table("bcr")
@dataclass(frozen=True)
class BCROptions(ControllerOptions):
    """``bcr``; ``max_resamples`` and ``noise_floor`` also serve the other indirect learners.
    ``temperature``: draws with the posterior covariance times T (1: the paper; 0: the mean).
    ``whiten_steps`` (direct case): whiten the prior over m after that many steps (0: never;
    :class:`~bcr_torch.controllers.direct.DirectBayesianControlRule`)."""

    RANGES: ClassVar[dict] = {"max_resamples": (0, True), "noise_floor": (0, True),
                              "whiten_steps": (0, True)}
    TEMPERATURES: ClassVar[tuple] = ("temperature",)

    max_resamples: int = 3
    noise_floor: float = 1e-6
    temperature: float | str = 1.0  # or "information"
    whiten_steps: int = 0


@register_table("ce")
@dataclass(frozen=True)
class CEOptions(ControllerOptions):
    """``ce`` and ``ce-explore``: ``lazy`` renews the gain on the lazy schedule (``ts.max_period``)
    instead of every step."""

    lazy: bool = False


@register_table("explore")
@dataclass(frozen=True)
class ExploreOptions(ControllerOptions):
    """``ce-explore``: exploration std ``sigma0 * (1 + t / tau)^(-1/4)``, times the process
    noise's scale when ``scale = "noise"`` (the root of the mean eigenvalue of the noise
    covariance, sqrt(tr W / n), per run), in the input's own units when ``"absolute"``;
    sigma0 = 0.1 is the level of the literature's code (docs/regret.md)."""

    RANGES: ClassVar[dict] = {"sigma0": (0, True), "tau": (0, False)}
    CHOICES: ClassVar[dict] = {"scale": EXPLORE_SCALES}

    sigma0: float = 0.1
    tau: float = 1.0
    scale: str = "noise"


@register_table("ts")
@dataclass(frozen=True)
class TSOptions(ControllerOptions):
    """``ts`` (and ``ofu``, ``bayes-lqr``): the lazy schedule's longest period between new
    models; ``temperature`` as for ``bcr``."""

    RANGES: ClassVar[dict] = {"max_period": (1, True)}
    TEMPERATURES: ClassVar[tuple] = ("temperature",)

    max_period: int = 100
    temperature: float | str = 1.0  # or "information"


@register_table("ofu")
@dataclass(frozen=True)
class OFUOptions(ControllerOptions):
    """``ofu``: models drawn per renewal, the credible ellipsoid's miss probability, and the
    temperature of the draws."""

    RANGES: ClassVar[dict] = {"num_samples": (1, True), "delta": (0, False)}
    BELOW: ClassVar[dict] = {"delta": 1}
    TEMPERATURES: ClassVar[tuple] = ("temperature",)

    num_samples: int = 64
    delta: float = 0.05
    temperature: float | str = 1.0  # or "information"


@register_table("ofu_auto")
@dataclass(frozen=True)
class OFUAutoOptions(ControllerOptions):
    """``ofu-auto``: posterior draws per renewal and the credible ellipsoid's miss probability
    (its temperature comes from the posterior: no setting)."""

    RANGES: ClassVar[dict] = {"num_samples": (1, True), "delta": (0, False)}
    BELOW: ClassVar[dict] = {"delta": 1}

    num_samples: int = 64
    delta: float = 0.05


@register_table("bayes_lqr")
@dataclass(frozen=True)
class BayesLQROptions(ControllerOptions):
    """``bayes-lqr``: posterior draws per renewal, the cost cap (a multiple of each draw's own
    optimal cost), Gauss-Newton steps at most, and whether it renews lazily."""

    RANGES: ClassVar[dict] = {"num_samples": (2, True), "cap": (1, False),
                              "max_iter": (0, True)}

    num_samples: int = 64
    cap: float = 10.0
    max_iter: int = 20
    lazy: bool = True


@register_table("pi")
@dataclass(frozen=True)
class PIOptions(ControllerOptions):
    """``pi``: Bradtke's policy iteration: steps of policy evaluation per improvement, the
    exploration noise's std, the RLS start ``rls_init * I``, and the stabilizing start (the
    LQR gain for the cost (I, r I); 0: L = 0)."""

    RANGES: ClassVar[dict] = {"improve_every": (1, True), "exploration_std": (0, True),
                              "rls_init": (0, False), "initial_cost_ratio": (0, True)}

    improve_every: int = 100
    exploration_std: float = 0.2
    rls_init: float = 100.0
    initial_cost_ratio: float = 10.0  # stabilizing start: LQR gain for cost (I, r I); 0: L = 0


@register_table("mpc")
@dataclass(frozen=True)
class MPCOptions(ControllerOptions):
    """The swing-up controllers' MPPI planner, one setting for all of them (see
    :class:`~bcr_torch.controllers.mpc.MPPISettings`)."""

    RANGES: ClassVar[dict] = {"samples": (1, True), "horizon_s": (0, False),
                              "mppi_lambda": (0, False), "noise_fraction": (0, False),
                              "draws": (1, True)}

    samples: int = 128
    horizon_s: float = 1.5
    mppi_lambda: float = 0.1
    noise_fraction: float = 2.0 / 3.0
    draws: int = 8
