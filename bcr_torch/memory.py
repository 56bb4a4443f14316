"""The one memory estimate of a batch of runs, and the refusal of what clearly cannot fit.

Calibrated on measured peaks (``/usr/bin/time -f %M`` of ``bcr run``, float64, one thread):
the point mass (d = 24) with Kalman/UKF/CE takes about 80 d^2 numbers per run (posterior
covariance, its temporaries, the per-run Riccati batch), a particle filter about 11 P d more,
each controller's trace 7 numbers per run and step (all are kept until the summary, which
adds about 4 more), plus about 350 MB for the interpreter, torch and Pyro. An estimate,
within a factor of about 2: it refuses only what clearly cannot fit. A config's sizes are
read in :mod:`bcr_torch.running.resources`; a task built in Python is checked here
(:func:`check_task_memory`), so both ask the same formula.
"""

from __future__ import annotations

from bcr_torch.errors import InputError

__all__ = ["MemoryRefused", "available_memory", "check_task_memory", "estimate_bytes",
           "refuse_beyond"]

_BASE_BYTES = 350 * 2**20
_PER_RUN_COV = 80  # numbers per run per d^2 (Gaussian posteriors and their temporaries)
_PER_RUN_PARTICLE = 11  # numbers per run per P d (particles, weights, proposals)
_PER_RUN_STEP = 7  # trace records per run and step, per controller
_SUMMARY_COPIES = 4  # (T, B) temporaries of the summary (excess, cumulative sums, masks)
# Controllers and backends that hold several models or draws per run at once: per model a
# sampled (F, G) and its Riccati solve's temporaries (about 20 n^2), per draw a parameter,
# its prediction and its Jacobian (about (k + 2) d). Not calibrated like the terms above: an
# upper estimate, so that a size option of millions is refused before it allocates.
_PER_MODEL_SQUARES = 20
# A planner's rollouts (the swing-up's MPPI): per simulated step its state, input and cost, in
# a few copies (the rollout, the perturbed inputs, the weights' temporaries). An upper
# estimate too: a horizon of 10^9 s is refused before pytorch-mppi allocates it.
_PER_ROLLOUT_STEP = 4


class MemoryRefused(InputError):
    """The experiment clearly needs more memory than the machine has."""


def estimate_bytes(runs: int, n: int, *, d: int = 0, steps: int = 0, controllers: int = 0,
                   particles: int = 0, models: int = 0, draws: int = 0,
                   rollout_steps: int = 0) -> int:
    """Bytes at the peak of ``runs`` runs of a plant with ``n`` states: the one formula behind
    :func:`~bcr_torch.running.resources.estimate_memory` (a config) and
    :func:`check_task_memory` (a task built in Python).

    Args:
        d: parameters of a posterior per run (0: none); steps: recorded steps per controller;
        controllers: controllers whose traces are kept; particles: a particle filter's;
        models: models (and Riccati solves) held per run at once; draws: Monte Carlo draws
        per run and step; rollout_steps: a planner's simulated steps held per run at once
        (candidates x draws x horizon steps), each its state, input and cost.
    """
    # Every controller's trace stays in memory until the summary, which adds a few (T, B)
    # temporaries of its own.
    traces = steps * (_PER_RUN_STEP * controllers + _SUMMARY_COPIES) if controllers else 0
    numbers = _PER_RUN_COV * d * d + traces + _PER_RUN_PARTICLE * particles * d \
        + models * (d + _PER_MODEL_SQUARES * n * n) + draws * (n + 2) * d \
        + _PER_ROLLOUT_STEP * rollout_steps * (n + 2)
    return _BASE_BYTES + 8 * runs * numbers


def available_memory() -> int | None:
    """Bytes the system can still give (MemAvailable plus free swap), None if unknown."""
    try:
        with open("/proc/meminfo") as handle:
            info = {line.split(":")[0]: int(line.split()[1]) * 1024 for line in handle}
    except (OSError, ValueError, IndexError):
        return None
    if "MemAvailable" not in info:
        return None
    return info["MemAvailable"] + info.get("SwapFree", 0)


def check_task_memory(runs: int, n: int, m: int) -> int:
    """Refuse (:class:`MemoryRefused`) a task of ``runs`` runs whose plants and per-run
    Riccati solves (its reference gain) alone need more memory than is available: the task
    an API call builds, before it allocates anything. Returns the estimate."""
    # Without the interpreter's own base: a running process has it already, outside what
    # available_memory() reports as free.
    need = estimate_bytes(runs, n, models=1) - _BASE_BYTES
    have = available_memory()
    if have is not None:
        refuse_beyond(need, have, f"num_runs = {runs} runs with n = {n} states and m = {m} "
                       "inputs", "use fewer num_runs (and more seeds, one after another)")
    return need


def refuse_beyond(need: int, have: int, sizes: str, advice: str) -> None:
    gib = 2**30
    if need > have:
        raise MemoryRefused(f"{sizes} needs about {need / gib:.1f} GiB of memory, "
                            f"{have / gib:.1f} GiB are available; {advice}")
