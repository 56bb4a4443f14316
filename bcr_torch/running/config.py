"""Experiment configs: TOML files in ``experiments/`` mapped onto typed dataclasses.

Every field the paper leaves open is a field here, with its default and the reason in
``docs/reproduction.md``. Unknown keys and values of the wrong type are errors that name the
key, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import importlib.resources
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from bcr_torch.controllers.options import TABLES
from bcr_torch.controllers.posterior import DRIFTS, PosteriorSpec
from bcr_torch.controllers.registry import (
    KINDS,
    configured_for,
    controller_keys,
    controller_label,
    parse_controller_label,
)
from bcr_torch.errors import ConfigError, InputError
from bcr_torch.running.streams import LARGEST_SEED
from bcr_torch.support.registry import did_you_mean
from bcr_torch.systems.plant_types import NONLINEAR, PLANT_TYPES, get_plant_type
from bcr_torch.systems.tasks import START_KINDS

__all__ = ["ConfigError", "ExperimentConfig", "experiments_folder", "list_experiments",
           "load_config"]

def experiments_folder():
    """The shipped experiment TOMLs: the top-level ``experiments/`` folder, installed as the
    package data ``bcr_torch.experiments`` (so a wheel install finds them too)."""
    return importlib.resources.files("bcr_torch.experiments")


@dataclass
class PlantConfig:
    """The ``[plant]`` table; ``type`` names an entry of
    :data:`bcr_torch.systems.plant_types.PLANT_TYPES` and each type reads the fields it needs."""

    type: str = "point_mass"
    dt: float = 0.01
    mass: float = 1.0
    noise_scale: float = 0.25  # the s in the point mass's N[0, sqrt(dt) diag(0, s, 0, s)]
    noise_reading: str = "std"  # or "covariance": see bcr_torch.systems.plants.point_mass
    state_dim: int = 4  # random plants
    control_dim: int = 2
    low: float = 0.0
    high: float = 1.0
    noise_std: float = 0.0  # isotropic process noise of random / mass-less plants
    point_mass_noise: bool = True  # random plants reuse the point mass's noise if 4 x 2
    u_max: float = 5.0  # nonlinear plants: input limit
    prior_log_std: float = 0.3  # nonlinear plants: spread of log theta around nominal
    F: list = field(default_factory=list)  # type "linear": (n, n) state matrix
    G: list = field(default_factory=list)  # type "linear": (n, m) input matrix
    noise_cov: list = field(default_factory=list)  # type "linear": (n, n); empty: noise_std^2 I
    continuous: bool = False  # type "linear": F, G are x' = F x + G u, sampled every dt (ZOH)
    C: list = field(default_factory=list)  # type "linear": (p, n), output feedback y = C x + v
    obs_noise_cov: list = field(default_factory=list)  # type "linear", with C: (p, p) of v


@dataclass
class CostConfig:
    """``Q`` (n x n) and ``R`` (m x m) as matrices, or a number q meaning q * I."""

    Q: list | float = field(default_factory=lambda: [[1.0, 0, 0, 0], [0, 0.01, 0, 0],
                                                     [0, 0, 1.0, 0], [0, 0, 0, 0.01]])
    R: list | float = field(default_factory=lambda: [[0.001, 0], [0, 0.001]])
    random: bool = False  # Q, R ~ inverse Wishart(I, dof) per run instead (Table 3)
    dof: int = 2


@dataclass
class TaskConfig:
    """Trials (or one long episode) and the optional priming phase; see :class:`LQTask`."""

    trial_length: int = 0  # 0 (or >= steps): one long episode without resets
    start: str = "zero"  # or "sphere", "periphery" (planar point mass), "fixed" (at x0)
    start_radius: float = 1.0
    x0: list = field(default_factory=list)  # start = "fixed": the n numbers of the start
    cost_noise_std: float = 0.0
    divergence_bound: float = 1e6
    reset_bound: float = math.inf  # end a trial early once |x| exceeds this
    prime_steps: int = 0  # steps under a known stabilizing gain before the controller acts
    prime_cost_scale: float = 1.0  # priming gain: LQR of the true plant for (s I, I)
    prime_excitation: float = 1.0  # std of the input noise added while priming
    prime_reset: bool = False  # x = 0 after priming (Dean et al. 2018)
    switch_step: int = 0  # G changes from this step after priming on (0: never)
    switch_G: list = field(default_factory=list)  # G after it (n x m); empty: -1st column


@dataclass
class SwingUpConfig:
    """Swing-up episodes (kind ``swingup``): every run starts hanging at rest and has
    ``steps`` steps; it succeeds if it is upright (``|wrap(angle)| <= angle_tol``,
    ``|rate| <= rate_tol``, on the track) from some step on for the last ``hold_s`` seconds'
    worth of steps, starting no later than ``steps - hold``. Stage cost
    ``sum_i state_weights_i x_i^2`` (the angle wrapped) ``+ input_weight |u|^2``; a cart
    beyond ``track_limit`` has failed. See :class:`~bcr_torch.systems.swingup.SwingUpTask`."""

    hold_s: float = 1.0
    angle_tol: float = 0.2
    rate_tol: float = 1.0
    state_weights: list = field(default_factory=list)  # n numbers; empty: the plant's default
    input_weight: float = 0.001
    track_limit: float = math.inf  # cart-pole: half-length of the track


@dataclass
class ExperimentConfig:
    name: str = "experiment"
    description: str = ""
    kind: str = "indirect"
    runs: int = 100
    steps: int = 5000
    window: int = 0  # steps at the end that gain error and cost average over; 0: the last half
    seed: int = 0
    controllers: list = field(default_factory=list)  # empty: every controller of the kind
    checkpoint_every: int = 500
    plant: PlantConfig = field(default_factory=PlantConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    posterior: PosteriorSpec = field(default_factory=PosteriorSpec)
    # One field per registered controller table ([bcr], [ts], ...: controllers/options.py),
    # so that a controller's table is declared once, with its checks, where it is registered.
    for _table, _options in TABLES.items():
        __annotations__[_table] = _options
        vars()[_table] = field(default_factory=_options)
    del _table, _options
    swingup: SwingUpConfig = field(default_factory=SwingUpConfig)
    paper: dict = field(default_factory=dict)  # {"ce": [mean, sem], ...}: the paper's numbers
    paper_table: str = ""

    def validate(self) -> ExperimentConfig:
        """A checked copy of this config with its defaults filled in (every controller of
        the kind, the window, one episode's trial length); this config is left as it is, so
        a config compared with a saved one (resume) is the one that was loaded."""
        _one_of("kind", self.kind, KINDS)
        cfg = copy.deepcopy(self)
        if not cfg.controllers:
            cfg.controllers = list(controller_keys(cfg.kind))
        if cfg.window == 0 and isinstance(cfg.steps, int):
            cfg.window = max(1, cfg.steps // 2)
        if cfg.task.trial_length == 0 and isinstance(cfg.steps, int):
            cfg.task.trial_length = max(1, cfg.steps)  # one episode: no reset inside it
        cfg._check()
        return cfg

    def _check(self) -> None:
        """Every field and every combination, naming the key (defaults already filled)."""
        plant_type = get_plant_type(self.plant.type)
        nonlinear_kind = self.kind in ("nonlinear", "swingup")
        if (plant_type.kind == NONLINEAR) != nonlinear_kind:
            fits = [name for name, t in PLANT_TYPES.items()
                    if (t.kind == NONLINEAR) == nonlinear_kind]
            raise ConfigError(f"plant.type {self.plant.type!r} does not fit kind {self.kind!r} "
                              f"(plant types for it: {', '.join(fits)})")
        _one_of("plant.noise_reading", self.plant.noise_reading, ("covariance", "std"))
        _one_of("task.start", self.task.start, START_KINDS)
        if self.task.x0 and self.task.start != "fixed":
            raise ConfigError(f"task.x0 is used only with task.start = \"fixed\", got "
                              f"task.start = {self.task.start!r}")
        if self.task.start == "fixed" and not self.task.x0:
            raise ConfigError("task.start = \"fixed\" needs task.x0, the start state")
        if self.plant.continuous and self.plant.type != "linear":
            raise ConfigError(f"plant.continuous = true is for type \"linear\" (its F and G are "
                              f"then continuous-time); plant.type is {self.plant.type!r}")
        if plant_type.check is not None:
            plant_type.check(self.plant)
        from bcr_torch.systems.catalogue import output_feedback_systems

        if self.plant.C or self.plant.type in output_feedback_systems():
            raise ConfigError(f"plant: an output-feedback plant (y = C x + v) does not run as "
                              f"kind {self.kind!r}, whose controllers see the state; run it "
                              "with bcr_torch.running.output_feedback.simulate_output_feedback "
                              "or `bcr bench lqg` (docs/lqg.md)")
        _one_of("posterior.drift", self.posterior.drift, DRIFTS)
        try:
            self.posterior.backend_options()
        except InputError as error:
            raise ConfigError(str(error)) from None
        self._check_values()
        if not self.task.reset_bound > 0:
            raise ConfigError(f"task.reset_bound must be > 0, got {self.task.reset_bound}")
        for name, value in (("cost.Q", self.cost.Q), ("cost.R", self.cost.R)):
            if isinstance(value, float) and not 0 <= value <= _LARGEST:
                raise ConfigError(f"{name} must be a finite number >= 0 (meaning {name} * I) or "
                                  f"a matrix, got {value}")
        if not 0 <= self.seed <= LARGEST_SEED:
            raise ConfigError(f"seed must be an integer in [0, {LARGEST_SEED}] (the random "
                              f"streams add offsets to it), got {self.seed}")
        if self.posterior.alpha > 1:
            raise ConfigError(f"posterior.alpha must be <= 1, got {self.posterior.alpha}")
        if self.kind == "direct" and self.task.cost_noise_std <= 0:
            raise ConfigError("task.cost_noise_std must be > 0 for the direct case (it is the "
                              f"likelihood's sigma), got {self.task.cost_noise_std}")
        if not self.task.divergence_bound > self.task.start_radius:  # also rejects NaN
            raise ConfigError(f"task.divergence_bound ({self.task.divergence_bound}) must "
                              f"exceed task.start_radius ({self.task.start_radius})")
        if self.cost.random and self.cost.dof < max(self.plant.state_dim,
                                                     self.plant.control_dim):
            raise ConfigError(f"cost.dof must be >= the state and control sizes for inverse "
                              f"Wishart costs, got {self.cost.dof}")
        if self.task.switch_step and self.task.switch_step >= self.steps:
            raise ConfigError(f"task.switch_step ({self.task.switch_step}) must be below steps "
                              f"({self.steps}), or 0 for no switch")
        if self.task.switch_step and plant_type.kind == NONLINEAR:
            raise ConfigError("task.switch_step: a plant switch needs a linear plant")
        if self.window > self.steps:
            raise ConfigError(f"window ({self.window}) must not exceed steps ({self.steps})")
        if self.kind == "swingup":
            self._check_swingup()
        self._check_controller_labels()
        for key, value in self.paper.items():
            ok = (isinstance(value, list) and len(value) == 2
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                          for v in value))
            if not ok:
                raise ConfigError(f"paper.{key} must be [mean, sem], two numbers; got {value!r}")

    def _check_values(self) -> None:
        """Each value on its own: no NaN, numbers in their ranges, temperatures, deltas and
        the controllers' choices (what a controller label's parameters can change)."""
        _check_numbers(self)
        for name, (low, inclusive) in _RANGES.items():
            value = _get(self, name)
            if value != value:  # NaN passes every comparison
                raise ConfigError(f"{name} must be a number, got nan")
            if not -_LARGEST <= value <= _LARGEST:
                raise ConfigError(f"{name} must be finite and at most {_LARGEST:g}, got {value}")
            if value < low or (value == low and not inclusive):
                bound = ">=" if inclusive else ">"
                raise ConfigError(f"{name} must be {bound} {low}, got {value}")
        std = self.posterior.prior_std
        if isinstance(std, float) and not 0 < std <= _LARGEST:
            raise ConfigError(f"posterior.prior_std must be > 0 and finite, got {std}")
        if isinstance(std, list) and not _all_numbers_in(std, 0, _LARGEST):
            raise ConfigError(f"posterior.prior_std must be a number > 0 or a list (or matrix) "
                              f"of numbers > 0, got {std!r}")

    def _check_controller_labels(self) -> None:
        """Every entry of ``controllers`` is a key of the kind, or a key with parameters of
        its config table (``ce-explore(sigma0=0.3)``) that make a valid config; no label
        twice."""
        labels = []
        for label in self.controllers:
            key, params = parse_controller_label(label)
            _one_of("controllers", key, controller_keys(self.kind))
            if params:  # the label's table checks its values as it is built (naming it)
                configured_for(label, self)
            labels.append(controller_label(key, **params))
        if len(set(labels)) != len(labels):
            raise ConfigError(f"controllers must not repeat a controller, got "
                              f"{self.controllers}")

    def _check_swingup(self) -> None:
        from bcr_torch.systems.swingup import SWINGUP_LAYOUTS

        _one_of("plant.type", self.plant.type, tuple(SWINGUP_LAYOUTS))
        hold = round(self.swingup.hold_s / self.plant.dt)
        if not 1 <= hold < self.steps:
            raise ConfigError(f"swingup.hold_s ({self.swingup.hold_s} s = {hold} steps of "
                              f"plant.dt {self.plant.dt}) must be at least one step and "
                              f"shorter than the episode (steps = {self.steps})")
        n = len(SWINGUP_LAYOUTS[self.plant.type].state_weights)
        weights = self.swingup.state_weights
        if weights and not (len(weights) == n and _all_numbers_in(weights, 0, _LARGEST)):
            raise ConfigError(f"swingup.state_weights must be {n} numbers >= 0 (one per "
                              f"state) or empty, got {weights!r}")
        if not self.swingup.track_limit > 0:
            raise ConfigError(f"swingup.track_limit must be > 0 (inf: no track), got "
                              f"{self.swingup.track_limit}")
        for name in ("bcr.temperature", "ts.temperature"):
            if not isinstance(_get(self, name), float):
                raise ConfigError(f"{name} must be a number for the swing-up controllers, "
                                  f"got {_get(self, name)!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# Numeric fields must be below this (their squares and products must stay finite in float64);
# the bounds that may be infinite (task.reset_bound, task.divergence_bound) are not in _RANGES.
_LARGEST = 1e100

# Lower bounds of numeric fields: name -> (bound, whether the bound itself is allowed).
_RANGES = {
    "runs": (1, True), "steps": (1, True), "window": (1, True), "checkpoint_every": (1, True),
    "plant.dt": (0, False), "plant.mass": (0, False), "plant.noise_scale": (0, True),
    "plant.noise_std": (0, True), "plant.u_max": (0, False), "plant.prior_log_std": (0, True),
    "plant.state_dim": (1, True), "plant.control_dim": (1, True),
    "task.trial_length": (1, True), "task.start_radius": (0, False),
    "task.cost_noise_std": (0, True),
    "posterior.drift_std": (0, True),
    "posterior.alpha": (0, False), "task.prime_steps": (0, True),
    "task.prime_cost_scale": (0, False), "task.prime_excitation": (0, True),
    "task.switch_step": (0, True),
    "swingup.hold_s": (0, False), "swingup.angle_tol": (0, False),
    "swingup.rate_tol": (0, False), "swingup.input_weight": (0, True),
}


# Fields that may be infinite (a bound that never triggers); every other number must be finite.
_MAY_BE_INFINITE = ("task.reset_bound", "task.divergence_bound", "swingup.track_limit")


def config_to_json(data: dict) -> dict:
    """A config dict (:meth:`ExperimentConfig.to_dict`) for strict JSON: the bounds that may
    be infinite are written as the strings ``"inf"`` / ``"-inf"`` (JSON has no infinity)."""
    data = copy.deepcopy(data)
    for name in _MAY_BE_INFINITE:
        table, key = name.split(".")
        value = data.get(table, {}).get(key)
        if isinstance(value, float) and math.isinf(value):
            data[table][key] = "inf" if value > 0 else "-inf"
    return data


def config_from_json(data: dict) -> dict:
    """The inverse of :func:`config_to_json` (a dict read from ``config.json``)."""
    data = copy.deepcopy(data)
    for name in _MAY_BE_INFINITE:
        table, key = name.split(".")
        value = data.get(table, {}).get(key) if isinstance(data.get(table), dict) else None
        if value in ("inf", "-inf"):
            data[table][key] = float(value)
    return data


def saved_config(data: dict) -> dict:
    """A ``config.json``'s config as :meth:`ExperimentConfig.to_dict` writes it today: the
    bounds read back from JSON and every setting added since it was written at its default
    (a new setting defaults to the behaviour before it), so that a folder of an earlier
    version resumes. Raises ConfigError for a key this version does not know."""
    return from_dict(ExperimentConfig, config_from_json(data)).to_dict()


def _check_numbers(obj, prefix: str = "") -> None:
    """NaN nowhere, inf only where :data:`_MAY_BE_INFINITE` allows it: every float of the
    config tree, nested lists (matrices) and the backends' option tables included."""

    def walk(name, value):
        if isinstance(value, float):
            if value != value:
                raise ConfigError(f"{name} must be a number, got nan")
            if math.isinf(value) and name not in _MAY_BE_INFINITE:
                raise ConfigError(f"{name} must be finite, got {value}")
        elif isinstance(value, list):
            for item in value:
                walk(name, item)
        elif isinstance(value, dict):
            for key, item in value.items():
                walk(f"{name}.{key}", item)
        elif dataclasses.is_dataclass(value):
            for f in dataclasses.fields(value):
                walk(f"{name}.{f.name}" if name else f.name, getattr(value, f.name))

    walk(prefix, obj)


