"""``bcr bench plan``: how often planning parses and validates configs (issue 35: one parse
and one validation per cell). Counts ``tomllib.loads`` (the experiment files and the override
values) and ``ExperimentConfig.validate`` while planning a 6-cell sweep (pointmass, 3 values
of posterior.alpha x 2 seeds) and the quick default suite."""

from __future__ import annotations

import tomllib
from unittest import mock


def count() -> list[str]:
    from bcr_torch.running import config as config_module
    from bcr_torch.suite.plan import load_suite, plan_suite
    from bcr_torch.sweep.grid import GridAxis, plan_sweep

    loads, validate = tomllib.loads, config_module.ExperimentConfig.validate
    counts = {"loads": 0, "validate": 0}

    def counting_loads(*args, **kwargs):
        counts["loads"] += 1
        return loads(*args, **kwargs)

    def counting_validate(self):
        counts["validate"] += 1
        return validate(self)

    lines = []
    with mock.patch("tomllib.loads", counting_loads), \
            mock.patch.object(config_module.ExperimentConfig, "validate", counting_validate):
        axis = GridAxis("posterior.alpha", ("0.01", "0.05", "0.2"), ("0.01", "0.05", "0.2"))
        plan = plan_sweep("pointmass", [axis], seeds=[0, 1])
        lines.append(f"6-cell sweep plan ({len(plan.cells)} cells): {counts['loads']} "
                     f"tomllib.loads, {counts['validate']} validations")
        counts.update(loads=0, validate=0)
        plan, _ = plan_suite(load_suite("default", quick=True))
        lines.append(f"quick suite plan ({len(plan.cells)} cells): {counts['loads']} "
                     f"tomllib.loads, {counts['validate']} validations")
    return lines


def main(quick: bool = False) -> None:
    for line in count():
        print(line)
