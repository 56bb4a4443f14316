"""How much memory an experiment will need, checked before it allocates anything.

The estimate is calibrated on measured peaks (``/usr/bin/time -f %M`` of ``bcr run``, float64,
one thread): the point mass (d = 24) with Kalman/UKF/CE takes about 80 d^2 numbers per run
(posterior covariance, its temporaries, the per-run Riccati batch), a particle filter about
11 P d more, each controller's trace 7 numbers per run and step (all are kept until the
summary, which adds about 4 more), plus about 350 MB for the interpreter, torch
and Pyro. It is an estimate, within a factor of about 2: it refuses only what clearly cannot
fit.
"""

from __future__ import annotations

import warnings

from bcr_torch.errors import InputError

__all__ = ["available_memory", "check_memory", "estimate_memory"]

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


class MemoryRefused(InputError):
    """The experiment clearly needs more memory than the machine has."""


def estimate_memory(cfg) -> int:
    """Bytes an :class:`~bcr_torch.running.config.ExperimentConfig` will need at its peak (one
    controller at a time)."""
    from bcr_torch.systems.plant_types import get_plant_type

    # The sizes from the config alone: a plant of 10^5 states must not be built to learn that
    # it does not fit.
    n, m = get_plant_type(cfg.plant.type).dimensions(cfg.plant)
    d = {"indirect": n * (n + m), "direct": (n + m) * (n + m + 1) // 2}.get(cfg.kind,
                                                                           (n + m) ** 2)
    # Every controller's trace stays in memory until the summary, which adds a few (T, B)
    # temporaries of its own.
    traces = _PER_RUN_STEP * cfg.steps * len(cfg.controllers) + _SUMMARY_COPIES * cfg.steps
    numbers = _PER_RUN_COV * d * d + traces
    if cfg.posterior.backend == "pf":
        numbers += _PER_RUN_PARTICLE * _particles(cfg) * d
    models = _models(cfg)
    if models:
        numbers += models[1] * (d + _PER_MODEL_SQUARES * n * n)
    draws = _draws(cfg)
    if draws:
        numbers += draws[1] * (n + 2) * d
    return _BASE_BYTES + 8 * cfg.runs * numbers


def _options(cfg):
    """The active backend's options, defaults filled in (its Options dataclass)."""
    from bcr_torch.inference import BACKENDS

    return BACKENDS[cfg.posterior.backend].Options(**cfg.posterior.backend_options())


def _particles(cfg) -> int:
    return int(_options(cfg).num_particles)


def _models(cfg) -> tuple[str, int] | None:
    """The largest number of models per run a controller of ``cfg`` holds at once, with the
    option that sets it."""
    from bcr_torch.controllers.registry import configured_for

    sizes = []
    for label in cfg.controllers:  # a label's own settings (ofu(num_samples=8)) count
        key, own = configured_for(label, cfg)
        if key in ("ofu", "ofu-anneal"):
            sizes.append(("ofu.num_samples", int(own.ofu.num_samples)))
        elif key == "ofu-auto":
            sizes.append(("ofu_auto.num_samples", int(own.ofu_auto.num_samples)))
        elif key == "bayes-lqr":
            sizes.append(("bayes_lqr.num_samples", int(own.bayes_lqr.num_samples)))
    if cfg.kind == "swingup":  # the planner's candidates, times the draws of bayes-mpc
        draws = int(cfg.mpc.draws) if "bayes-mpc" in cfg.controllers else 1
        sizes.append(("mpc.samples x mpc.draws", int(cfg.mpc.samples) * draws))
    return max(sizes, key=lambda s: s[1]) if sizes else None


def _draws(cfg) -> tuple[str, int] | None:
    """The variational backends' Monte Carlo draws per run and step, with their option."""
    backend = cfg.posterior.backend
    if backend not in ("svi", "ngvi"):
        return None
    options = _options(cfg)
    sizes = [(f"posterior.options.{backend}.num_samples", int(options.num_samples))]
    if backend == "svi":
        sizes.append(("posterior.options.svi.elbo_draws", int(options.elbo_draws)))
    return max(sizes, key=lambda s: s[1])


def _sizes(cfg) -> str:
    """The sizes that drive the estimate, for the refusal's message."""
    from bcr_torch.systems.plant_types import get_plant_type

    n, m = get_plant_type(cfg.plant.type).dimensions(cfg.plant)
    text = f"runs = {cfg.runs} x steps = {cfg.steps} with n = {n} states and m = {m} inputs"
    if cfg.posterior.backend == "pf":
        text += f" and {_particles(cfg)} particles"
    for size in (_models(cfg), _draws(cfg)):
        if size and size[1] > 1000:  # an option that matters: name it
            text += f" and {size[0]} = {size[1]}"
    return text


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


def check_memory(cfg) -> int:
    """Refuse (:class:`MemoryRefused`, one line) a config that needs more memory than is
    available; warn in one line when it needs more than half of it. Returns the estimate."""
    need = estimate_memory(cfg)
    have = available_memory()
    if have is None:
        return need
    gib = 2**30
    if need > have:
        raise MemoryRefused(f"{_sizes(cfg)} needs about {need / gib:.1f} GiB of memory, "
                            f"{have / gib:.1f} GiB are available; use fewer --runs (or split "
                            "them over seeds with `bcr sweep`), a smaller plant or smaller "
                            "size options")
    if need > have / 2:
        warnings.warn(f"{cfg.name}: this run needs about {need / gib:.1f} GiB of the "
                      f"{have / gib:.1f} GiB available", stacklevel=2)
    return need