def _all_numbers_in(value, low: float, high: float) -> bool:
    """Whether ``value`` is a non-empty (nested) list of numbers in (low, high]."""
    if isinstance(value, list):
        return bool(value) and all(_all_numbers_in(v, low, high) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool) and \
        low < value <= high


def _one_of(name, value, options):
    if value not in options:
        raise ConfigError(f"{name} must be one of {', '.join(options)}; got {value!r}"
                          f"{did_you_mean(value, options)}")


def _get(obj, dotted):
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def _check_type(name: str, value, hint):
    """Raise naming ``name`` unless ``value`` fits the annotation ``hint`` (TOML types)."""
    origin = typing.get_origin(hint)
    options = typing.get_args(hint) if origin in (typing.Union, types.UnionType) else (hint,)
    for option in options:
        base = typing.get_origin(option) or option
        if base is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                return float(value)
            except OverflowError:  # a 400-digit integer
                raise ConfigError(f"{name} must be a number a float can hold, got an integer "
                                  f"of {len(str(abs(value)))} digits") from None
        if base is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if base in (str, bool, list, dict) and isinstance(value, base):
            return value
    names = " or ".join(getattr(o, "__name__", str(o)) for o in options)
    raise ConfigError(f"{name} must be {names}, got {type(value).__name__} {value!r}")


