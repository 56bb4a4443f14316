"""One compiled call per closed-loop step, for the simulator's common case.

:class:`CompiledStep` runs a step of ``bcr`` (a fixed temperature) or ``ce`` (not lazy) with
an exact Kalman posterior on a linear plant through the operator ``bcr_loop::step``
(:mod:`bcr_torch.running.loop_kernel`): the draw, the Riccati solves, the gain, the input,
the plant step, the stage cost, the Kalman update with its drift, and the step's records,
written into the trace's buffers. The
controller's Python path (:meth:`Controller.act`, :meth:`Controller.observe`) stays the
reference: the kernel's arithmetic is the compiled Kalman and Riccati kernels' own, and a
step the kernel does not finish (a covariance it cannot factor, a drawn model without a
stabilising solution, a run leaving the divergence bound) is handed back untouched and run
on that path, which redraws, masks and flags as always.

Random numbers: the step draws the controller's normals and the plant's noise, cost noise and
fresh starts from the simulation's own generators, in the reference path's order, and
restores both generators before handing a step back; so common random numbers, checkpoints
and resume are those of the reference path, and the two paths differ only by the round-off
of the input, plant step, cost and records (sums taken in another order).
"""

from __future__ import annotations

import enum

import torch

from bcr_torch.control import riccati_kernel
from bcr_torch.controllers.indirect import GAIN_MAX_ITER
from bcr_torch.running import loop_kernel
from bcr_torch.storage.trace import Trace
from bcr_torch.systems.plants import LinearGaussianPlant
from bcr_torch.systems.tasks import LQTask


class StepStatus(enum.IntEnum):
    """What ``bcr_loop::step`` reports (csrc/closed_loop.cpp)."""

    DONE = 0
    DRAW_FAILED = 1  # a covariance could not be factored (the reference path adds jitter)
    SOLVE_FAILED = 2  # a drawn model had no stabilising solution (the reference redraws)
    DIVERGED = 3  # a run left the divergence bound (the reference flags and masks it)


