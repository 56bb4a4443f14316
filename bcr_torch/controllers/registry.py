"""The one registry of controllers that configs and ``--controllers`` name, per experiment kind.

An entry builds its controller from an experiment config (plain data), so a sweep can ship the
config to another process and build the same controller there. A new controller is one
:func:`register_controller` call.

A config names a controller by its key, or by its key with settings of its config table in
parentheses, a *label*: ``ce-explore(sigma0=0.3)`` is ``ce-explore`` with ``explore.sigma0 =
0.3``, so one experiment can run several levels of one controller side by side, on the same
noise, each an ordinary controller of the run (its results, trace and stream under its label).
"""

from __future__ import annotations

import copy
import dataclasses
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from bcr_torch.controllers.base import Controller
from bcr_torch.controllers.bayes_lqr import BayesLQR
from bcr_torch.controllers.direct import DirectBayesianControlRule, Oracle, PolicyIteration
from bcr_torch.controllers.energy import EnergySwingUp
from bcr_torch.controllers.indirect import (
    BayesianControlRule,
    CertaintyEquivalent,
    ExploringCertaintyEquivalent,
    OptimisticSampling,
    ThompsonSampling,
)
from bcr_torch.controllers.mpc import MPPISettings, SampledModelMPC
from bcr_torch.controllers.nonlinear import LinearizedLQR
from bcr_torch.controllers.risk_optimism import RiskTemperedOptimism
from bcr_torch.errors import ConfigError
from bcr_torch.support.registry import Registry, did_you_mean

# A loaded experiment config (``bcr_torch.running.config.ExperimentConfig``): controllers read its
# tables by name and sit below the config, which checks keys against this registry.
ExperimentConfig = Any

KINDS = ("indirect", "direct", "nonlinear", "swingup")
# The indirect controller built to be picked without knowing the regime (its exploration is a
# function of the posterior and the task alone): `bcr suite` and `bcr bench regimes` print its
# targets. It misses some of them (docs/regret.md, "Which controller"), so no controller is
# marked recommended: RECOMMENDED names one only once it has earned it on the suites.
REGIME_FREE = "ofu-auto"
RECOMMENDED: str | None = None


@dataclass(frozen=True)
class ControllerEntry:
    """``build(config) -> Controller``; ``description`` is one line for ``bcr list``;
    ``table``: the config table whose settings a label's parameters set (None: it takes
    none); ``name`` and ``color``: its legend name and matplotlib colour in every figure;
    ``models``: ``config -> (setting, count)``, the models per run it holds at once where
    that is more than one (the memory estimate reads it)."""

    key: str
    description: str
    build: Callable[[ExperimentConfig], Controller]
    table: str | None = None
    name: str = ""
    color: str = ""
    models: Callable[[ExperimentConfig], tuple[str, int]] | None = None


# One registry of controllers per experiment kind (the keys a config's `controllers` takes).
CONTROLLERS: dict[str, Registry[ControllerEntry]] = {
    kind: Registry("controllers", ConfigError) for kind in KINDS}
# A key's legend name and colour, the same in every kind it serves (bcr is bcr everywhere).
_STYLES: dict[str, tuple[str, str]] = {}


def register_controller(kind: str, key: str, description: str,
                        build: Callable[[ExperimentConfig], Controller],
                        table: str | None = None, name: str | None = None,
                        color: str | None = None,
                        models: Callable[[ExperimentConfig], tuple[str, int]] | None = None
                        ) -> None:
    """Add controller ``key`` to ``kind``: its one registration (a new controller needs this
    call and, for settings of its own, an options class registered as a table,
    :func:`~bcr_torch.controllers.options.register_table`). The first registration of a key
    gives its legend ``name`` and ``color`` (distinct from every other key's); a later one
    in another kind inherits them or must repeat them."""
    if kind not in CONTROLLERS:
        raise ConfigError(f"kind must be one of {', '.join(KINDS)}; got {kind!r}")
    style = _STYLES.get(key)
    if style is None:
        if not name or not color:
            raise ConfigError(f"controller {key!r}: its first registration needs a name and "
                              "a color for the figures")
        taken = {c: k for k, (_, c) in _STYLES.items()}
        if color in taken:
            raise ConfigError(f"controller {key!r}: color {color!r} is {taken[color]!r}'s")
        style = _STYLES[key] = (name, color)
    elif (name or style[0], color or style[1]) != style:
        raise ConfigError(f"controller {key!r} is already styled {style}")
    if table is not None:
        from bcr_torch.controllers.options import TABLES

        TABLES.lookup(table)  # a label's parameters set a registered table
    CONTROLLERS[kind].register(key, ControllerEntry(key, description, build, table, *style,
                                                    models))