def from_dict(cls, data: dict, prefix: str = ""):
    """Build dataclass ``cls`` from nested dicts; unknown keys and wrong types raise."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'} must be a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown config key {prefix}{unknown[0]}"
                          f"{did_you_mean(unknown[0], fields)}; valid keys: "
                          f"{', '.join(sorted(fields))}")
    kwargs = {}
    for key, value in data.items():
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = from_dict(hint, value, f"{prefix}{key}.")
        else:
            kwargs[key] = _check_type(f"{prefix}{key}", value, hint)
    try:
        return cls(**kwargs)
    except InputError as error:  # a table that checks itself (PosteriorSpec): a config error
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(str(error)) from None


def parse_override(text: str) -> tuple[list[str], object]:
    """``"posterior.backend=ukf"`` -> (["posterior", "backend"], "ukf"); values parse as TOML
    (numbers, booleans, lists, quoted strings) and fall back to a bare string."""
    if "=" not in text:
        raise ConfigError(f"--set expects key=value, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = copy.deepcopy(_override_value(raw))  # a list is the caller's to change
    except RecursionError:
        raise ConfigError(f"--set {key.strip()}: the value nests too deeply") from None
    return key.strip().split("."), value


@functools.lru_cache(maxsize=4096)
def _override_value(raw: str):
    """An override's value as TOML, or the bare string: parsed once per distinct text (a
    sweep's or suite's cells repeat the same overrides)."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def load_config(name_or_path: str, overrides: list[str] = ()) -> ExperimentConfig:
    """Load an experiment by name (``experiments/NAME.toml``) or path, apply ``key=value``
    overrides, validate."""
    return config_from_data(load_config_data(name_or_path), overrides)


