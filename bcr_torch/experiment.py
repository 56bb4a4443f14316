"""Run an experiment config: build the task and controllers, simulate, summarise, save.

The unit of work is plain data (an :class:`~bcr_torch.config.ExperimentConfig` and a seed), so
a sweep can send it to another process unchanged.
"""

from __future__ import annotations

import json
import math
import platform
import time
from pathlib import Path

import numpy as np
import torch

from bcr_torch.config import ExperimentConfig
from bcr_torch.controllers import (
    BayesianControlRule,
    CertaintyEquivalent,
    Controller,
    DirectBayesianControlRule,
    Oracle,
    PolicyIteration,
)
from bcr_torch.controllers.nonlinear import LinearizedLQR
from bcr_torch.errors import InputError
from bcr_torch.nonlinear import make_nonlinear_plant
from bcr_torch.plants import massless_particle, point_mass, random_plants
from bcr_torch.simulate import Trace, simulate
from bcr_torch.tasks import LQTask

# Plants and random costs are drawn from their own stream, shared by all controllers.
TASK_STREAM = 104729


def build_task(cfg: ExperimentConfig) -> LQTask:
    """The task of ``cfg``: identical for every controller (same seed, same plants)."""
    p, dtype = cfg.plant, torch.float64
    gen = torch.Generator().manual_seed(cfg.seed + TASK_STREAM)
    if p.type == "point_mass":
        plant = point_mass(p.dt, p.mass, p.noise_scale, p.noise_reading)
    elif p.type in ("pendulum", "cartpole"):
        plant = make_nonlinear_plant(p.type, cfg.runs, gen, p.dt, p.u_max, p.noise_std,
                                     p.prior_log_std)
    elif p.type == "random":
        noise = None
        if p.point_mass_noise and (p.state_dim, p.control_dim) == (4, 2):
            noise = point_mass(p.dt, p.mass, p.noise_scale, p.noise_reading).noise_cov
        elif p.noise_std > 0:
            noise = p.noise_std**2 * torch.eye(p.state_dim, dtype=dtype)
        plant = random_plants((cfg.runs,), p.state_dim, p.control_dim, gen, noise, p.low, p.high)
    else:
        plant = massless_particle(noise_std=p.noise_std)
    n, m = plant.state_dim, plant.control_dim
    if cfg.cost.random:
        Q = inverse_wishart((cfg.runs,), n, cfg.cost.dof, gen)
        R = inverse_wishart((cfg.runs,), m, cfg.cost.dof, gen)
    else:
        Q = _cost_matrix("cost.Q", cfg.cost.Q, n)
        R = _cost_matrix("cost.R", cfg.cost.R, m)
    t = cfg.task
    return LQTask(plant, Q, R, cfg.runs, t.trial_length, t.start, t.start_radius,
                  t.cost_noise_std, t.divergence_bound, t.reset_bound)


def _cost_matrix(name: str, value, size: int) -> torch.Tensor:
    """A config's nested list as a `(size, size)` float64 matrix, or a ConfigError naming it."""
    from bcr_torch.config import ConfigError

    try:
        matrix = torch.tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise ConfigError(f"{name} must be a {size}x{size} list of lists of numbers, "
                          f"got {value!r}") from None
    if matrix.shape != (size, size):
        raise ConfigError(f"{name} must be a {size}x{size} list of lists for this plant, "
                          f"got shape {tuple(matrix.shape)}")
    return matrix


def inverse_wishart(batch, p: int, dof: int, generator: torch.Generator) -> torch.Tensor:
    """`(*batch, p, p)` draws of an inverse Wishart with scale I and ``dof`` degrees of freedom.

    Bartlett: W = A A^T ~ Wishart(dof, I) with A lower triangular, A_ii^2 ~ chi^2(dof - i)
    (i = 0..p-1), A_ij ~ N(0, 1) below the diagonal; the draw is W^{-1}. Chi-square draws are
    sums of squared normals (integer dof), so one torch generator drives it all.
    """
    if dof < p:  # Bartlett with integer chi-square draws needs dof - i >= 1 for i < p
        raise InputError(f"dof must be >= p = {p}, got {dof}")
    A = torch.randn(*batch, p, p, generator=generator, dtype=torch.float64).tril(-1)
    for i in range(p):
        k = dof - i
        chi2 = torch.randn(*batch, k, generator=generator, dtype=torch.float64).square().sum(-1)
        A[..., i, i] = chi2.sqrt()
    W = A @ A.mT
    return torch.linalg.inv(W)