def controller_style(key: str) -> tuple[str, str | None]:
    """``(legend name, colour)`` of a registered key; an unknown one gets ``(key, None)``."""
    return _STYLES.get(key, (key, None))


def controller_keys(kind: str) -> tuple[str, ...]:
    return CONTROLLERS[kind].names()


_LABEL = re.compile(r"^\s*(?P<key>[A-Za-z0-9_.-]+)\s*(?:\((?P<params>[^()]*)\))?\s*$")
_PARAM = re.compile(r"^\s*(?P<name>[A-Za-z_][A-Za-z0-9_]*)\s*=\s*(?P<value>[^=]+?)\s*$")


def parse_controller_label(label: str) -> tuple[str, dict[str, float | str]]:
    """``"ce-explore(sigma0=0.3)"`` -> ``("ce-explore", {"sigma0": 0.3})``; a plain key has no
    parameters. Values are numbers, or words (``temperature=information``)."""
    match = _LABEL.match(label) if isinstance(label, str) else None
    if match is None:
        raise ConfigError(f"controllers: {label!r} is not a controller key or KEY(name=value, "
                          "...), e.g. ce-explore(sigma0=0.3)")
    params: dict[str, float | str] = {}
    text = match["params"]
    for part in ([] if text is None else text.split(",")):
        item = _PARAM.match(part)
        if item is None:
            raise ConfigError(f"controllers: {label!r}: {part.strip()!r} is not name=value")
        value: float | str = item["value"].strip("\"'")
        try:
            value = float(value)
        except ValueError:
            pass
        if item["name"] in params:
            raise ConfigError(f"controllers: {label!r} sets {item['name']!r} twice")
        params[item["name"]] = value
    if text is not None and not params:
        raise ConfigError(f"controllers: {label!r}: empty parentheses; give name=value")
    return match["key"], params


def controller_label(key: str, **params: float) -> str:
    """The canonical label of ``key`` with ``params``: ``controller_label("ce-explore",
    sigma0=0.3) == "ce-explore(sigma0=0.3)"``; no parameters: the key itself."""
    if not params:
        return key
    text = ",".join(f"{name}={value:g}" if isinstance(value, float) else f"{name}={value}"
                    for name, value in params.items())
    return f"{key}({text})"


def split_controller_list(text: str) -> list[str]:
    """A comma-separated list of labels, split at the commas outside parentheses:
    ``"ce,ce-explore(sigma0=0.3,tau=2)"`` -> ``["ce", "ce-explore(sigma0=0.3,tau=2)"]``."""
    labels, depth, current = [], 0, []
    for char in text:
        depth += (char == "(") - (char == ")")
        if char == "," and depth == 0:
            labels.append("".join(current).strip())
            current = []
        else:
            current.append(char)
    labels.append("".join(current).strip())
    return [label for label in labels if label]


