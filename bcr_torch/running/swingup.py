"""Swing-up episodes: one controller on a :class:`~bcr_torch.systems.swingup.SwingUpTask`, and
the comparison of several on the same task and noise.

An episode is its own loop (not :func:`~bcr_torch.running.simulate.simulate`, whose trials,
quadratic costs and J(L) records belong to the LQ tasks): every run starts hanging, the plant
noise comes from one generator seeded by the experiment seed and is drawn in the same order
whatever the controller does (common random numbers), and the controller's own sampling has
its own stream, one per controller (:mod:`bcr_torch.running.streams`), as there.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from bcr_torch.controllers.base import Controller
from bcr_torch.running.simulate import PLANT_STREAM, TASK_STREAM, controller_generator
from bcr_torch.systems.swingup import SwingUpTask, success_steps

__all__ = ["REFERENCES", "SwingUpResult", "simulate_swingup", "strongest_reference",
           "summarise_swingup"]


@dataclass
class SwingUpResult:
    """One controller's episodes.

    Attributes:
        states: `(T, B, n)` the state after each step.
        inputs: `(T, B, m)` the inputs applied (clipped).
        cost: `(T, B)` stage cost of each step's state and input.
        success_step: `(B,)` the step from which the run was upright for the hold time (-1:
            it never was within the time limit; see :func:`success_steps`).
        diverged: `(B,)` a run whose state stopped being finite (held where it was since).
        off_track: `(B,)` a run whose cart left its track (held where it left; failed).
        seconds_per_step: wall time of one closed-loop step for all B runs.
        diagnostics: the controller's filter diagnostics at the end (a particle filter's
            ``ess`` and ``resamples``, `(B,)` each), or None.
    """

    states: torch.Tensor
    inputs: torch.Tensor
    cost: torch.Tensor
    success_step: torch.Tensor
    diverged: torch.Tensor
    off_track: torch.Tensor
    seconds_per_step: float
    diagnostics: dict | None = None

    @property
    def success(self) -> torch.Tensor:
        return self.success_step >= 0


def simulate_swingup(task: SwingUpTask, controller: Controller, seed: int,
                     stop: list | None = None, *, stream: str | None = None
                     ) -> SwingUpResult | None:
    """Run ``controller`` for one episode of every run of ``task``; streams as
    :func:`~bcr_torch.running.simulate.simulate` takes them from ``seed``: the plant noise
    from ``seed + PLANT_STREAM`` (the same for every controller), the controller's own from
    ``stream_generator(seed, stream, "controller")``, ``stream`` (default ``controller.key``)
    the name that tells this controller's stream apart (the comparison passes the config's
    name of the controller). ``stop``: a one-element list checked between steps (a deferred
    Ctrl-C): once true, None is returned."""
    plant = task.plant
    plant_gen = torch.Generator().manual_seed(seed + PLANT_STREAM)
    controller.start(task, controller_generator(seed, controller, stream))
    B, n, m, T = task.num_runs, task.state_dim, task.control_dim, task.steps
    x = task.start.expand(B, n).clone()
    states = torch.empty(T, B, n, dtype=task.dtype)
    inputs = torch.empty(T, B, m, dtype=task.dtype)
    cost = torch.empty(T, B, dtype=task.dtype)
    diverged = torch.zeros(B, dtype=torch.bool)
    off_track = torch.zeros(B, dtype=torch.bool)
    started = time.perf_counter()
    for t in range(T):
        if stop is not None and stop[0]:
            return None
        stopped = diverged | off_track
        u, _ = controller.act(x)
        u = plant.clip(torch.where(stopped[:, None], torch.zeros_like(u), u))
        noise = plant.sample_noise((B,), plant_gen)  # drawn whatever happens: the same noise
        x_next = plant.step(x, u, noise)
        cost[t] = task.cost(x, u)
        finite = torch.isfinite(x_next).all(-1)
        alive = finite & ~stopped
        controller.observe(x, u, torch.where(alive[:, None], x_next, x), cost[t], alive)
        diverged |= ~finite & ~stopped
        x = torch.where((finite & ~stopped)[:, None], x_next, x)  # a stopped run stays put
        off_track |= task.off_track(x)
        states[t], inputs[t] = x, u
    seconds = (time.perf_counter() - started) / T
    upright = task.upright(states) & ~diverged
    return SwingUpResult(states, inputs, cost, success_steps(upright, task.time_limit,
                                                             task.hold), diverged, off_track,
                         seconds, controller.filter_diagnostics())


def wilson_interval(successes: int, trials: int, level: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (scipy's ``binomtest``); ``(nan,
    nan)`` for no trials."""
    from scipy.stats import binomtest

    if trials == 0:
        return math.nan, math.nan
    interval = binomtest(successes, trials).proportion_ci(level, method="wilson")
    return float(interval.low), float(interval.high)


