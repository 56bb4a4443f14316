"""The closed loop of an output-feedback plant: the controller sees ``y = C x + v``, never x.

:func:`simulate_output_feedback` steps an :class:`~bcr_torch.systems.tasks.LQTask` whose
plant has ``C`` and ``obs_noise_cov`` (one episode per run, no trials or resets: the LQG
setting of Lale et al. 2020), on common random numbers: the plant's stream
``seed + PLANT_STREAM`` draws the start, then per step the process noise and the next
output's noise, the same for every controller; the controller's own stream is
``stream_generator(seed, stream, "controller")`` as in :func:`~bcr_torch.running.simulate.
simulate`.

An output-feedback controller has ``start(task, generator)``, ``act(y) -> u`` `(B, m)` and
``observe(y, u, y_next)``; :class:`OracleLQG` is the reference (the true matrices' steady
Kalman filter and LQR gain: its average cost is J*).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bcr_torch.control.lqg import solve_lqg
from bcr_torch.errors import InputError
from bcr_torch.running.streams import LARGEST_SEED, PLANT_STREAM, stream_generator
from bcr_torch.systems.tasks import LQTask

__all__ = ["OracleLQG", "OutputTrace", "lqg_reference", "simulate_output_feedback",
           "system_task"]


def system_task(name: str, runs: int) -> LQTask:
    """The output-feedback named system ``name`` (``laplacian-partial``, ``uav-positions``)
    as a task of ``runs`` runs: its plant, its cost, one episode per run from x = 0."""
    from bcr_torch.running.config import PlantConfig
    from bcr_torch.systems.catalogue import get_system, output_feedback_systems
    from bcr_torch.systems.plant_types import get_plant_type

    if name not in output_feedback_systems():
        raise InputError(f"name: expected one of {', '.join(output_feedback_systems())}, got "
                         f"{name!r}")
    system = get_system(name)
    plant = get_plant_type(name).build(PlantConfig(type=name), runs, torch.Generator())
    n, m = plant.state_dim, plant.control_dim

    def cost(value, size):
        if isinstance(value, (int, float)):
            return float(value) * torch.eye(size, dtype=torch.float64)
        return torch.tensor(value, dtype=torch.float64)

    return LQTask(plant, cost(system.cost["Q"], n), cost(system.cost["R"], m), num_runs=runs)


def lqg_reference(task: LQTask):
    """:func:`~bcr_torch.control.lqg.solve_lqg` of the task's true plant, per run."""
    plant, B = task.plant, task.num_runs
    n, m, p = plant.state_dim, plant.control_dim, plant.output_dim
    F, G = plant.F.expand(B, n, n), plant.G.expand(B, n, m)
    C = plant.C.expand(B, p, n)
    W = plant.noise_cov.expand(B, n, n)
    V = plant.obs_noise_cov.expand(B, p, p)
    return solve_lqg(F, G, C, W, V, task.Q.expand(B, n, n), task.R.expand(B, m, m))


class OracleLQG:
    """Knows the plant: the steady-state Kalman filter of the true matrices (``xhat`` `(B,
    n)`, started at the start's mean, 0) and the LQR gain, ``u = -K xhat_{t|t}``."""

    key = "oracle"

    def start(self, task: LQTask, generator: torch.Generator) -> None:
        solution = lqg_reference(task)
        self.K, self.L = solution.control.K, solution.kalman_gain
        self.F, self.G, self.C = task.plant.F, task.plant.G, task.plant.C
        self.estimate = torch.zeros(task.num_runs, task.state_dim, dtype=task.dtype)
        self.started = False

    def _correct(self, y: torch.Tensor) -> None:
        """``xhat_{t|t} = xhat_{t|t-1} + L (y_t - C xhat_{t|t-1})``."""
        innovation = y - self.estimate @ self.C.mT
        self.estimate = self.estimate + (self.L @ innovation[..., None])[..., 0]

    def act(self, y: torch.Tensor) -> torch.Tensor:
        if not self.started:  # the first output corrects the prior estimate
            self._correct(y)
            self.started = True
        return -(self.K @ self.estimate[..., None])[..., 0]

    def observe(self, y: torch.Tensor, u: torch.Tensor, y_next: torch.Tensor) -> None:
        self.estimate = self.estimate @ self.F.mT + u @ self.G.mT  # predicted
        self._correct(y_next)


@dataclass
class OutputTrace:
    """Per step `(T, B)`: ``cost`` (``x'Qx + u'Ru`` of the true state), ``outputs`` `(T, B,
    p)`, ``inputs`` `(T, B, m)` and ``states`` `(T, B, n)` (for the analysis only: the
    controller never saw them)."""

    cost: torch.Tensor
    outputs: torch.Tensor
    inputs: torch.Tensor
    states: torch.Tensor


def simulate_output_feedback(task: LQTask, controller, steps: int, seed: int,
                             stream: str | None = None) -> OutputTrace:
    """Run ``controller`` on the output-feedback ``task`` for ``steps`` steps (see the
    module docstring for the streams); returns the :class:`OutputTrace`."""
    if not isinstance(task, LQTask) or getattr(task.plant, "C", None) is None:
        raise InputError("task: expected an LQTask whose plant has C and obs_noise_cov (an "
                         "output-feedback plant)")
    from bcr_torch.controllers.base import Controller

    if isinstance(controller, type):
        raise InputError(f"controller: expected an instance, got the class "
                         f"{controller.__name__} (call it: {controller.__name__}(...))")
    if isinstance(controller, Controller) or not all(
            callable(getattr(controller, name, None)) for name in ("start", "act", "observe")):
        raise InputError(f"controller: expected an output-feedback controller (start, act(y), "
                         f"observe(y, u, y_next): OracleLQG or bcr_torch.controllers."
                         f"output_feedback), got {type(controller).__name__}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise InputError(f"steps: expected an integer >= 1, got {steps!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= LARGEST_SEED:
        raise InputError(f"seed: expected an int in [0, {LARGEST_SEED}], got {seed!r}")
    if task.prime_steps or task.switch_step:
        raise InputError("task: output feedback runs without priming and plant switches "
                         "(prime_steps = switch_step = 0)")
    plant = task.plant
    plant_gen = torch.Generator().manual_seed(seed + PLANT_STREAM)
    controller.start(task, stream_generator(seed, stream or controller.key, "controller"))
    x = task.initial_states(plant_gen)
    y = plant.observe(x, plant_gen)
    records = {name: [] for name in ("cost", "outputs", "inputs", "states")}
    for _ in range(steps):
        u = controller.act(y)
        cost = task.stage_cost(x, u)
        x_next = plant.step(x, u, plant.sample_noise((task.num_runs,), plant_gen))
        y_next = plant.observe(x_next, plant_gen)
        controller.observe(y, u, y_next)
        for name, value in (("cost", cost), ("outputs", y), ("inputs", u), ("states", x)):
            records[name].append(value)
        x, y = x_next, y_next
    return OutputTrace(**{name: torch.stack(values) for name, values in records.items()})