def configured_for(label: str, cfg: ExperimentConfig) -> tuple[str, ExperimentConfig]:
    """``(key, config)``: the key of ``label`` and ``cfg`` with the label's parameters set in
    the controller's table (a copy; ``cfg`` itself unchanged). Raises ConfigError for an
    unknown key, a controller that takes no parameters or a setting its table lacks."""
    key, params = parse_controller_label(label)
    entry = CONTROLLERS[cfg.kind].lookup(key)
    if not params:
        return key, cfg
    if entry.table is None:
        raise ConfigError(f"controllers: {key!r} takes no parameters, got {label!r}")
    cfg = copy.deepcopy(cfg)
    table = getattr(cfg, entry.table)
    names = [f.name for f in dataclasses.fields(table)]
    changes = {}
    for name, value in params.items():
        if name not in names:
            raise ConfigError(f"controllers: {label!r}: [{entry.table}] has no setting "
                              f"{name!r}{did_you_mean(name, names)}; valid: {', '.join(names)}")
        current = getattr(table, name)
        if isinstance(current, bool):
            raise ConfigError(f"controllers: {label!r}: [{entry.table}] {name} is true/false; "
                              "set it in the config table, not in a label")
        if isinstance(current, int) and isinstance(value, float) and value.is_integer():
            value = int(value)  # a count (num_samples=64) stays an integer
        changes[name] = value
    try:  # the table's own checks, as for a config's table
        setattr(cfg, entry.table, dataclasses.replace(table, **changes))
    except ConfigError as error:
        raise ConfigError(f"controllers: {label!r}: {error}") from None
    return key, cfg


def build_controller(label: str, cfg: ExperimentConfig) -> Controller:
    """The controller ``label`` (a key, or a key with parameters) of ``cfg.kind``, configured
    from ``cfg`` (and the label's parameters)."""
    key, cfg = configured_for(label, cfg)
    controller = CONTROLLERS[cfg.kind].lookup(key).build(cfg)
    controller.key = key  # one class may serve several keys (ofu and ofu-anneal)
    return controller


def _oracle(cfg):
    return Oracle()


register_controller("indirect", "oracle", "the LQR gain of the true plant (the reference)",
                    _oracle,
    name="oracle", color="black")
register_controller(
    "indirect", "ce", "certainty equivalence: the gain of the posterior mean",
    lambda cfg: CertaintyEquivalent(cfg.posterior, cfg.bcr.noise_floor, cfg.ce.lazy,
                                    cfg.ts.max_period),
    name="certainty equivalent", color="tab:blue")
register_controller(
    "indirect", "ce-explore", "CE plus input exploration, std sigma0 (1 + t/tau)^(-1/4)",
    lambda cfg: ExploringCertaintyEquivalent(cfg.posterior, cfg.explore.sigma0,
                                             cfg.explore.tau, cfg.bcr.noise_floor,
                                             cfg.ce.lazy, cfg.ts.max_period,
                                             cfg.explore.scale),
    table="explore",
    name="CE + exploration", color="tab:cyan")
register_controller(
    "indirect", "ts", "lazy Thompson sampling: a new sample when det(precision) doubles",
    lambda cfg: ThompsonSampling(cfg.posterior, cfg.ts.max_period, cfg.bcr.noise_floor,
                                 cfg.bcr.max_resamples, cfg.ts.temperature),
    table="ts",
    name="lazy Thompson sampling", color="tab:purple")
register_controller(
    "indirect", "bcr", "the Bayesian control rule: a new posterior sample every step",
    lambda cfg: BayesianControlRule(cfg.posterior, cfg.bcr.noise_floor, cfg.bcr.max_resamples,
                                    cfg.bcr.temperature),
    table="bcr",
    name="Bayesian control rule", color="tab:red")
register_controller(
    "indirect", "ofu", "optimism by sampling: the cheapest model in the credible ellipsoid",
    lambda cfg: OptimisticSampling(cfg.posterior, cfg.ofu.num_samples, cfg.ofu.delta,
                                   cfg.ts.max_period, cfg.bcr.noise_floor,
                                   cfg.ofu.temperature),
    table="ofu",
    name="optimism by sampling", color="tab:orange",
    models=lambda cfg: ("ofu.num_samples", int(cfg.ofu.num_samples)))