# The true-parameter references a swing-up comparison can hold, strongest first where they tie:
# the energy-pumping swing-up with its LQR catch, then MPPI on the true parameters.
REFERENCES = ("energy-oracle", "oracle")


def strongest_reference(results: dict[str, SwingUpResult]) -> str | None:
    """The key of the true-parameter reference (:data:`REFERENCES`) among ``results`` that
    succeeds on the most runs (ties: the earlier in :data:`REFERENCES`); None if none ran."""
    present = [key for key in REFERENCES if key in results]
    if not present:
        return None
    return max(present, key=lambda key: (int(results[key].success.sum()),
                                         -REFERENCES.index(key)))


def summarise_swingup(results: dict[str, SwingUpResult], dt: float) -> dict[str, dict]:
    """Per controller:

    - ``success_rate`` with its Wilson 95% interval ``success_ci``, over all runs;
    - ``success_on_solved`` with ``success_on_solved_ci`` (Wilson), over the ``solved_runs``
      runs that the strongest true-parameter reference (``solved_by``, see
      :func:`strongest_reference`) solves, where one ran: the runs a controller could be
      asked to solve, so that a failure the task's limits force on every controller does not
      count against a learner;
    - ``cost_over_oracle`` with its paired bootstrap 95% interval ``cost_over_oracle_ci``
      (:func:`~bcr_torch.analysis.scoring.paired_ratio`, the mean statistic): the mean total
      cost over ``cost_reference``'s (the MPPI ``oracle`` where it ran, else the
      strongest reference) on the ``cost_compared_runs`` runs that both solve (a failed run's
      cost says how it failed, not how well it controls); where the strongest reference is
      not the cost reference, ``cost_over_reference`` with ``cost_over_reference_ci``, the
      same over the strongest reference's, on the ``cost_reference_runs`` runs both solve;
    - median time to success (over the runs that succeeded), mean and median total cost, the
      runs that diverged or left the track, the indices of the runs that did not succeed.
    """
    solved_by = strongest_reference(results)
    solved = results[solved_by].success if solved_by is not None else None
    cost_reference = "oracle" if "oracle" in results else solved_by
    summary = {}
    for key, result in results.items():
        total = result.cost.sum(0).numpy()
        wins = int(result.success.sum())
        runs = result.success.numel()
        times = ((result.success_step[result.success].double() + 1) * dt).numpy()
        entry = {"success_rate": wins / runs, "success_ci": wilson_interval(wins, runs),
                 "time_to_success_median": float(np.median(times)) if wins else math.nan,
                 "cost_mean": float(np.mean(total)), "cost_median": float(np.median(total)),
                 "ms_per_step": 1000 * result.seconds_per_step,
                 "diverged_runs": int(result.diverged.sum()),
                 "off_track_runs": int(result.off_track.sum()),
                 "failed_runs": torch.nonzero(~result.success).flatten().tolist()}
        if solved is not None:
            count, hits = int(solved.sum()), int((result.success & solved).sum())
            entry.update(solved_by=solved_by, solved_runs=count,
                         success_on_solved=hits / count if count else math.nan,
                         success_on_solved_ci=wilson_interval(hits, count))
        if cost_reference is not None:
            count, ratio = _cost_ratio(result, results[cost_reference])
            entry.update(cost_reference=cost_reference, cost_compared_runs=count,
                         cost_over_oracle=ratio.ratio,
                         cost_over_oracle_ci=(ratio.low, ratio.high))
        if solved_by is not None and solved_by != cost_reference:
            count, ratio = _cost_ratio(result, results[solved_by])
            entry.update(cost_over_reference=ratio.ratio,
                         cost_over_reference_ci=(ratio.low, ratio.high),
                         cost_reference_runs=count)
        if result.diagnostics is not None:  # a particle filter: its health at the end
            entry["ess_final_mean"] = float(result.diagnostics["ess"].double().mean())
            entry["resamples_mean"] = float(result.diagnostics["resamples"].double().mean())
        summary[key] = entry
    return summary


