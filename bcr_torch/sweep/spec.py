"""A sweep as the user states it: ``bcr sweep`` flags, a sweep TOML, or both (flags win).

A sweep TOML names its experiment with ``experiment`` and its axes in a ``[grid]`` table::

    experiment = "pointmass"            # a name, or an experiment .toml relative to this file
    out = "results/alpha-drift"         # relative to where bcr runs, as --out
    seeds = "0-9"                       # or a list [0, 3, 7]
    controllers = ["bcr", "ce-explore"]
    runs = 20
    steps = 1500
    set = ["window=900"]                # fixed overrides, as --set
    engine = "local"                    # or "ray", with address = "auto" or "HOST:PORT"
    workers = 2
    retries = 1

    [grid]
    "posterior.alpha" = [0.01, 0.05, 0.2]
    "posterior.drift" = ["none", "robbins_monro"]

The ``experiment`` key tells a sweep TOML from an experiment TOML (which never has one).
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from bcr_torch.controllers.registry import split_controller_list
from bcr_torch.sweep.grid import GridAxis, SweepError, axis_from_toml, parse_grid, parse_seeds

__all__ = ["ENGINES", "SweepSpec", "is_sweep_file", "spec_from_args"]

ENGINES = ("local", "ray")
_FILE_KEYS = {"experiment": str, "out": str, "grid": dict, "seeds": (str, list),
              "controllers": list, "runs": int, "steps": int, "set": list, "engine": str,
              "workers": int, "address": str, "retries": int}


@dataclass
class SweepSpec:
    """Everything ``bcr sweep`` needs, checked: see :func:`spec_from_args`."""

    experiment: str
    axes: list[GridAxis]
    out: str
    seeds: list[int] | None = None
    fixed: list[str] = field(default_factory=list)
    engine: str = "local"
    workers: int | None = None
    address: str | None = None
    retries: int = 1


def is_sweep_file(path: str) -> bool:
    """Whether ``path`` is a sweep TOML (it has a top-level ``experiment`` key)."""
    target = Path(path)
    if target.suffix != ".toml" or not target.is_file():
        return False
    try:
        return "experiment" in tomllib.loads(target.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError):
        return False  # load_config reports a malformed file with its own message


def _load_file(path: Path) -> dict:
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise SweepError(f"malformed TOML in {path}: {error}") from None
    for key, value in data.items():
        if key not in _FILE_KEYS:
            raise SweepError(f"unknown sweep key {key!r} in {path}; valid keys: "
                             f"{', '.join(sorted(_FILE_KEYS))}")
        kind = _FILE_KEYS[key]
        if not isinstance(value, kind) or isinstance(value, bool):
            names = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
            raise SweepError(f"{key} in {path} must be {names}, got {value!r}")
    experiment = data["experiment"]
    if experiment.endswith(".toml") and not Path(experiment).is_absolute():
        data["experiment"] = str(path.parent / experiment)
    return data


def spec_from_args(args) -> SweepSpec:
    """Merge a sweep TOML (if ``args.experiment`` is one) with the flags; flags win, and a
    ``--grid`` for a key of the file's ``[grid]`` replaces that axis."""
    file = _load_file(Path(args.experiment)) if is_sweep_file(args.experiment) else {}
    experiment = file.get("experiment", args.experiment)
    axes = {key: axis_from_toml(key, values) for key, values in file.get("grid", {}).items()}
    for text in args.grid:
        axis = parse_grid(text)
        axes[axis.key] = axis
    seeds = args.seeds if args.seeds is not None else file.get("seeds")
    if isinstance(seeds, list):
        if not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
            raise SweepError(f"seeds in the sweep file must be a non-empty list of integers or "
                             f"a range \"A-B\", got {seeds!r}")
        seeds = ",".join(str(s) for s in seeds)
    fixed = [*file.get("set", []), *args.set]
    runs = args.runs if args.runs is not None else file.get("runs")
    steps = args.steps if args.steps is not None else file.get("steps")
    for name, value in (("runs", runs), ("steps", steps)):
        if value is not None:
            if value < 1:
                raise SweepError(f"--{name} must be >= 1, got {value}")
            fixed.append(f"{name}={value}")
    controllers = split_controller_list(args.controllers) if args.controllers is not None \
        else file.get("controllers")
    if controllers is not None:
        keys = [k.strip() for k in controllers if isinstance(k, str) and k.strip()]
        if not keys:  # an empty list would mean every controller of the kind
            given = args.controllers if args.controllers is not None else controllers
            raise SweepError(f"--controllers names no controller (got {given!r}); give "
                             "keys such as ce,bcr")
        fixed.append("controllers=" + json.dumps(keys))
    out = args.out or file.get("out")
    if not out:
        raise SweepError("--out: the sweep needs an output folder (--out DIR or out = \"DIR\" "
                         "in the sweep file)")
    engine = args.engine or file.get("engine", "local")
    if engine not in ENGINES:
        raise SweepError(f"--engine must be one of {', '.join(ENGINES)}; got {engine!r}")
    workers = args.workers if args.workers is not None else file.get("workers")
    if workers is not None and workers < 1:
        raise SweepError(f"--workers must be >= 1, got {workers}")
    address = args.address or file.get("address")
    if address and engine != "ray":
        raise SweepError("--address joins a Ray cluster; it needs --engine ray")
    retries = args.retries if args.retries is not None else file.get("retries", 1)
    if retries < 0:
        raise SweepError(f"--retries must be >= 0, got {retries}")
    return SweepSpec(experiment, list(axes.values()), out,
                     parse_seeds(seeds) if seeds is not None else None, fixed, engine,
                     workers, address, retries)