register_controller(
    "indirect", "ofu-anneal", "ofu at a temperature that decays with the information gathered "
    "(det Cov_t / det Cov_0)^(1/d)",
    lambda cfg: OptimisticSampling(cfg.posterior, cfg.ofu.num_samples, cfg.ofu.delta,
                                   cfg.ts.max_period, cfg.bcr.noise_floor, "information"),
    name="optimism, information-annealed", color="tab:brown",
    models=lambda cfg: ("ofu.num_samples", int(cfg.ofu.num_samples)))
register_controller(
    "indirect", "ofu-auto", "optimism at the posterior probability that CE's gain is unstable, "
    "the model renewed every step",
    lambda cfg: RiskTemperedOptimism(cfg.posterior, cfg.ofu_auto.num_samples,
                                     cfg.ofu_auto.delta, cfg.ts.max_period,
                                     cfg.bcr.noise_floor),
    table="ofu_auto",
    name="optimism at CE's risk of instability", color="tab:olive",
    models=lambda cfg: ("ofu_auto.num_samples", int(cfg.ofu_auto.num_samples)))
register_controller(
    "indirect", "bayes-lqr", "the gain minimising the posterior expected cost over N draws",
    lambda cfg: BayesLQR(cfg.posterior, cfg.bayes_lqr.num_samples, cfg.bayes_lqr.cap,
                         cfg.bayes_lqr.max_iter, cfg.bayes_lqr.lazy, cfg.ts.max_period,
                         cfg.bcr.noise_floor),
    table="bayes_lqr",
    name="Bayes-optimal gain", color="tab:pink",
    models=lambda cfg: ("bayes_lqr.num_samples", int(cfg.bayes_lqr.num_samples)))

register_controller("direct", "pi", "Bradtke's Q-learning policy iteration (the paper's "
                    "baseline)",
                    lambda cfg: PolicyIteration(cfg.pi.improve_every, cfg.pi.exploration_std,
                                                cfg.pi.rls_init, cfg.pi.initial_cost_ratio),
    name="policy iteration", color="tab:green")
register_controller("direct", "bcr", "the Bayesian control rule on the Q-function's "
                    "Cholesky factor",
                    lambda cfg: DirectBayesianControlRule(cfg.posterior,
                                                          cfg.task.cost_noise_std,
                                                          cfg.bcr.whiten_steps))
register_controller("direct", "oracle", "the LQR gain of the true plant (the reference)",
                    _oracle)

for _key, _text in (("oracle", "LQR on the linearisation for the true parameters"),
                    ("ce", "LQR on the linearisation for exp(posterior mean of log theta), "
                           "theta's posterior median"),
                    ("bcr", "LQR on the linearisation for one posterior sample per step")):
    register_controller("nonlinear", _key, _text,
                        lambda cfg, key=_key: LinearizedLQR(key, cfg.posterior))


def _sampled_model_mpc(mode: str, cfg) -> SampledModelMPC:
    settings = MPPISettings(**dataclasses.asdict(cfg.mpc))  # the [mpc] table, field by field
    temperature = cfg.ts.temperature if mode == "ts" else cfg.bcr.temperature
    return SampledModelMPC(mode, cfg.posterior, settings, temperature, cfg.ts.max_period)


for _key, _text in (("oracle", "MPPI on the true parameters"),
                    ("ce", "MPPI on exp(posterior mean of log theta), theta's posterior median"),
                    ("bcr", "MPPI on one posterior sample per step"),
                    ("ts", "MPPI on one posterior sample renewed on the lazy schedule"),
                    ("bayes-mpc", "MPPI on the mean cost over mpc.draws posterior samples")):
    register_controller("swingup", _key, _text,
                        lambda cfg, key=_key: _sampled_model_mpc(key, cfg),
                        **({"name": "Bayes MPC (mean over draws)", "color": "goldenrod"}
                           if _key == "bayes-mpc" else {}))
register_controller(
    "swingup", "energy-oracle", "energy pumping (Astrom & Furuta 2000) and a saturated LQR catch "
    "on the true parameters: the swing-up reference",
    lambda cfg: EnergySwingUp(cfg.plant.type),
    name="energy pumping + LQR catch (true parameters)", color="tab:gray")