def _cost_ratio(result: SwingUpResult, reference: SwingUpResult):
    """(the runs both solve, the paired bootstrap ratio of the mean total cost over
    ``reference``'s on them)."""
    from bcr_torch.analysis.scoring import paired_ratio

    both = (result.success & reference.success).numpy()
    ratio = paired_ratio(np.where(both, result.cost.sum(0).numpy(), np.nan),
                         np.where(both, reference.cost.sum(0).numpy(), np.nan))
    return int(both.sum()), ratio


# ------------------------------------------------------------------ experiments (kind "swingup")
EPISODE_FIELDS = ("states", "inputs", "cost", "success_step", "diverged", "off_track")


def build_swingup_task(cfg) -> SwingUpTask:
    """The swing-up task of a validated ``kind = "swingup"`` config (same for every
    controller: same seed, same plants)."""
    from bcr_torch.systems.plant_types import get_plant_type
    from bcr_torch.systems.swingup import swingup_task

    gen = torch.Generator().manual_seed(cfg.seed + TASK_STREAM)
    plant = get_plant_type(cfg.plant.type).build(cfg.plant, cfg.runs, gen)
    s = cfg.swingup
    return swingup_task(plant, cfg.plant.type, cfg.plant.dt, cfg.steps, s.hold_s, s.angle_tol,
                        s.rate_tol, tuple(s.state_weights) or None, s.input_weight,
                        s.track_limit)


def run_swingup(built, out, quiet: bool, threads: int | None) -> dict:
    """Every controller of ``built`` (a :class:`~bcr_torch.running.experiment.BuiltExperiment`
    of kind ``swingup``) for one episode per run; with ``out`` each controller's episodes go
    to ``episodes_KEY.npz`` (a rerun loads those that read back whole and runs the rest) and
    the summary to ``results.json``. Ctrl-C stops between controllers' steps; the finished
    controllers are kept."""
    import warnings

    from bcr_torch.errors import Interrupted
    from bcr_torch.running.runtime import intra_op_threads
    from bcr_torch.running.simulate import _deferred_interrupt
    from bcr_torch.storage.output import finite_or_none, write_json

    cfg, task = built.config, built.task
    started = time.perf_counter()
    results, seconds = {}, {}
    for key in cfg.controllers:
        path = out / f"episodes_{key}.npz" if out else None
        loaded = _load_episodes(path, task) if path is not None and path.exists() else None
        if path is not None and path.exists() and loaded is None:
            warnings.warn(f"{path.name} did not read back whole; running {key} again",
                          stacklevel=2)
        if loaded is not None:  # its simulation time as recorded when it ran, in the file
            results[key] = loaded
            seconds[key] = loaded.seconds_per_step * loaded.cost.shape[0]
            continue
        with intra_op_threads(threads), _deferred_interrupt() as stop:
            results[key] = simulate_swingup(task, built.controllers[key], cfg.seed,
                                            stop=stop, stream=key)
        if results[key] is not None:  # the episodes' own loop time, the number a rerun reads
            seconds[key] = results[key].seconds_per_step * results[key].cost.shape[0]
        if results[key] is None:
            raise Interrupted(f"{cfg.name}: stopped during {key}; the finished controllers' "
                              f"episodes are kept" + (f" in {out}" if out else ""), stop[0])
        if path is not None:
            _save_episodes(path, results[key])
        if not quiet:
            print(f"{cfg.name}: {key} done in {seconds[key]:.1f} s")
    summary = {"experiment": cfg.name, "kind": "swingup", "config": cfg.to_dict(),
               "controllers": summarise_swingup(results, task.dt), "paper": {},
               "paper_table": "", "wall_seconds": time.perf_counter() - started,
               "wall_seconds_by_controller": seconds}
    if out:
        from bcr_torch.analysis.run_table import swingup_runs_table
        from bcr_torch.storage.output import write_text

        write_text(out / "runs.csv", swingup_runs_table(results, task.dt))
        write_json(out / "results.json", finite_or_none(summary))
    return summary


