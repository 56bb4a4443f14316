"""Run an experiment config: build the task and controllers, simulate, summarise, save.

The unit of work is plain data (an :class:`~bcr_torch.running.config.ExperimentConfig` and a
seed), so a sweep can send it to another process unchanged.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import platform
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from bcr_torch.analysis.run_table import gain_error_ratio, run_columns, runs_table
from bcr_torch.control.metrics import regret_slope
from bcr_torch.control.metrics import run_stats as _run_stats
from bcr_torch.controllers.base import Controller
from bcr_torch.controllers.registry import build_controller
from bcr_torch.errors import ConfigError, InputError, OutputError
from bcr_torch.running.config import ExperimentConfig, config_to_json, saved_config
from bcr_torch.running.kernels import compiled_kernels, kernels_in_use
from bcr_torch.running.progress import progress_bar
from bcr_torch.running.resources import check_memory
from bcr_torch.running.simulate import TASK_STREAM, simulate
from bcr_torch.storage.checkpoint import CheckpointStore
from bcr_torch.storage.manifest import (
    MANIFEST_NAME,
    forget_results,
    manifest_changed,
    write_manifest,
)
from bcr_torch.storage.output import (
    FolderLock,
    clean_temporaries,
    finite_or_none,
    make_folder,
    write_json,
    write_text,
)
from bcr_torch.storage.trace import Trace, TraceBroken, load_trace, save_trace
from bcr_torch.systems.plant_types import config_matrix, get_plant_type
from bcr_torch.systems.plants import LinearGaussianPlant
from bcr_torch.systems.tasks import LQTask

__all__ = ["BuiltExperiment", "build_controller", "build_experiment", "build_task", "load_trace",
           "run_experiment", "save_trace", "summarise"]



@dataclass
class BuiltExperiment:
    """A loaded config turned into what runs: its task and every controller, built once.

    Attributes:
        config: the validated config.
        task: the task (plants, costs, starts) every controller runs on.
        controllers: ``{key: Controller}`` in the config's order, each started once on the
            task (so every value checked only there has been checked).
    """

    config: ExperimentConfig
    task: LQTask
    controllers: dict[str, Controller]


def build_experiment(cfg: ExperimentConfig) -> BuiltExperiment:
    """The one way from a config to plants, task and controllers.

    First the memory estimate, from the config's sizes alone (a run that cannot fit is refused
    before anything is allocated); then the task; then each controller, started once on the
    task, so that a value checked only there (a prior mean of the wrong shape, a backend
    option) fails before anything is written. :func:`simulate` starts a controller afresh,
    so the run uses these same objects.
    """
    check_memory(cfg)
    if cfg.kind == "swingup":
        from bcr_torch.running.swingup import build_swingup_task

        task = build_swingup_task(cfg)
    else:
        task = build_task(cfg)
    controllers = {key: build_controller(key, cfg) for key in cfg.controllers}
    for controller in controllers.values():
        controller.start(task, torch.Generator().manual_seed(0))
    return BuiltExperiment(cfg, task, controllers)


def build_task(cfg: ExperimentConfig) -> LQTask:
    """The task of ``cfg``: identical for every controller (same seed, same plants)."""
    gen = torch.Generator().manual_seed(cfg.seed + TASK_STREAM)
    plant = get_plant_type(cfg.plant.type).build(cfg.plant, cfg.runs, gen)
    n, m = plant.state_dim, plant.control_dim
    if cfg.cost.random:
        Q = inverse_wishart((cfg.runs,), n, cfg.cost.dof, gen)
        R = inverse_wishart((cfg.runs,), m, cfg.cost.dof, gen)
    else:
        Q = _cost_matrix("cost.Q", cfg.cost.Q, n)
        R = _cost_matrix("cost.R", cfg.cost.R, m)
    t = cfg.task
    x0 = None
    if t.x0:
        x0 = _vector("task.x0", t.x0, n)
    return LQTask(plant, Q, R, cfg.runs, t.trial_length, t.start, t.start_radius,
                  t.cost_noise_std, t.divergence_bound, t.reset_bound, x0=x0,
                  prime_steps=t.prime_steps, prime_cost_scale=t.prime_cost_scale,
                  prime_excitation=t.prime_excitation, prime_reset=t.prime_reset,
                  switch_step=t.switch_step, switch_plant=_switch_plant(t, plant))


def _switch_plant(t, plant) -> LinearGaussianPlant | None:
    """The plant after ``task.switch_step``: ``task.switch_G`` as its G, or the plant's G with
    the first input's sign flipped; F and the noise stay."""
    if not t.switch_step:
        return None
    if not isinstance(plant, LinearGaussianPlant):
        raise ConfigError("task.switch_step: a plant switch needs a linear plant")
    n, m = plant.state_dim, plant.control_dim
    if t.switch_G:
        G = config_matrix("task.switch_G", t.switch_G, n, m)
    else:
        G = plant.G.clone()
        G[..., :, 0] = -G[..., :, 0]
    return LinearGaussianPlant(plant.F, G, plant.noise_cov)