def load_config_data(name_or_path: str) -> dict:
    """An experiment's TOML tables as a dict (by name, ``experiments/NAME.toml``, or path),
    read and parsed once: :func:`config_from_data` builds each variant from it."""
    path = Path(name_or_path)
    if not path.suffix == ".toml":
        path = experiments_folder() / f"{name_or_path}.toml"
        if not path.is_file():
            raise ConfigError(f"unknown experiment {name_or_path!r}"
                              f"{did_you_mean(name_or_path, list_experiments())}; valid: "
                              f"{', '.join(list_experiments())}")
    elif not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist or is not a file")
    try:
        # TOML is UTF-8; "-sig" drops the byte-order mark some editors write at the start.
        text = path.read_text(encoding="utf-8-sig")
        data = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"malformed TOML in {path}: {error}") from None
    except RecursionError:  # tomllib parses nested arrays and tables recursively
        raise ConfigError(f"malformed TOML in {path}: arrays or tables nest too deeply") \
            from None
    except OSError as error:
        raise ConfigError(f"cannot read config file {str(path)!r}: "
                          f"{error.strerror or error}") from None
    return data


def config_from_data(data: dict, overrides: list[str] = ()) -> ExperimentConfig:
    """An experiment config from its TOML tables as a dict (left unchanged), with ``key=value``
    overrides applied as ``--set`` applies them, validated."""
    overrides = _check_overrides(overrides)  # a list: an iterator is read once, here
    base = copy.deepcopy(data)
    data = copy.deepcopy(data)
    overridden = set()
    for override in overrides:
        keys, value = parse_override(override)
        overridden.add(".".join(keys))
        target = data
        for key in keys[:-1]:
            target = target.setdefault(key, {})
            if not isinstance(target, dict):
                raise ConfigError(f"--set {override}: {key} is not a table")
        target[keys[-1]] = value
    cfg = from_dict(ExperimentConfig, data)
    if "steps" in overridden and "window" not in overridden:
        # A shorter run keeps the same share of final steps in its summary window.
        full = from_dict(ExperimentConfig, base)
        if full.window > 0:
            cfg.window = max(1, min(cfg.window, round(cfg.steps * full.window / full.steps)))
    cfg = cfg.validate()
    _check_default_cost(cfg, data.get("cost"))
    return cfg