def _save_episodes(path, result: SwingUpResult) -> None:
    from bcr_torch.storage.output import atomic_path

    arrays = {name: getattr(result, name).numpy() for name in EPISODE_FIELDS}
    arrays["seconds_per_step"] = np.array(result.seconds_per_step)
    for name, value in (result.diagnostics or {}).items():
        arrays[f"diagnostics_{name}"] = value.numpy()
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        np.savez(handle, **arrays)


def _load_episodes(path, task: SwingUpTask) -> SwingUpResult | None:
    """The saved episodes, or None where the file does not read back whole (zip CRCs are
    checked as each member is read) or does not fit ``task``."""
    import zipfile

    shapes = {"states": (task.steps, task.num_runs, task.state_dim),
              "inputs": (task.steps, task.num_runs, task.control_dim),
              "cost": (task.steps, task.num_runs)}
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: torch.from_numpy(data[name].copy()) for name in EPISODE_FIELDS}
            seconds = float(data["seconds_per_step"])
            diagnostics = {name.removeprefix("diagnostics_"): torch.from_numpy(data[name].copy())
                           for name in data.files if name.startswith("diagnostics_")} or None
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
        return None
    if any(tuple(arrays[name].shape) != shape for name, shape in shapes.items()):
        return None
    return SwingUpResult(**arrays, seconds_per_step=seconds, diagnostics=diagnostics)


def format_summary(summary: dict[str, dict]) -> str:
    """The table of :func:`summarise_swingup`'s summary, one line per controller, and a line
    saying which runs ``on solved`` and ``/oracle`` are taken over."""
    width = max([10, *map(len, summary)])
    lines = [f"{'controller':<{width}} {'success':>7} {'95% CI':>14} {'on solved':>9} "
             f"{'95% CI':>14} {'t_up med':>8} {'cost mean':>9} {'cost med':>8} "
             f"{'/oracle':>7} {'ms/step':>7}"]

    def interval(pair) -> str:
        low, high = (math.nan, math.nan) if pair is None else \
            (math.nan if v is None else v for v in pair)
        return "-" if low != low else f"[{low:.2f}, {high:.2f}]"

    def number(value, spec: str) -> str:
        return "-" if value is None or value != value else format(value, spec)

    for key, s in summary.items():
        t_up = number(s["time_to_success_median"], ".2f")
        t_up = t_up if t_up == "-" else t_up + "s"
        lines.append(f"{key:<{width}} {s['success_rate']:>7.2f} "
                     f"{interval(s['success_ci']):>14} "
                     f"{number(s.get('success_on_solved'), '.2f'):>9} "
                     f"{interval(s.get('success_on_solved_ci')):>14} "
                     f"{t_up:>8} "
                     f"{s['cost_mean']:>9.1f} {s['cost_median']:>8.1f} "
                     f"{number(s.get('cost_over_oracle'), '.3f'):>7} {s['ms_per_step']:>7.1f}")
    first = next(iter(summary.values()), {})
    notes = []
    if first.get("solved_by") is not None:
        notes.append(f"on solved: over the {first['solved_runs']} runs {first['solved_by']} "
                     "solves")
    if first.get("cost_reference") is not None:
        notes.append(f"/oracle: mean cost over {first['cost_reference']}'s on the runs both "
                     "solve (paired)")
    if notes:
        lines.append("(" + "; ".join(notes) + ")")
    return "\n".join(lines)
