"""Swing-up episodes: one controller on a :class:`~bcr_torch.systems.swingup.SwingUpTask`, and
the comparison of several on the same task and noise.

An episode is its own loop (not :func:`~bcr_torch.running.simulate.simulate`, whose trials,
quadratic costs and J(L) records belong to the LQ tasks): every run starts hanging, the plant
noise comes from one generator seeded by the experiment seed and is drawn in the same order
whatever the controller does (common random numbers), and the controller's own sampling has
its own stream, as there.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from bcr_torch.controllers.base import Controller
from bcr_torch.running.simulate import CONTROLLER_STREAM, PLANT_STREAM
from bcr_torch.systems.swingup import SwingUpTask, success_steps

__all__ = ["SwingUpResult", "simulate_swingup", "summarise_swingup"]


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
        seconds_per_step: wall time of one closed-loop step for all B runs.
    """

    states: torch.Tensor
    inputs: torch.Tensor
    cost: torch.Tensor
    success_step: torch.Tensor
    diverged: torch.Tensor
    seconds_per_step: float

    @property
    def success(self) -> torch.Tensor:
        return self.success_step >= 0


def simulate_swingup(task: SwingUpTask, controller: Controller, seed: int) -> SwingUpResult:
    """Run ``controller`` for one episode of every run of ``task``; streams as
    :func:`~bcr_torch.running.simulate.simulate` takes them from ``seed``."""
    plant = task.plant
    plant_gen = torch.Generator().manual_seed(seed + PLANT_STREAM)
    controller.start(task, torch.Generator().manual_seed(seed + CONTROLLER_STREAM))
    B, n, m, T = task.num_runs, task.state_dim, task.control_dim, task.steps
    x = task.start.expand(B, n).clone()
    states = torch.empty(T, B, n, dtype=task.dtype)
    inputs = torch.empty(T, B, m, dtype=task.dtype)
    cost = torch.empty(T, B, dtype=task.dtype)
    diverged = torch.zeros(B, dtype=torch.bool)
    started = time.perf_counter()
    for t in range(T):
        u, _ = controller.act(x)
        u = plant.clip(torch.where(diverged[:, None], torch.zeros_like(u), u))
        noise = plant.sample_noise((B,), plant_gen)  # drawn whatever happens: the same noise
        x_next = plant.step(x, u, noise)
        cost[t] = task.cost(x, u)
        alive = torch.isfinite(x_next).all(-1) & ~diverged
        controller.observe(x, u, torch.where(alive[:, None], x_next, x), cost[t], alive)
        diverged |= ~alive
        x = torch.where(alive[:, None], x_next, x)
        states[t], inputs[t] = x, u
    seconds = (time.perf_counter() - started) / T
    upright = task.upright(states) & ~diverged
    return SwingUpResult(states, inputs, cost, success_steps(upright, task.time_limit,
                                                             task.hold), diverged, seconds)


def wilson_interval(successes: int, trials: int, level: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (scipy's ``binomtest``)."""
    from scipy.stats import binomtest

    interval = binomtest(successes, trials).proportion_ci(level, method="wilson")
    return float(interval.low), float(interval.high)


def summarise_swingup(results: dict[str, SwingUpResult], dt: float) -> dict[str, dict]:
    """Per controller: success rate with its Wilson 95% interval, median time to success
    (over the runs that succeeded), mean and median total cost, and the mean total cost over
    the oracle's on the same runs (where an ``oracle`` is among the results)."""
    oracle = results.get("oracle")
    summary = {}
    for key, result in results.items():
        total = result.cost.sum(0).numpy()
        wins = int(result.success.sum())
        runs = result.success.numel()
        times = (result.success_step[result.success].double() + 1) * dt
        entry = {"success_rate": wins / runs, "success_ci": wilson_interval(wins, runs),
                 "time_to_success_median": float(times.median()) if wins else math.nan,
                 "cost_mean": float(np.mean(total)), "cost_median": float(np.median(total)),
                 "ms_per_step": 1000 * result.seconds_per_step}
        if oracle is not None:
            entry["cost_over_oracle"] = float(np.mean(total) / oracle.cost.sum(0).mean())
        summary[key] = entry
    return summary
