"""One set of defaults: the Python API's defaults are the config's.

Each config table is held against the signature of what it configures (read by
``inspect``/``dataclasses``, not copied), so a default changed on one side alone fails here.
"""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from bcr_torch.controllers.bayes_lqr import BayesLQR
from bcr_torch.controllers.direct import PolicyIteration
from bcr_torch.controllers.indirect import (
    BayesianControlRule,
    CertaintyEquivalent,
    ExploringCertaintyEquivalent,
    OptimisticSampling,
    ThompsonSampling,
)
from bcr_torch.controllers.risk_optimism import RiskTemperedOptimism
from bcr_torch.running import config
from bcr_torch.systems.tasks import LQTask


def _config_defaults(table) -> dict:
    return {f.name: (f.default if f.default is not dataclasses.MISSING else f.default_factory())
            for f in dataclasses.fields(table)}


def _signature_defaults(callable_) -> dict:
    return {name: p.default for name, p in inspect.signature(callable_).parameters.items()
            if p.default is not inspect.Parameter.empty}


def test_the_task_table_has_lqtasks_defaults():
    api = {f.name: f.default for f in dataclasses.fields(LQTask)
           if f.default is not dataclasses.MISSING}
    table = _config_defaults(config.TaskConfig)
    shared = set(api) & set(table) - {"x0"}  # x0: a tensor or None in the API, a list in TOML
    assert {"trial_length", "start", "start_radius", "prime_steps", "switch_step"} <= shared
    assert {name: table[name] for name in shared} == {name: api[name] for name in shared}
    assert table["x0"] == [] and api["x0"] is None  # both: no fixed start


# (config table, its field -> the controller's parameter, the controllers it configures)
TABLES = [
    (config.BCRConfig, {"noise_floor": "noise_floor", "max_resamples": "max_resamples",
                        "temperature": "temperature"}, [BayesianControlRule]),
    (config.CEConfig, {"lazy": "lazy"}, [CertaintyEquivalent, ExploringCertaintyEquivalent]),
    (config.ExploreConfig, {"sigma0": "sigma0", "tau": "tau", "scale": "scale"},
     [ExploringCertaintyEquivalent]),
    (config.TSConfig, {"max_period": "max_period", "temperature": "temperature"},
     [ThompsonSampling]),
    (config.OFUConfig, {"num_samples": "num_samples", "delta": "delta",
                        "temperature": "temperature"}, [OptimisticSampling]),
    (config.OFUAutoConfig, {"num_samples": "num_samples", "delta": "delta"},
     [RiskTemperedOptimism]),
    (config.BayesLQRConfig, {"num_samples": "num_samples", "cap": "cap",
                             "max_iter": "max_iter", "lazy": "lazy"}, [BayesLQR]),
    (config.PIConfig, {"improve_every": "improve_every", "exploration_std": "exploration_std",
                       "rls_init": "rls_init", "initial_cost_ratio": "initial_cost_ratio"},
     [PolicyIteration]),
]


@pytest.mark.parametrize("table, fields, controllers", TABLES,
                         ids=[t[0].__name__ for t in TABLES])
def test_each_controller_table_has_its_controllers_defaults(table, fields, controllers):
    defaults = _config_defaults(table)
    assert set(fields) <= set(defaults)
    for controller in controllers:
        api = _signature_defaults(controller)
        for field, parameter in fields.items():
            assert defaults[field] == api[parameter], (table.__name__, field, controller)


def test_the_shared_noise_floor_and_period_are_every_controllers():
    """bcr.noise_floor and ts.max_period configure every indirect learner."""
    noise_floor = _config_defaults(config.BCRConfig)["noise_floor"]
    period = _config_defaults(config.TSConfig)["max_period"]
    for controller in (CertaintyEquivalent, ExploringCertaintyEquivalent, ThompsonSampling,
                       OptimisticSampling, RiskTemperedOptimism, BayesLQR, BayesianControlRule):
        api = _signature_defaults(controller)
        assert api["noise_floor"] == noise_floor, controller
        if "max_period" in api:
            assert api["max_period"] == period, controller
