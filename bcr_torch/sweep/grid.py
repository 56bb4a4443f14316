"""What a sweep runs: grid axes, seeds and the cells they span.

A sweep is a base experiment, fixed overrides (``--set``, ``--runs``, ...), grid axes
(``--grid KEY=V1,V2``) and seeds. Each cell is one combination of axis values and one seed,
resolved here into the plain config dict that ``bcr run`` would build for it, so a worker on
another machine needs nothing but that dict. Every bad spec raises :class:`SweepError` with one
line naming the flag and what was expected.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field

from bcr_torch.errors import ConfigError, InputError
from bcr_torch.running.config import config_from_data, load_config_data, parse_override

__all__ = ["Cell", "GridAxis", "SweepError", "SweepPlan", "parse_grid", "parse_seeds",
           "plan_sweep"]

GRID_USAGE = "expected KEY=V1,V2,... (e.g. --grid posterior.alpha=0.01,0.05)"
SEEDS_USAGE = "expected a range A-B or a list of integers >= 0 (e.g. --seeds 0-9, --seeds 0,3,7)"


class SweepError(InputError):
    """A sweep spec is malformed; the message names the flag (or key) and what was expected."""


@dataclass(frozen=True)
class GridAxis:
    """One swept config key.

    Attributes:
        key: the dotted config key exactly as given (``posterior.alpha``).
        labels: each value as the user wrote it (``0.05``, ``none``): CSV cells, ids, legends.
        texts: each value as override text for :func:`~bcr_torch.running.config.load_config`
            (TOML; a bare word falls back to a string, as ``--set`` does).
    """

    key: str
    labels: tuple[str, ...]
    texts: tuple[str, ...]

    @property
    def values(self) -> tuple:
        """The parsed values (numbers, strings, lists), e.g. for a numeric plot axis."""
        return tuple(parse_override(f"v={text}")[1] for text in self.texts)


@dataclass(frozen=True)
class Cell:
    """One (axis values, seed) pair, resolved.

    Attributes:
        id: readable, filesystem-safe folder name, e.g. ``posterior.alpha=0.05__seed=3``.
        seed: the experiment seed of this cell.
        settings: ``(key, label)`` per grid axis, in grid order.
        config: the validated :class:`~bcr_torch.running.config.ExperimentConfig` as a plain dict.
    """

    id: str
    seed: int
    settings: tuple[tuple[str, str], ...]
    config: dict = field(compare=False, repr=False)


@dataclass(frozen=True)
class SweepPlan:
    """Every cell of a sweep and what spanned them (written to ``DIR/sweep.json``)."""

    experiment: str
    axes: tuple[GridAxis, ...]
    seeds: tuple[int, ...]
    fixed: tuple[str, ...]
    cells: tuple[Cell, ...]

    @property
    def controllers(self) -> list[str]:
        return list(self.cells[0].config["controllers"])

    def to_dict(self) -> dict:
        return {"experiment": self.experiment,
                "axes": [{"key": a.key, "labels": list(a.labels), "texts": list(a.texts),
                          "values": list(a.values)} for a in self.axes],
                "seeds": list(self.seeds), "fixed": list(self.fixed),
                "controllers": self.controllers,
                "cells": [{"id": c.id, "seed": c.seed, "settings": [list(s) for s in c.settings]}
                          for c in self.cells]}


def parse_grid(text: str) -> GridAxis:
    """``"posterior.alpha=0.01,0.05"`` -> a :class:`GridAxis`. Commas inside brackets or quotes
    belong to the value, so list values (``prior_mean=[0,1],[1,0]``) work."""
    if "=" not in text:
        raise SweepError(f"--grid {text!r}: {GRID_USAGE}")
    key, raw = (part.strip() for part in text.split("=", 1))
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", key):
        raise SweepError(f"--grid {text!r}: the key must be a dotted config key; {GRID_USAGE}")
    values = [v.strip() for v in _split_top_level(raw)]
    if not raw or any(not v for v in values):
        raise SweepError(f"--grid {text!r}: empty value; {GRID_USAGE}")
    return _axis(key, values, values, f"--grid {text!r}")


def axis_from_toml(key: str, values) -> GridAxis:
    """A ``[grid]`` entry of a sweep TOML (``"posterior.alpha" = [0.01, 0.05]``)."""
    where = f"grid.{key!r} in the sweep file"
    if not isinstance(values, list) or not values:
        raise SweepError(f"{where} must be a non-empty list of values, got {values!r}")
    labels = [v if isinstance(v, str) else _toml_text(v) for v in values]
    return _axis(key, labels, [_toml_text(v) for v in values], where)


def _axis(key: str, labels, texts, where: str) -> GridAxis:
    if key == "seed":
        raise SweepError(f"{where}: sweep seeds with --seeds, not --grid")
    if len(set(labels)) != len(labels):
        raise SweepError(f"{where}: a value repeats; each value must be given once")
    return GridAxis(key, tuple(labels), tuple(texts))


def _toml_text(value) -> str:
    """A TOML value written back as TOML text, for
    :func:`~bcr_torch.running.config.parse_override`."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, list):
        return "[" + ", ".join(_toml_text(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_text(v)}" for k, v in value.items()) + "}"
    return json.dumps(value)  # numbers and strings: JSON's spelling is TOML's


