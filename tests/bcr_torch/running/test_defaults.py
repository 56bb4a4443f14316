"""One set of defaults: the Python API's defaults are the config's.

Each config table is held against the signature of what it configures (read by
``inspect``/``dataclasses``, not copied), so a default changed on one side alone fails here.
"""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from bcr_torch.controllers.bayes_lqr import BayesLQR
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


class _Recorder:
    """An experiment config that records which of its tables a controller's build reads."""

    def __init__(self, cfg):
        self._cfg, self.read = cfg, set()

    def __getattr__(self, name):
        self.read.add(name)
        return getattr(self._cfg, name)


_KIND_EXPERIMENTS = {"indirect": "laplacian", "direct": "direct-massless",
                     "nonlinear": "pendulum", "swingup": "pendulum-swingup"}


@pytest.mark.parametrize("kind", sorted(_KIND_EXPERIMENTS))
def test_every_registered_controller_has_its_tables_defaults(kind):
    """Derived from the registry, not listed: each controller is built from its kind's
    config, the tables its build reads are recorded, and every table field that is also a
    parameter of the controller's class has the same default on both sides."""
    from bcr_torch.controllers.options import TABLES
    from bcr_torch.controllers.registry import CONTROLLERS
    from bcr_torch.running.config import load_config

    cfg = load_config(_KIND_EXPERIMENTS[kind])
    compared = 0
    for key, entry in CONTROLLERS[kind].items():
        recorder = _Recorder(cfg)
        controller = entry.build(recorder)
        api = _signature_defaults(type(controller))
        for table in sorted(recorder.read & set(TABLES)):
            defaults = _config_defaults(TABLES[table])
            for name in set(defaults) & set(api):
                assert defaults[name] == api[name], (kind, key, f"{table}.{name}")
                compared += 1
    if kind == "indirect":  # the learners' tables are read and compared
        assert compared >= 20


def test_the_shared_noise_floor_and_period_are_every_controllers():
    """bcr.noise_floor and ts.max_period configure every indirect learner."""
    from bcr_torch.controllers.options import BCROptions, TSOptions

    noise_floor = _config_defaults(BCROptions)["noise_floor"]
    period = _config_defaults(TSOptions)["max_period"]
    for controller in (CertaintyEquivalent, ExploringCertaintyEquivalent, ThompsonSampling,
                       OptimisticSampling, RiskTemperedOptimism, BayesLQR, BayesianControlRule):
        api = _signature_defaults(controller)
        assert api["noise_floor"] == noise_floor, controller
        if "max_period" in api:
            assert api["max_period"] == period, controller