def _cost_matrix(name: str, value, size: int) -> torch.Tensor:
    """A config's nested list (or a number q: q * I) as a `(size, size)` float64 matrix, or a
    ConfigError naming it."""
    if isinstance(value, float):
        if not (math.isfinite(value) and value >= 0):
            raise ConfigError(f"{name} must be a finite number >= 0 (meaning {name} * I) or a "
                              f"{size}x{size} matrix, got {value!r}")
        return value * torch.eye(size, dtype=torch.float64)
    return config_matrix(name, value, size, size)


def _vector(name: str, value, size: int) -> torch.Tensor:
    try:
        vector = torch.tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        vector = None
    if vector is None or vector.shape != (size,) or not bool(torch.isfinite(vector).all()):
        raise ConfigError(f"{name} must be a list of {size} finite numbers for this plant, "
                          f"got {value!r}")
    return vector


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


def summarise(trace: Trace, window: int, optimal_cost: torch.Tensor | None = None,
              oracle: Trace | None = None, reference_ok: torch.Tensor | None = None) -> dict:
    """Per-controller summary for ``results.json``.

    Args:
        trace: the controller's trace `(T, B)`.
        window: gain error and cost average over the last ``window`` steps per run.
        optimal_cost: J* `(B,)` of the true plants (linear plants), or `(T, B)` per step
            where the plant changes mid-run (:meth:`LQTask.optimal_cost_per_step`); without it
            there is no
            ``regret``, ``expected_regret`` or ``regret_slope``.
        oracle: the oracle's trace on the same task and seed, for ``regret_vs_oracle``.
        reference_ok: `(B,)` bool, runs whose reference gain L* was computed (the true
            plant's DARE succeeded); the others are left out of every statistic and counted
            in ``reference_failed``. None: all runs.

    Returns:
        Every metric as :func:`~bcr_torch.control.metrics.run_stats` over the runs that did not
        diverge (diverged runs are out wherever they diverged; ``median_all`` counts them as
        +inf), plus ``failed_solves``, ``failed_solve_fraction`` (per run-step),
        ``diverged_runs``, ``reference_failed``, ``unstable_steps`` and ``new_models`` (mean
        per run). ``expected_regret`` leaves unstable steps out (they are counted in
        ``unstable_steps``) and is undefined (NaN) for a run that was never stable.
        ``regret_slope`` is a :func:`~bcr_torch.control.metrics.regret_slope` summary.
    """
    keep = ~trace.diverged  # a run that diverged anywhere is out, not just its late steps
    # A run scored against a failed L* has no numbers: out of every statistic (median_all too).
    ref = torch.ones_like(keep) if reference_ok is None else reference_ok

    def run_stats(values, valid):
        return _run_stats(values, valid & ref, among=ref)

    def windowed(values):
        with warnings.catch_warnings():  # runs without data in the window are NaN: dropped
            warnings.simplefilter("ignore", RuntimeWarning)
            return values[-window:].nanmean(0)

    summary = {"gain_error": run_stats(windowed(trace.gain_error), keep),
               "cost": run_stats(windowed(trace.cost), keep)}
    if optimal_cost is not None:
        finite = torch.isfinite(optimal_cost)
        keep_j = keep & (finite if finite.dim() == 1 else finite.all(0))  # runs with a J*
        excess = trace.cost - optimal_cost
        summary["regret"] = run_stats(excess.sum(0), keep_j)
        summary["regret_slope"] = regret_slope(excess.cumsum(0).T[keep_j & ref].numpy())
        # expected_cost is NaN exactly where the closed loop was unstable (for runs kept).
        stable = torch.isfinite(trace.expected_cost)
        expected = torch.where(stable, trace.expected_cost - optimal_cost, 0.0).sum(0)
        # A run that was never stable has no expected regret to speak of (not 0).
        expected = torch.where(stable.any(0), expected, torch.nan)
        summary["expected_regret"] = run_stats(expected, keep_j)
        summary["unstable_steps"] = int((~stable)[:, keep_j & ref].sum())
    if oracle is not None:
        both = keep & ~oracle.diverged
        summary["regret_vs_oracle"] = run_stats((trace.cost - oracle.cost).sum(0), both)
    summary["max_state_norm"] = run_stats(trace.max_state_norm, keep)
    summary["failed_solves"] = int(trace.failed_solves[-1]) if len(trace.failed_solves) else 0
    summary["diverged_runs"] = int(trace.diverged.sum())
    # Share of run-steps that had no stabilizing gain (the controller kept an older one).
    run_steps = trace.cost.shape[0] * trace.cost.shape[1]
    summary["failed_solve_fraction"] = summary["failed_solves"] / run_steps if run_steps else 0.0
    summary["reference_failed"] = 0 if reference_ok is None else int((~reference_ok).sum())
    summary["new_models"] = float(trace.new_models.double().mean())
    if bool(torch.isfinite(trace.ess).any()):  # a particle-filter posterior
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            summary["ess"] = run_stats(trace.ess.nanmean(0), keep)
        summary["resamples"] = float(trace.resamples.double().mean())
    return summary


