"""Where each random stream of an experiment comes from: one home for their derivation.

An experiment seed S drives several streams:

- the plants, the task's random costs (``S + TASK_STREAM``), the plant noise, cost noise and
  trial starts (``S + PLANT_STREAM``) and the priming excitation (``S + PRIMING_STREAM``):
  common random numbers, identical for every controller of a comparison (the offsets live in
  :mod:`bcr_torch.running.simulate` and are unchanged);
- each controller's own sampling (posterior draws, exploration noise, MPPI's noise):
  :func:`stream_generator` ``(S, name, "controller")``, ``name`` the controller's key or the
  label a comparison gives it (``ce-explore(sigma0=0.3)``);
- a stochastic filter's (pf, svi, ngvi) own stream: one seed drawn from its controller's
  generator when the controller starts (see
  :meth:`~bcr_torch.controllers.posterior.PosteriorSpec.build`), unless
  ``posterior.options.<backend>.seed`` is set.

Why a hash and not an offset: one offset ``S + CONTROLLER_STREAM`` (the old scheme) gave every
controller of a run the same stream, so their "independent" draws were identical, and offsets
overlap across seeds (seed S's controller stream was seed S + 7919's plant stream). SHA-256
of (seed, names) gives
every (seed, controller, role) its own, unrelated 63-bit seed, the same in every process,
on every platform and in every Python version. Python's built-in ``hash`` is salted per
process for strings (``PYTHONHASHSEED``), so it would give a sweep's workers, or a resumed
run, other streams.
"""

from __future__ import annotations

import hashlib
import json

import torch

__all__ = ["stream_generator", "stream_seed"]


def stream_seed(seed: int, *names: str) -> int:
    """A 63-bit seed in ``[0, 2**63)`` for the stream ``names`` of experiment seed ``seed``.

    The first 8 bytes of ``sha256(json.dumps([seed, *names]))``, shifted right by one bit
    (so the value fits ``torch.Generator.manual_seed`` and an int64). The JSON list keeps the
    parts apart (``("ab", "c")`` and ``("a", "bc")`` differ).

    Example: ``stream_seed(0, "bcr", "controller")`` is bcr's controller stream at seed 0.
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    for name in names:
        if not isinstance(name, str):
            raise TypeError(f"stream names must be strings, got {type(name).__name__}")
    text = json.dumps([seed, *names], ensure_ascii=True, separators=(",", ":"))
    digest = hashlib.sha256(text.encode("ascii")).digest()
    return int.from_bytes(digest[:8], "big") >> 1


def stream_generator(seed: int, *names: str) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded with :func:`stream_seed` ``(seed, *names)``."""
    return torch.Generator().manual_seed(stream_seed(seed, *names))
