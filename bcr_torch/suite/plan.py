"""A suite as the user states it (a suite TOML and ``bcr suite`` flags), planned as sweep cells.

A suite TOML (``experiments/suites/default.toml``)::

    description = "..."
    base = "laplacian"        # the experiment whose posterior and controller settings every
                              # cell shares; its [plant] and [cost] are replaced by the system's
    systems = ["laplacian", "chained-integrator"]
    regimes = ["primed", "unprimed"]
    controllers = ["oracle", "ce", "ce-explore", "bcr"]
    explore_levels = [0.1, 0.3, 1.0]  # ce-explore runs once per sigma0 level (default)
    seeds = "0-4"
    runs = 20
    steps = 1000

    [quick]                   # the smoke size of --quick
    seeds = "0"
    runs = 4
    steps = 200

Each (system, regime, seed) is one sweep cell with a complete config: the base experiment's
tables, the system's ``[plant]``, ``[cost]`` and ``[task]`` keys, the suite's sizes, then the
regime's overrides. The sweep machinery runs them (resume, retries, local or Ray workers).

``ce-explore`` in ``controllers`` stands for one controller per level of ``explore_levels``,
``ce-explore(sigma0=0.1)``, ``ce-explore(sigma0=0.3)``, ..., each an ordinary controller of the
cell (same noise as the rest), sigma0 in units of the process noise's scale (``explore.scale =
"noise"``): the scoreboard's CE baseline is the best of ``ce`` and these levels in hindsight.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from bcr_torch.errors import ConfigError
from bcr_torch.running.config import PlantConfig, config_from_data, experiments_folder, from_dict
from bcr_torch.suite.regimes import REGIMES, SystemInfo
from bcr_torch.sweep.grid import Cell, GridAxis, SweepError, SweepPlan, cell_id, parse_seeds
from bcr_torch.systems.catalogue import SYSTEMS, output_feedback_systems
from bcr_torch.systems.plant_types import get_plant_type

__all__ = ["SuiteSpec", "load_suite", "plan_suite", "suite_path"]

_KEYS = {"description": str, "base": str, "systems": list, "regimes": list,
         "controllers": list, "explore_levels": list, "seeds": (str, list), "runs": int,
         "steps": int, "quick": dict}
# sigma0 of ce-explore, in units of the process noise's scale: the grid of Mania et al. 2019's
# and Dean et al. 2018's exploration levels (docs/regret.md); the baseline is the best of them.
EXPLORE_LEVELS = (0.1, 0.3, 1.0)
_QUICK_KEYS = ("seeds", "runs", "steps")


@dataclass
class SuiteSpec:
    """A suite, checked: names that exist, sizes >= 1."""

    name: str
    description: str
    base: str
    systems: list[str]
    regimes: list[str]
    controllers: list[str]  # labels: ce-explore expanded into one label per explore level
    seeds: list[int]
    runs: int
    steps: int
    quick: bool = False


def suite_path(name: str) -> Path:
    """``experiments/suites/NAME.toml``, or ``name`` itself if it is a .toml path."""
    if name.endswith(".toml"):
        path = Path(name)
    else:
        path = experiments_folder() / "suites" / f"{name}.toml"
        if not path.is_file():
            shipped = sorted(p.stem for p in (experiments_folder() / "suites").glob("*.toml"))
            raise SweepError(f"unknown suite {name!r}; shipped: {', '.join(shipped)} (or give a "
                             "suite .toml path)")
    if not path.is_file():
        raise SweepError(f"suite file {str(path)!r} does not exist or is not a file")
    return path


def _names(flag: str, given: list, valid: dict) -> list[str]:
    names = [str(n).strip() for n in given if str(n).strip()]
    if not names:
        raise SweepError(f"{flag}: no names given; valid: {', '.join(valid)}")
    for name in names:
        if name not in valid:
            raise SweepError(f"{flag}: unknown name {name!r}; valid: {', '.join(valid)}")
    if len(set(names)) != len(names):
        raise SweepError(f"{flag}: a name repeats; give each once")
    return names


def explore_levels(given) -> tuple[float, ...]:
    """The sigma0 grid, checked: numbers > 0 and finite, none twice."""
    if isinstance(given, str):
        given = [part for part in given.split(",") if part.strip()]
    levels = []
    for value in given:
        try:
            level = float(value)
        except (TypeError, ValueError):
            raise SweepError(f"--explore-levels: {value!r} is not a number; give sigma0 "
                             "levels > 0, e.g. 0.1,0.3,1") from None
        if not (level > 0 and math.isfinite(level)):
            raise SweepError(f"--explore-levels: every sigma0 level must be a finite number "
                             f"> 0, got {value!r}")
        levels.append(level)
    if not levels:
        raise SweepError("--explore-levels: no level given; e.g. 0.1,0.3,1")
    if len(set(levels)) != len(levels):
        raise SweepError(f"--explore-levels: a level repeats: {given!r}")
    return tuple(levels)


def expand_controllers(keys: list[str], levels: tuple[float, ...]) -> list[str]:
    """``ce-explore`` -> one label per level, ``ce-explore(sigma0=L)``; other keys as given."""
    from bcr_torch.controllers.registry import controller_label

    labels = []
    for key in keys:
        if key == "ce-explore":
            labels += [controller_label(key, sigma0=level) for level in levels]
        else:
            labels.append(key)
    return labels


def load_suite(name: str, quick: bool = False, systems=None, regimes=None, controllers=None,
               seeds: str | None = None, levels=None, runs: int | None = None,
               steps: int | None = None) -> SuiteSpec:
    """The suite ``name`` (shipped name or path), with the flags' choices replacing the file's
    lists; ``quick`` takes the file's ``[quick]`` sizes, ``runs`` and ``steps`` (``--runs``,
    ``--steps``) replace either; ``levels``: the sigma0 grid of ``ce-explore`` (default: the
    file's ``explore_levels``, else :data:`EXPLORE_LEVELS`)."""
    path = suite_path(name)
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise SweepError(f"malformed TOML in {path}: {error}") from None
    for key, value in data.items():
        kind = _KEYS.get(key)
        if kind is None:
            raise SweepError(f"unknown suite key {key!r} in {path}; valid keys: "
                             f"{', '.join(sorted(_KEYS))}")
        if not isinstance(value, kind) or isinstance(value, bool):
            raise SweepError(f"{key} in {path} has the wrong type: {value!r}")
    for key in ("base", "systems", "regimes", "controllers", "runs", "steps"):
        if key not in data:
            raise SweepError(f"{path} needs {key!r}")
    sizes = {k: data.get(k) for k in _QUICK_KEYS}
    if quick:
        extra = set(data.get("quick", {})) - set(_QUICK_KEYS)
        if extra:
            raise SweepError(f"quick.{sorted(extra)[0]} in {path}: [quick] sets only "
                             f"{', '.join(_QUICK_KEYS)}")
        sizes.update(data.get("quick", {}))
    for key in ("runs", "steps"):
        if not isinstance(sizes[key], int) or isinstance(sizes[key], bool) or sizes[key] < 1:
            raise SweepError(f"{key} in {path} must be an integer >= 1, got {sizes[key]!r}")
    for key, flag in (("runs", runs), ("steps", steps)):
        if flag is not None:
            if not isinstance(flag, int) or isinstance(flag, bool) or flag < 1:
                raise SweepError(f"--{key} must be an integer >= 1, got {flag!r}")
            sizes[key] = flag
    seed_text = seeds if seeds is not None else sizes.get("seeds", "0")
    if isinstance(seed_text, list):
        seed_text = ",".join(str(s) for s in seed_text)
    from bcr_torch.controllers.registry import controller_keys

    valid_controllers = {k: None for k in controller_keys("indirect")}
    keys = _names("--controllers", controllers if controllers is not None
                  else data["controllers"], valid_controllers)
    grid = explore_levels(levels if levels is not None
                          else data.get("explore_levels", EXPLORE_LEVELS))
    return SuiteSpec(
        path.stem, data.get("description", ""), data["base"],
        _names("--systems", systems if systems is not None else data["systems"], SYSTEMS),
        _names("--regimes", regimes if regimes is not None else data["regimes"], REGIMES),
        expand_controllers(keys, grid), parse_seeds(seed_text), sizes["runs"], sizes["steps"],
        quick)


def system_info(name: str) -> SystemInfo:
    """n, m, the shared F (if one plant serves every run) of system ``name``."""
    import torch

    system = SYSTEMS[name]
    plant_cfg = from_dict(PlantConfig, dict(system.plant), "plant.")
    plant = get_plant_type(plant_cfg.type).build(plant_cfg, 1, torch.Generator().manual_seed(0))
    single = plant.F.dim() == 2 and plant_cfg.type != "random"  # one plant for every run
    return SystemInfo(plant.state_dim, plant.control_dim, plant.F if single else None,
                      system.matrices is not None, plant.G if single else None,
                      plant.noise_cov if system.matrices is not None else None)


def _base_data(base: str) -> dict:
    path = Path(base) if base.endswith(".toml") else experiments_folder() / f"{base}.toml"
    if not path.is_file():
        raise SweepError(f"the suite's base experiment {base!r} does not exist")
    return tomllib.loads(path.read_text())


def plan_suite(spec: SuiteSpec) -> tuple[SweepPlan, list[dict]]:
    """The suite's cells as a sweep plan, and the (system, regime) pairs left out, each with
    the regime's reason. Every cell's config is loaded and validated here."""
    base = _base_data(spec.base)
    cells, skipped = [], []
    for system_name in spec.systems:
        system = SYSTEMS[system_name]
        if system_name in output_feedback_systems():  # its controllers see y, not x
            skipped += [{"system": system_name, "regime": regime_name,
                         "reason": "an output-feedback system: the suite's controllers see "
                                   "the state (docs/lqg.md)"} for regime_name in spec.regimes]
            continue
        info = system_info(system_name)
        for regime_name in spec.regimes:
            overrides = REGIMES[regime_name].overrides(info, spec.steps)
            if isinstance(overrides, str):
                skipped.append({"system": system_name, "regime": regime_name,
                                "reason": overrides})
                continue
            data = {k: v for k, v in base.items() if k not in ("plant", "cost", "paper",
                                                              "paper_table")}
            data["plant"] = dict(system.plant)
            data["cost"] = dict(system.cost)
            data["task"] = {**base.get("task", {}), **system.task}
            data["name"] = f"{system_name}-{regime_name}"
            data["description"] = f"{system.description}; regime {regime_name}"
            sizes = [f"runs={spec.runs}", f"steps={spec.steps}",
                     f"window={max(1, spec.steps // 2)}",
                     "controllers=[" + ", ".join(f'"{c}"' for c in spec.controllers) + "]"]
            settings = (("system", system_name), ("regime", regime_name))
            for seed in spec.seeds:
                cid = cell_id(settings, seed)
                try:
                    cfg = config_from_data(data, [*sizes, *overrides, f"seed={seed}"])
                except ConfigError as error:
                    raise SweepError(f"suite cell {cid}: {error}") from None
                cells.append(Cell(cid, seed, settings, cfg.to_dict()))
    if not cells:
        raise SweepError("the suite has no cells: every regime chosen is inapplicable to every "
                         "system chosen")
    axes = (_axis("system", spec.systems), _axis("regime", spec.regimes))
    plan = SweepPlan(f"suite {spec.name}", axes, tuple(spec.seeds), (), tuple(cells))
    return plan, skipped


def _axis(key: str, names: list[str]) -> GridAxis:
    return GridAxis(key, tuple(names), tuple(f'"{n}"' for n in names))