def versions() -> dict:
    # Pyro's version from its metadata: importing Pyro costs ~0.2 s, and a Kalman run needs none
    return {"python": platform.python_version(), "torch": torch.__version__,
            "pyro": importlib.metadata.version("pyro-ppl"), "numpy": np.__version__}


def run_experiment(cfg: ExperimentConfig, out_dir: str | Path | None = None,
                   quiet: bool = False, threads: int | None = 1) -> dict:
    """Simulate every controller of ``cfg`` on the same task; return the results dict.

    With ``out_dir`` the folder gets ``config.json`` (resolved config, seed, versions),
    ``results.json``, ``trace_KEY.npz`` per controller and a ``checkpoint_KEY/`` folder while
    it runs. The process holds the folder's lock (:class:`~bcr_torch.storage.output.FolderLock`) the
    whole time; every file is written atomically. Calling again with the same folder resumes:
    a controller whose trace verifies is loaded, one with a broken trace or a checkpoint is
    recomputed from its newest good checkpoint, ending with the numbers of an uninterrupted run.
    ``threads``: torch intra-op threads while simulating (see :func:`simulate`).
    """
    if out_dir is not None and not str(out_dir):
        raise OutputError("--out must name a folder, got an empty path")
    built = build_experiment(cfg)  # every bad value raises here, before anything is written
    run_all = _run_all
    if cfg.kind == "swingup":
        from bcr_torch.running.swingup import run_swingup as run_all
    if not out_dir:
        return run_all(built, None, quiet, threads)
    out = make_folder(out_dir)
    with FolderLock(out):
        _check_same_config(out, cfg)
        clean_temporaries(out)
        kernels = kernels_in_use()
        if kernels["loop"] == "cpp" and not _takes_compiled_loop(built):
            kernels["loop"] = UNUSED  # its path cannot change this experiment's numbers
        _check_same_kernels(out, kernels)
        # random_streams: how the seed seeds every stream (a record; a folder written before
        # it was recorded resumes as any other, its checkpoints hold the generators' states).
        from bcr_torch.running.streams import random_streams

        # The manifest goes first and comes back last: while it is absent the folder's
        # results are being (re)written and nobody trusts them (bcr_torch/storage/manifest.py).
        # A folder whose files changed since their run wrote them is recomputed whole: its
        # traces are not reused (a trace edited with numpy still passes its own CRCs).
        for key in cfg.controllers:  # refused before anything is removed or written
            _no_trace_impostor(out / f"trace_{key}.npz")
        changed = manifest_changed(out)
        if changed:
            warnings.warn(f"{out} {changed}; recomputing it from its config", stacklevel=2)
            forget_results(out)
        (out / MANIFEST_NAME).unlink(missing_ok=True)
        write_json(out / "config.json", {"config": config_to_json(cfg.to_dict()),
                                         "versions": versions(), "kernels": kernels,
                                         "random_streams": random_streams(cfg.seed,
                                                                          built.controllers)})
        results = run_all(built, out, quiet, threads)
        write_manifest(out)
        return results


