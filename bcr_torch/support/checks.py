"""Checks of backend options, one home for all backends: each raises
:class:`~bcr_torch.errors.InferenceInputError` naming the option, what was expected and what
came (a bool is not an int, NaN is in no interval, a string is not a number)."""

from __future__ import annotations

import math

import torch

from bcr_torch.errors import InferenceInputError


def int_at_least(value, name: str, low: int) -> int:
    """``value`` if it is an int (not a bool) >= ``low``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise InferenceInputError(f"{name}: expected an int >= {low}, got {value!r}")
    return value


def number_in(value, name: str, low: float, high: float, *, low_open: bool = True,
              high_open: bool = False, low_text: str | None = None) -> float:
    """``float(value)`` if it is a real number in the interval ``(low, high]`` (brackets as
    given by ``low_open`` and ``high_open``; ``high`` may be inf)."""
    fits = isinstance(value, (int, float)) and not isinstance(value, bool) \
        and not math.isnan(value)
    if fits:
        value = float(value)
        fits = (value > low if low_open else value >= low) and \
            (value < high if high_open else value <= high)
    if not fits:
        left, right = "(" if low_open else "[", ")" if high_open else "]"
        interval = "a positive number" if (low, high, low_open) == (0.0, math.inf, True) \
            else f"a number in {left}{low_text or low:g}, {high:g}{right}" if low_text is None \
            else f"a number in {left}{low_text}, {high:g}{right}"
        raise InferenceInputError(f"{name}: expected {interval}, got {value!r}")
    return value


def one_of(value, name: str, options) -> str:
    """``value`` if it is one of ``options``."""
    if value not in options:
        raise InferenceInputError(f"{name}: expected one of {list(options)}, got {value!r}")
    return value


def generator_or_none(value, name: str = "generator") -> torch.Generator | None:
    """``value`` if it is a ``torch.Generator`` or None."""
    if value is not None and not isinstance(value, torch.Generator):
        raise InferenceInputError(
            f"{name}: expected a torch.Generator or None, got {type(value).__name__}")
    return value