def _split_top_level(text: str) -> list[str]:
    """Split on commas that are outside brackets, braces and quotes."""
    parts, depth, quote, start = [], 0, None, 0
    for i, char in enumerate(text):
        if quote:
            quote = None if char == quote else quote
        elif char in "\"'":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return parts


MAX_SEEDS = 10_000  # every seed is a cell per setting, each loaded and validated up front


def parse_seeds(text: str) -> list[int]:
    """``"0-9"`` -> 0..9, ``"0,3,7"`` -> [0, 3, 7]; items may mix (``"0-4,9"``)."""
    seeds = []
    for item in (part.strip() for part in str(text).split(",")):
        match = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", item)
        if not match:
            raise SweepError(f"--seeds {text!r}: {SEEDS_USAGE}")
        low = int(match.group(1))
        high = int(match.group(2)) if match.group(2) is not None else low
        if high < low:
            raise SweepError(f"--seeds {text!r}: the range {item} is empty (A-B needs A <= B)")
        if high - low + 1 + len(seeds) > MAX_SEEDS:
            raise SweepError(f"--seeds {text!r}: more than {MAX_SEEDS} seeds; a sweep that "
                             "large should be split")
        seeds.extend(range(low, high + 1))
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"--seeds {text!r}: a seed repeats; each seed must be given once")
    return seeds


def cell_id(settings, seed: int) -> str:
    """A readable folder name; characters a shell or filesystem dislikes become ``_`` and a
    short hash of the exact settings keeps such names apart."""
    raw = "__".join([f"{k}={v}" for k, v in settings] + [f"seed={seed}"])
    safe = re.sub(r"[^A-Za-z0-9._=+-]", "_", raw)
    if safe != raw or len(safe) > 120:
        digest = hashlib.sha1(raw.encode()).hexdigest()[:8]
        safe = f"{safe[:110]}-{digest}"
    return safe


def plan_sweep(experiment: str, axes: list[GridAxis], seeds: list[int] | None = None,
               fixed: list[str] = ()) -> SweepPlan:
    """Every cell of the sweep, each config loaded and validated as ``bcr run`` would.

    Args:
        experiment: experiment name or path of an experiment TOML.
        axes: the grid; an empty list sweeps seeds only.
        seeds: experiment seeds; ``None`` takes the experiment's own seed.
        fixed: overrides applied to every cell (``key=value``, as ``--set``).

    Raises:
        SweepError: an axis or seed is bad; the message names the flag and the value.
    """
    keys = [axis.key for axis in axes]
    if len(set(keys)) != len(keys):
        raise SweepError(f"--grid {keys[0]!r}: a key is swept twice; give each key one --grid")
    fixed_keys = {text.split("=", 1)[0].strip() for text in fixed}
    for key in keys:
        if key in fixed_keys:
            raise SweepError(f"--grid {key}: the key is also fixed (by --set, --runs, --steps or "
                             "--controllers); sweep it or fix it, not both")
    data = load_config_data(experiment)  # read and parsed once for every cell
    seeds = [_base_seed(data, fixed)] if seeds is None else seeds
    if not seeds:
        raise SweepError(f"--seeds: no seeds; {SEEDS_USAGE}")
    cells = []
    for combo in itertools.product(*[list(zip(a.labels, a.texts, strict=True)) for a in axes]):
        settings = tuple((axis.key, label) for axis, (label, _) in zip(axes, combo, strict=True))
        values = [f"{a.key}={text}" for a, (_, text) in zip(axes, combo, strict=True)]
        for seed in seeds:
            cid = cell_id(settings, seed)
            try:  # one validation per cell
                cfg = config_from_data(data, [*fixed, *values, f"seed={seed}"])
            except ConfigError as error:
                raise _blame(data, fixed, axes, combo, cid, error) from None
            cells.append(Cell(cid, seed, settings, cfg.to_dict()))
    ids = [c.id for c in cells]
    if len(set(ids)) != len(ids):  # only if two labels sanitise and hash alike: never seen
        raise SweepError("two cells got the same folder name; rename a --grid value")
    return SweepPlan(experiment, tuple(axes), tuple(seeds), tuple(fixed), tuple(cells))


def _base_seed(data: dict, fixed) -> int:
    """The experiment's own seed (with the fixed overrides), validated as ``bcr run`` would."""
    return config_from_data(data, list(fixed)).seed


def _blame(data, fixed, axes, combo, cid, error) -> Exception:
    """The error of a cell that does not load, naming what is at fault: the experiment with
    its fixed overrides, one --grid entry alone, or the combination (the cell). Runs only on
    the failure path, so a good plan validates each cell once."""
    try:
        config_from_data(data, list(fixed))
    except ConfigError as base_error:
        return base_error  # the experiment itself (or a fixed override) is at fault
    for axis, (label, text) in zip(axes, combo, strict=True):
        try:
            config_from_data(data, [*fixed, f"{axis.key}={text}"])
        except ConfigError as entry_error:
            return SweepError(f"--grid {axis.key}={label}: {entry_error}")
    return SweepError(f"cell {cid}: {error}")