def build_controller(key: str, cfg: ExperimentConfig) -> Controller:
    if cfg.kind == "nonlinear":
        return LinearizedLQR(key, cfg.posterior)
    if key == "oracle":
        return Oracle()
    if cfg.kind == "indirect":
        if key == "ce":
            return CertaintyEquivalent(cfg.posterior, cfg.bcr.noise_floor)
        return BayesianControlRule(cfg.posterior, cfg.bcr.noise_floor, cfg.bcr.max_resamples)
    if key == "pi":
        return PolicyIteration(cfg.pi.improve_every, cfg.pi.exploration_std, cfg.pi.rls_init,
                               cfg.pi.initial_cost_ratio)
    return DirectBayesianControlRule(cfg.posterior, cfg.task.cost_noise_std)


def summarise(trace: Trace, window: int) -> dict:
    """Mean and standard error over runs of the per-run averages over the last ``window``
    steps (diverged runs excluded and counted)."""
    keep = ~trace.diverged  # a run that diverged anywhere is out, not just its late steps

    def stat(values: torch.Tensor) -> dict:
        per_run = values[-window:].nanmean(0)
        per_run = per_run[keep & torch.isfinite(per_run)]
        k = per_run.numel()
        mean = float(per_run.mean()) if k else math.nan
        sem = float(per_run.std() / math.sqrt(k)) if k > 1 else math.nan
        # The median shows when a mean is carried by a few runs gone astray.
        median = float(per_run.median()) if k else math.nan
        return {"mean": mean, "sem": sem, "median": median}

    return {"gain_error": stat(trace.gain_error), "cost": stat(trace.cost),
            "failed_solves": int(trace.failed_solves[-1]),
            "diverged_runs": int(trace.diverged.sum())}


def versions() -> dict:
    import pyro

    return {"python": platform.python_version(), "torch": torch.__version__,
            "pyro": pyro.__version__, "numpy": np.__version__}


def run_experiment(cfg: ExperimentConfig, out_dir: str | Path | None = None,
                   quiet: bool = False) -> dict:
    """Simulate every controller of ``cfg`` on the same task; return the results dict.

    With ``out_dir`` the folder gets ``config.json`` (resolved config, seed, versions),
    ``results.json``, ``trace_KEY.npz`` per controller and checkpoints while running; calling
    again with the same folder resumes (finished controllers are loaded, not rerun).
    """
    out = Path(out_dir) if out_dir else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
        _check_same_config(out, cfg)
        (out / "config.json").write_text(json.dumps(
            {"config": cfg.to_dict(), "versions": versions()}, indent=2))
    task = build_task(cfg)
    started = time.perf_counter()
    results = {"experiment": cfg.name, "config": cfg.to_dict(), "controllers": {},
               "paper": cfg.paper, "paper_table": cfg.paper_table}
    traces = {}
    for key in cfg.controllers:
        trace_file = out / f"trace_{key}.npz" if out else None
        if trace_file and trace_file.exists():
            traces[key] = load_trace(trace_file)
        else:
            ckpt = str(out / f"checkpoint_{key}.pt") if out else None
            bar = _progress(f"{cfg.name}:{key}", cfg.steps, quiet)
            try:
                traces[key] = simulate(task, build_controller(key, cfg), cfg.steps, cfg.seed,
                                       ckpt, cfg.checkpoint_every,
                                       bar.update if bar else None)
            finally:
                if bar:
                    bar.close()
            if trace_file:
                save_trace(traces[key], trace_file)
                Path(ckpt).unlink(missing_ok=True)
        results["controllers"][key] = summarise(traces[key], cfg.window)
    if "oracle" in traces:
        # Both over the runs that neither controller lost, so the ratio compares like with like.
        for key, trace in traces.items():
            keep = ~(trace.diverged | traces["oracle"].diverged)
            ratio = (trace.cost[-cfg.window:, keep].nanmean()
                     / traces["oracle"].cost[-cfg.window:, keep].nanmean())
            results["controllers"][key]["cost_over_oracle"] = float(ratio)
    results["wall_seconds"] = time.perf_counter() - started
    if out:
        (out / "results.json").write_text(json.dumps(_finite_or_none(results), indent=2,
                                                     allow_nan=False))
    return results


def _finite_or_none(value):
    """NaN and inf become null, so results.json is strict JSON every parser reads."""
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _check_same_config(out: Path, cfg: ExperimentConfig) -> None:
    from bcr_torch.config import ConfigError

    saved = out / "config.json"
    if any(out.glob("checkpoint_*.pt")) or any(out.glob("trace_*.npz")):
        try:
            same = json.loads(saved.read_text())["config"] == cfg.to_dict()
        except (OSError, ValueError, KeyError):
            same = False
        if not same:
            raise ConfigError(f"{out} holds a run of a different (or unknown) config; use "
                              "another --out or delete the folder")


def _progress(label: str, total: int, quiet: bool):
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=label, unit="step", leave=False, mininterval=0.5)


def save_trace(trace: Trace, path: Path) -> None:
    np.savez_compressed(path, **{k: v.numpy() for k, v in trace.as_dict().items()})


def load_trace(path: Path) -> Trace:
    with np.load(path) as data:
        return Trace(**{k: torch.from_numpy(data[k]) for k in data.files})
