"""The one registry of controllers that configs and ``--controllers`` name, per experiment kind.

An entry builds its controller from an experiment config (plain data), so a sweep can ship the
config to another process and build the same controller there. A new controller is one
:func:`register_controller` call.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from bcr_torch.controllers.base import Controller
from bcr_torch.controllers.bayes_lqr import BayesLQR
from bcr_torch.controllers.direct import DirectBayesianControlRule, Oracle, PolicyIteration
from bcr_torch.controllers.indirect import (
    BayesianControlRule,
    CertaintyEquivalent,
    ExploringCertaintyEquivalent,
    OptimisticSampling,
    ThompsonSampling,
)
from bcr_torch.controllers.mpc import MPPISettings, SampledModelMPC
from bcr_torch.controllers.nonlinear import LinearizedLQR
from bcr_torch.errors import ConfigError
from bcr_torch.inference._registry import Registry

# A loaded experiment config (``bcr_torch.running.config.ExperimentConfig``): controllers read its
# tables by name and sit below the config, which checks keys against this registry.
ExperimentConfig = Any

KINDS = ("indirect", "direct", "nonlinear", "swingup")


@dataclass(frozen=True)
class ControllerEntry:
    """``build(config) -> Controller``; ``description`` is one line for ``bcr list``."""

    key: str
    description: str
    build: Callable[[ExperimentConfig], Controller]


# One registry of controllers per experiment kind (the keys a config's `controllers` takes).
CONTROLLERS: dict[str, Registry[ControllerEntry]] = {
    kind: Registry("controllers", ConfigError) for kind in KINDS}


def register_controller(kind: str, key: str, description: str,
                        build: Callable[[ExperimentConfig], Controller]) -> None:
    if kind not in CONTROLLERS:
        raise ConfigError(f"kind must be one of {', '.join(KINDS)}; got {kind!r}")
    CONTROLLERS[kind].register(key, ControllerEntry(key, description, build))


def controller_keys(kind: str) -> tuple[str, ...]:
    return CONTROLLERS[kind].names()


def build_controller(key: str, cfg: ExperimentConfig) -> Controller:
    """The controller ``key`` of ``cfg.kind``, configured from ``cfg``."""
    return CONTROLLERS[cfg.kind].lookup(key).build(cfg)


def _oracle(cfg):
    return Oracle()


register_controller("indirect", "oracle", "the LQR gain of the true plant (the reference)",
                    _oracle)
register_controller(
    "indirect", "ce", "certainty equivalence: the gain of the posterior mean",
    lambda cfg: CertaintyEquivalent(cfg.posterior, cfg.bcr.noise_floor, cfg.ce.lazy,
                                    cfg.ts.max_period))
register_controller(
    "indirect", "ce-explore", "CE plus input exploration, std sigma0 (1 + t/tau)^(-1/4)",
    lambda cfg: ExploringCertaintyEquivalent(cfg.posterior, cfg.explore.sigma0,
                                             cfg.explore.tau, cfg.bcr.noise_floor,
                                             cfg.ce.lazy, cfg.ts.max_period))
register_controller(
    "indirect", "ts", "lazy Thompson sampling: a new sample when det(precision) doubles",
    lambda cfg: ThompsonSampling(cfg.posterior, cfg.ts.max_period, cfg.bcr.noise_floor,
                                 cfg.bcr.max_resamples, cfg.ts.temperature))
register_controller(
    "indirect", "bcr", "the Bayesian control rule: a new posterior sample every step",
    lambda cfg: BayesianControlRule(cfg.posterior, cfg.bcr.noise_floor, cfg.bcr.max_resamples,
                                    cfg.bcr.temperature))
register_controller(
    "indirect", "ofu", "optimism by sampling: the cheapest model in the credible ellipsoid",
    lambda cfg: OptimisticSampling(cfg.posterior, cfg.ofu.num_samples, cfg.ofu.delta,
                                   cfg.ts.max_period, cfg.bcr.noise_floor,
                                   cfg.ofu.temperature))
register_controller(
    "indirect", "ofu-anneal", "recommended: ofu at a temperature that decays with the "
    "information gathered",
    lambda cfg: OptimisticSampling(cfg.posterior, cfg.ofu.num_samples, cfg.ofu.delta,
                                   cfg.ts.max_period, cfg.bcr.noise_floor, "information"))
register_controller(
    "indirect", "bayes-lqr", "the gain minimising the posterior expected cost over N draws",
    lambda cfg: BayesLQR(cfg.posterior, cfg.bayes_lqr.num_samples, cfg.bayes_lqr.cap,
                         cfg.bayes_lqr.max_iter, cfg.bayes_lqr.lazy, cfg.ts.max_period,
                         cfg.bcr.noise_floor))

register_controller("direct", "pi", "Bradtke's Q-learning policy iteration (the paper's "
                    "baseline)",
                    lambda cfg: PolicyIteration(cfg.pi.improve_every, cfg.pi.exploration_std,
                                                cfg.pi.rls_init, cfg.pi.initial_cost_ratio))
register_controller("direct", "bcr", "the Bayesian control rule on the Q-function's "
                    "Cholesky factor",
                    lambda cfg: DirectBayesianControlRule(cfg.posterior,
                                                          cfg.task.cost_noise_std))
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
                        lambda cfg, key=_key: _sampled_model_mpc(key, cfg))