def _run_all(built: BuiltExperiment, out: Path | None, quiet: bool, threads: int | None) -> dict:
    cfg, task = built.config, built.task
    started = time.perf_counter()
    results = {"experiment": cfg.name, "config": cfg.to_dict(), "controllers": {},
               "paper": cfg.paper, "paper_table": cfg.paper_table}
    traces, seconds = {}, {}
    for key in cfg.controllers:
        start = time.perf_counter()
        traces[key], simulated = _controller_trace(built, key, out, quiet, threads)
        seconds[key] = time.perf_counter() - start if simulated else None
    optimal_cost = None
    if task.is_linear:  # per step where the plant changes mid-run
        optimal_cost = (task.optimal_cost_per_step(cfg.steps) if task.switch_plant is not None
                        else task.optimal_cost)
    reference_ok = task.optimal.ok
    if not bool(reference_ok.all()):
        warnings.warn(f"{cfg.name}: the reference gain L* (the true plant's DARE) failed in "
                      f"{int((~reference_ok).sum())} of {cfg.runs} run(s); they are left out "
                      "of every statistic (reference_failed in results.json)", stacklevel=2)
    for key in cfg.controllers:
        results["controllers"][key] = summarise(traces[key], cfg.window, optimal_cost,
                                                traces.get("oracle"), reference_ok)
    if task.is_linear:
        results["reference"] = reference(task)
    if "oracle" in traces:
        # Both over the runs that neither controller lost, so the ratio compares like with like.
        for key, trace in traces.items():
            keep = ~(trace.diverged | traces["oracle"].diverged) & reference_ok
            ratio = (trace.cost[-cfg.window:, keep].nanmean()
                     / traces["oracle"].cost[-cfg.window:, keep].nanmean())
            results["controllers"][key]["cost_over_oracle"] = float(ratio)
    columns = run_columns(traces, cfg.window, optimal_cost, reference_ok)
    # The paired bootstrap over the runs (scoring.paired_ratio), the one statistic of every
    # ratio the library prints.
    results["comparisons"] = {"gain_error_ratio": gain_error_ratio(columns)}
    results["wall_seconds"] = time.perf_counter() - started
    # Each controller's simulation time in this call; None where its trace was loaded.
    results["wall_seconds_by_controller"] = seconds
    if out:
        write_text(out / "runs.csv", runs_table(columns))
        write_json(out / "results.json", finite_or_none(results))
    return results


def reference(task: LQTask) -> dict:
    """The scale of the regret: J*, K* and the spectral radius of the optimal closed loop
    ``F - G K*``; one value where every run has the same plant, else one per run."""
    opt = task.optimal
    F, G = task.plant.F, task.plant.G
    radius = torch.linalg.eigvals(F - G @ opt.K).abs().amax(-1)
    J = task.optimal_cost
    shared = F.dim() == 2 and G.dim() == 2 and bool((J == J[0]).all())
    if shared:
        K = opt.K if opt.K.dim() == 2 else opt.K[0]
        out = {"J_star": float(J[0]), "K_star": K.tolist(),
               "spectral_radius": float(radius if radius.dim() == 0 else radius[0]),
               "ok": bool(opt.ok.all())}
    else:
        out = {"J_star": J.tolist(), "K_star": opt.K.tolist(),
               "spectral_radius": radius.expand(J.shape).tolist(), "ok": opt.ok.tolist()}
    if task.switch_plant is not None:  # the same for the plant after the switch
        out["after_switch"] = {"step": task.switch_step, **reference(task.after_switch())}
    return out