def _check_overrides(overrides) -> list[str]:
    """The overrides as a list of ``key=value`` strings; one string would be read a character
    at a time, and its first character blamed."""
    if isinstance(overrides, (str, bytes)):
        raise ConfigError(f"overrides must be a list of \"key=value\" strings, got "
                          f"{overrides!r}")
    overrides = list(overrides)
    if not all(isinstance(o, str) for o in overrides):
        raise ConfigError(f"overrides must be a list of \"key=value\" strings, got "
                          f"{overrides!r}")
    return overrides


def _check_default_cost(cfg: ExperimentConfig, written) -> None:
    """A cost the config leaves out is the point mass's (4x4 Q, 2x2 R): for a plant of other
    sizes say so, instead of blaming a shape on a key the file never wrote."""
    if cfg.kind == "swingup" or cfg.cost.random:  # no Q and R matrices are used
        return
    defaults = CostConfig()
    n, m = get_plant_type(cfg.plant.type).dimensions(cfg.plant)
    for key, size in (("Q", n), ("R", m)):
        default = len(getattr(defaults, key))
        if (isinstance(written, dict) and key in written) or default == size:
            continue
        where = "the config has no [cost] table" if written is None else f"cost.{key} is not set"
        raise ConfigError(f"{where}, and the default cost.{key} (the point mass's {default}x"
                          f"{default} matrix) does not fit this plant ({size}x{size}): give "
                          f"cost.Q ({n}x{n}) and cost.R ({m}x{m}), as matrices or numbers q "
                          "(meaning q * I)")


def list_experiments() -> list[str]:
    return sorted(p.name.removesuffix(".toml") for p in experiments_folder().iterdir()
                  if p.name.endswith(".toml"))
