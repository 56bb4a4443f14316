"""How much memory an experiment will need, checked before it allocates anything: the sizes a
config implies (runs, steps, plant, posterior and controller options) through the one estimate
of :mod:`bcr_torch.memory`, which has the calibration.
"""

from __future__ import annotations

import warnings

from bcr_torch.memory import MemoryRefused, available_memory, estimate_bytes, refuse_beyond

__all__ = ["MemoryRefused", "available_memory", "check_memory", "estimate_memory"]


def estimate_memory(cfg) -> int:
    """Bytes an :class:`~bcr_torch.running.config.ExperimentConfig` will need at its peak (one
    controller at a time)."""
    from bcr_torch.systems.plant_types import get_plant_type

    # The sizes from the config alone: a plant of 10^5 states must not be built to learn that
    # it does not fit.
    n, m = get_plant_type(cfg.plant.type).dimensions(cfg.plant)
    d = {"indirect": n * (n + m), "direct": (n + m) * (n + m + 1) // 2}.get(cfg.kind,
                                                                           (n + m) ** 2)
    models, draws, rollout = _models(cfg), _draws(cfg), _rollout(cfg)
    return estimate_bytes(cfg.runs, n, d=d, steps=cfg.steps, controllers=len(cfg.controllers),
                          particles=_particles(cfg) if cfg.posterior.backend == "pf" else 0,
                          models=models[1] if models else 0, draws=draws[1] if draws else 0,
                          rollout_steps=rollout[1] if rollout else 0)


def _rollout(cfg) -> tuple[str, int] | None:
    """The swing-up planner's simulated steps per run at once (candidates x draws x horizon
    steps), with the options that set them."""
    if cfg.kind != "swingup":
        return None
    draws = int(cfg.mpc.draws) if "bayes-mpc" in cfg.controllers else 1
    # the horizon in steps, as the planner rounds it (MPPIController.horizon_steps), computed
    # in floats so that a horizon of 1e300 s is refused, not an OverflowError
    horizon = max(1.0, float(cfg.mpc.horizon_s) / float(cfg.plant.dt))
    total = float(cfg.mpc.samples) * draws * horizon
    return "mpc.samples x mpc.draws x mpc.horizon_s / plant.dt", int(min(total, 2.0**62))


def _options(cfg):
    """The active backend's options, defaults filled in (its Options dataclass)."""
    from bcr_torch.inference import BACKENDS

    return BACKENDS[cfg.posterior.backend].Options(**cfg.posterior.backend_options())


def _particles(cfg) -> int:
    return int(_options(cfg).num_particles)


def _models(cfg) -> tuple[str, int] | None:
    """The largest number of models per run a controller of ``cfg`` holds at once, with the
    option that sets it."""
    from bcr_torch.controllers.registry import CONTROLLERS, configured_for

    sizes = []
    for label in cfg.controllers:  # a label's own settings (ofu(num_samples=8)) count
        key, own = configured_for(label, cfg)
        models = CONTROLLERS[cfg.kind].lookup(key).models  # declared at its registration
        if models is not None:
            sizes.append(models(own))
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
    for size in (_models(cfg), _draws(cfg), _rollout(cfg)):
        if size and size[1] > 1000:  # an option that matters: name it
            text += f" and {size[0]} = {size[1]}"
    return text


def check_memory(cfg) -> int:
    """Refuse (:class:`MemoryRefused`, one line) a config that needs more memory than is
    available; warn in one line when it needs more than half of it. Returns the estimate."""
    need = estimate_memory(cfg)
    have = available_memory()
    if have is None:
        return need
    gib = 2**30
    refuse_beyond(need, have, _sizes(cfg), "use fewer --runs (or split them over seeds with "
                   "`bcr sweep`), a smaller plant or smaller size options")
    if need > have / 2:
        warnings.warn(f"{cfg.name}: this run needs about {need / gib:.1f} GiB of the "
                      f"{have / gib:.1f} GiB available", stacklevel=2)
    return need