def _controller_trace(built: BuiltExperiment, key: str, out: Path | None, quiet: bool,
                      threads: int | None) -> Trace:
    """``(trace, simulated)`` of controller ``key``: loaded if its file verifies (False), else
    simulated, resuming from its checkpoint folder where one is good (True)."""
    cfg, task = built.config, built.task
    trace_file = out / f"trace_{key}.npz" if out else None
    if trace_file:
        _no_trace_impostor(trace_file)
    if trace_file and trace_file.exists():
        try:
            return load_trace(trace_file, cfg.steps, cfg.runs), False
        except TraceBroken as error:
            warnings.warn(f"{trace_file} is broken ({error}); recomputing {key}", stacklevel=2)
            trace_file.unlink(missing_ok=True)
    checkpoint = out / f"checkpoint_{key}" if out else None
    bar = _progress(f"{cfg.name}:{key}", cfg.steps, quiet)
    try:
        trace = simulate(task, built.controllers[key], cfg.steps, cfg.seed,
                         checkpoint and str(checkpoint), cfg.checkpoint_every,
                         bar.update if bar else False, threads=threads, stream=key)
    finally:
        if bar:
            bar.close()
    if trace_file:
        save_trace(trace, trace_file)  # atomic: the trace is whole before the checkpoint goes
        CheckpointStore(checkpoint, Trace.STEP_FIELDS).clear()
    return trace, True


def _no_trace_impostor(trace_file: Path) -> None:
    """Refuse a trace name that is a folder or a link (a run must neither write through it nor
    remove it)."""
    if trace_file.is_dir() or trace_file.is_symlink():
        raise OutputError(f"{trace_file} is a folder or a link, not a trace file; remove it and "
                          "run the same command again")


def _check_same_config(out: Path, cfg: ExperimentConfig) -> None:
    """Refuse a folder that holds another config's files (before anything is written)."""
    saved = out / "config.json"
    ours = ("results.json", "trace_*.npz", "checkpoint_*")
    if not saved.exists() and not any(any(out.glob(pattern)) for pattern in ours):
        return  # a new folder (or one without bcr files)
    try:
        same = saved_config(json.loads(saved.read_text())["config"]) == cfg.to_dict()
    except (OSError, ValueError, KeyError, TypeError):  # ConfigError is a ValueError
        same = False
    if not same:
        raise ConfigError(f"{out} holds a run of a different (or unknown) config; use "
                          "another --out or delete the folder")


UNUSED = "unused"  # config.json's kernel path where no controller of the run can take it


def _takes_compiled_loop(built: BuiltExperiment) -> bool:
    """Whether some controller of the experiment takes the compiled closed-loop step: the
    simulator's own test (:meth:`CompiledStep.build`) on the started controllers."""
    if built.config.kind == "swingup":
        return False
    from bcr_torch.running.compiled_step import CompiledStep
    from bcr_torch.running.simulate import _reference_gain

    optimal = _reference_gain(built.task)
    return any(CompiledStep.build(built.task, controller, optimal) is not None
               for controller in built.controllers.values())


def _check_same_kernels(out: Path, kernels: dict[str, str]) -> None:
    """Refuse to resume under other kernels than the folder's run started with (a folder
    written before kernels were recorded is taken as it is; a kernel no controller of the
    run can take, recorded ``"unused"`` on either side, is not compared)."""
    saved = out / "config.json"
    if not saved.exists():
        return
    try:
        before = json.loads(saved.read_text()).get("kernels") or {}
    except (OSError, ValueError, AttributeError):
        return  # _check_same_config has already refused a config.json it cannot read
    variables = {name: kernel.env_var for name, kernel in compiled_kernels().items()}
    for name, now in kernels.items():
        # A kernel the record does not name did not exist when the folder was written: the
        # numbers there came from the torch path.
        then = before.get(name, "torch") if before else now
        if then != now and UNUSED not in (then, now):
            raise ConfigError(f"{out} was run with the {then} {name} kernel and this "
                              f"process uses the {now} one (the two agree only to round-off); "
                              f"resume with {variables[name]}={then} or use another --out")


def _progress(label: str, total: int, quiet: bool):
    return progress_bar(total, desc=label, quiet=quiet)
