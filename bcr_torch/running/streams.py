"""Where each random stream of an experiment comes from: one home for their derivation.

An experiment seed S drives these streams:

- common random numbers, identical for every controller of a comparison: the plants and the
  task's random costs (``S + TASK_STREAM``), the plant noise, cost noise and trial starts
  (``S + PLANT_STREAM``) and the priming excitation (``S + PRIMING_STREAM``);
- each controller's own sampling (posterior draws, exploration noise, MPPI's perturbations):
  :func:`stream_generator` ``(S, name, "controller")``, ``name`` the controller's label in
  the comparison (its entry in the config's ``controllers``, e.g. ``bcr`` or
  ``ce-explore(sigma0=0.3)``; :func:`~bcr_torch.running.simulate.simulate` takes the
  controller's key where it is given none);
- a stochastic filter's (pf, svi, ngvi) own stream: a seed drawn from its controller's
  generator when the controller starts, the first draw of that stream (see
  :meth:`~bcr_torch.controllers.posterior.PosteriorSpec.build`), unless
  ``posterior.options.<backend>.seed`` is set, which then wins.

:func:`random_streams` writes all of this down for ``config.json``. Checkpoints save every
generator's state, so a resumed run continues each stream where it stopped.

Why a hash and not an offset: one offset ``S + CONTROLLER_STREAM`` (the old scheme) gave every
controller of a run the same stream, so their "independent" draws were identical, and offsets
overlap across seeds (seed S's controller stream was seed S + 7919's plant stream). SHA-256 of
(seed, names) gives every (seed, controller, role) its own, unrelated 63-bit seed, the same in
every process, on every platform and in every Python version. Python's built-in ``hash`` is
salted per process for strings (``PYTHONHASHSEED``), so it would give a sweep's workers, or a
resumed run, other streams.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping

import torch

__all__ = [
    "LARGEST_SEED",
    "PLANT_STREAM",
    "PRIMING_STREAM",
    "TASK_STREAM",
    "random_streams",
    "stream_generator",
    "stream_seed",
]

# Offsets of the common random streams from the experiment seed (unchanged since the first
# release, so old folders keep their plants, noise and priming data).
PLANT_STREAM, PRIMING_STREAM = 0, 15485863
TASK_STREAM = 104729
# The largest experiment seed: torch seeds are 64-bit and the offsets above are below 2^24.
LARGEST_SEED = 2**63 - 2**24
CONTROLLER_ROLE = "controller"  # the role name of a controller's own stream

DERIVATION = (
    "stream_seed(seed, *names) = int.from_bytes(sha256(json.dumps([seed, *names], "
    "separators=(',', ':')).encode('ascii')).digest()[:8], 'big') >> 1; each controller's "
    "generator is seeded with stream_seed(seed, label, 'controller'); a pf/svi/ngvi filter "
    "takes the first draw torch.randint(0, 2**63 - 1, (), generator=controller generator) as "
    "its seed unless posterior.options.<backend>.seed is set; plants and costs, plant noise and "
    "starts, and priming use seed + offset, common to every controller"
)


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


def random_streams(seed: int, controllers: Mapping[str, object]) -> dict:
    """How experiment seed ``seed`` seeds every stream, as ``config.json`` records it.

    Args:
        seed: the experiment seed.
        controllers: ``{label: controller}``, the controllers of the run under the labels
            their streams are named by, each started once (as
            :func:`~bcr_torch.running.experiment.build_experiment` leaves them), so that a
            controller that built a filter has its ``filter``.

    Returns:
        ``{"derivation", "seed", "task_seed", "plant_seed", "priming_seed", "controllers"}``,
        ``controllers[label]`` = ``{"names": [label, "controller"], "seed": <its generator's
        seed>}`` plus, for a pf/svi/ngvi filter, ``"filter": {"backend", "seed", "from"}``
        (``from``: ``"controller stream"`` or ``"posterior.options.<backend>.seed"``).
    """
    from bcr_torch.controllers.posterior import filter_seed, is_stochastic

    out = {
        "derivation": DERIVATION,
        "seed": seed,
        "task_seed": seed + TASK_STREAM,
        "plant_seed": seed + PLANT_STREAM,
        "priming_seed": seed + PRIMING_STREAM,
        "controllers": {},
    }
    for label, controller in controllers.items():
        entry = {
            "names": [label, CONTROLLER_ROLE],
            "seed": stream_seed(seed, label, CONTROLLER_ROLE),
        }
        spec = getattr(controller, "posterior", None)
        if (
            getattr(controller, "filter", None) is not None
            and spec is not None
            and is_stochastic(spec.backend)
        ):
            explicit = spec.backend_options().get("seed")
            if explicit is None:
                drawn = filter_seed(spec.backend, stream_generator(seed, label, CONTROLLER_ROLE))
                entry["filter"] = {
                    "backend": spec.backend,
                    "seed": drawn,
                    "from": "controller stream",
                }
            else:
                entry["filter"] = {
                    "backend": spec.backend,
                    "seed": explicit,
                    "from": f"posterior.options.{spec.backend}.seed",
                }
        out["controllers"][label] = entry
    return out