class CompiledStep:
    """The compiled step of one simulation, or None from :meth:`build` where it does not apply.

    Counts the steps it ran (``done``) and handed back (``handed_back``, by
    :class:`StepStatus`).
    """

    def __init__(self, task: LQTask, controller, optimal: torch.Tensor, temperature: float,
                 draws: bool):
        self.task, self.controller, self.temperature, self.draws = (task, controller,
                                                                    temperature, draws)
        # A controller that does not draw (ce) keeps its gain where its model has no
        # stabilising solution, in the kernel; one that draws redraws on the reference path.
        self.keeps_gain = not draws
        plant = task.plant
        self.F, self.G = plant.F.contiguous(), plant.G.contiguous()
        self.noise_factor = plant.noise_factor.contiguous()
        self.Q, self.R = task.Q.contiguous(), task.R.contiguous()
        self.optimal = optimal.contiguous()
        self.bound = float(task.divergence_bound)
        self.done = 0
        self.handed_back = {status: 0 for status in StepStatus if status != StepStatus.DONE}

    @classmethod
    def build(cls, task: LQTask, controller, optimal: torch.Tensor,
              kernel: str | None = None) -> CompiledStep | None:
        """The compiled step for ``controller`` on ``task``, or None where the reference path
        must run every step: the kernel is not chosen (``kernel``, see
        :class:`~bcr_torch.support.cpp_build.CompiledKernel`) or not built; the plant is not
        one :class:`LinearGaussianPlant` throughout (a switch) or the task's class changes
        its stage cost; the controller is not ``bcr`` at a fixed temperature or ``ce``
        (:meth:`IndirectController.compiled_draw`: exactly those classes); a method of the
        controller or of its filter is replaced on the instance (a recorder wrapping ``act``
        or ``filter.sample``); or its filter's step or its solves would not run compiled (a
        filter other than :class:`~bcr_torch.inference.KalmanFilter` itself, a drift other
        than the library's random walk or Robbins-Monro, float32, ``kernel="torch"`` on
        either, n or m > 16).

        Args:
            optimal: `(B, m, n)` the true plants' gains, for the gain error.
        """
        from bcr_torch.inference import KalmanFilter

        plant = task.plant
        compiled_draw = getattr(controller, "compiled_draw", None)
        spec = compiled_draw() if compiled_draw is not None else None
        filt = getattr(controller, "filter", None)
        if (spec is None or type(filt) is not KalmanFilter or _replaces_methods(controller)
                or _replaces_methods(filt) or type(plant) is not LinearGaussianPlant
                or type(task).stage_cost is not LQTask.stage_cost
                or task.switch_plant is not None or optimal.dim() != 3):
            return None
        n, m = plant.state_dim, plant.control_dim
        small = max(n, m) <= riccati_kernel.MAX_SIZE
        operands = (plant.F, plant.G, task.Q, task.R, optimal)
        # The kernels whose arithmetic the step runs first: their choice decides, and the
        # closed-loop kernel is built only where it can run.
        if not (riccati_kernel.applies(None, *operands, fits=small)
                and filt.compiled_operands() is not None
                and loop_kernel.applies(kernel, *operands)):
            return None
        return cls(task, controller, optimal, *spec)

    def __call__(self, x: torch.Tensor, plant_gen: torch.Generator, trace: Trace, t: int):
        """Step every run from x `(B, n)` and write step t's records into ``trace`` (all but
        ``failed_solves``, the caller's).

        Returns ``(gain (B, m, n), x_next (B, n), norm (B,), fresh)`` with ``fresh`` the
        step's :meth:`LQTask.draw_starts` numbers, the controller and its filter advanced; or
        None, with the controller, the filter, both generators and every record but row t
        as they were, for the reference path to run this step.
        """
        task, controller = self.task, self.controller
        filt = controller.filter
        operands = filt.compiled_operands()
        if operands is None:  # the filter's kernel choice changed since the start
            return None
        mean, cov, drift, alpha, obs_noise = operands
        ctrl_gen = controller.generator
        ctrl_state, plant_state = ctrl_gen.get_state(), plant_gen.get_state()
        B, d = mean.shape
        # The reference path's draws, in its order: the posterior draw's normals (Filter.sample
        # draws them at every temperature), then the plant noise's normals (the plant's
        # sample_noise: its factor times them, here in the kernel), the cost noise, the starts.
        z = (torch.randn(B, d, generator=ctrl_gen, dtype=mean.dtype) if self.draws
             else mean)
        noise = torch.randn(B, self.F.shape[-1], generator=plant_gen, dtype=task.dtype)
        torch.randn(B, generator=plant_gen, dtype=task.dtype)  # cost noise: unused by these
        fresh = task.draw_starts(plant_gen)
        keep = controller.gain.contiguous() if self.keeps_gain else None
        records = [trace.gain_error, trace.gain_first, trace.cost, trace.gain_mean,
                   trace.gain_var, trace.states, trace.param_mean, trace.param_std,
                   trace.max_state_norm]
        status, gain, solved, x_next, norm, new_mean, new_cov, new_drift, ok = \
            torch.ops.bcr_loop.step(mean, cov, drift, alpha, obs_noise, z, self.temperature,
                                    self.Q, self.R, self.F, self.G, self.noise_factor, noise,
                                    self.optimal, x.contiguous(), self.bound, GAIN_MAX_ITER, keep,
                                    t, records)
        if status != StepStatus.DONE:
            ctrl_gen.set_state(ctrl_state)
            plant_gen.set_state(plant_state)
            self.handed_back[StepStatus(status)] += 1
            return None
        filt.commit_compiled(new_mean, new_cov, new_drift if alpha is not None else None, ok)
        controller.adopt_compiled_gain(gain, solved)
        self.done += 1
        return gain, x_next, norm, fresh


def _replaces_methods(obj) -> bool:
    """Whether ``obj`` has an instance attribute that shadows a method of its class (a
    recorder or a patch): its own step must then run, not the kernel's."""
    cls = type(obj)
    return any(callable(getattr(cls, name, None)) for name in vars(obj))
