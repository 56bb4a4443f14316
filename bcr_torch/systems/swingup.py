"""Swing-up tasks: bring a pendulum from hanging down to upright under an input limit, with
unknown physical parameters, and keep it there.

A task is one episode per run: it starts hanging at rest, has ``time_limit`` steps to reach the
upright tolerance and must then stay inside it for ``hold`` steps. The input limit is below
what lifts the pendulum directly (``u_max < m g l``), so a controller must pump energy over
several swings: LQR on a linearisation cannot do it; a model-predictive controller can.

The stage cost is periodic in the angle (the squared angle wrapped to ``(-pi, pi]``), so a
pendulum that comes up after a full turn is upright. Parameters are positive, drawn per run
from a log-normal prior as for the balancing tasks (:func:`~bcr_torch.systems.nonlinear.
log_normal_plant`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bcr_torch.errors import InputError
from bcr_torch.systems.nonlinear import NonlinearPlant, log_normal_plant, pendulum_dynamics

__all__ = ["SwingUpTask", "pendulum_swingup", "success_steps", "wrap_angle"]


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """The angle in ``[-pi, pi)``, elementwise."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


@dataclass
class SwingUpTask:
    """A batch of swing-up episodes, one per run.

    Attributes:
        plant: the true plants `(B,)` (:class:`NonlinearPlant`; its ``u_max`` is the limit).
        time_limit: steps within which the pendulum must be upright.
        hold: steps it must then stay upright; an episode has ``time_limit + hold`` steps.
        angle_index, rate_index: where the pole's angle from upright and its rate sit in x.
        angle_tol, rate_tol: upright means ``|wrap(angle)| <= angle_tol`` and
            ``|rate| <= rate_tol``.
        angle_weight, rate_weight, input_weight: the stage cost
            ``w_a wrap(angle)^2 + w_r rate^2 + w_u u^2``.
        start: `(n,)` the start of every episode (hanging at rest).
    """

    plant: NonlinearPlant
    time_limit: int
    hold: int
    start: torch.Tensor
    angle_index: int = 0
    rate_index: int = 1
    angle_tol: float = 0.2
    rate_tol: float = 1.0
    angle_weight: float = 1.0
    rate_weight: float = 0.1
    input_weight: float = 0.001

    def __post_init__(self):
        for name, low in (("time_limit", 1), ("hold", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InputError(f"{name} must be an integer >= {low}, got {value!r}")
        for name in ("angle_tol", "rate_tol", "angle_weight", "rate_weight", "input_weight"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                    not 0 <= value < math.inf:
                raise InputError(f"{name} must be a finite number >= 0, got {value!r}")
        n = self.plant.state_dim
        self.start = torch.as_tensor(self.start, dtype=self.plant.dtype)
        if self.start.shape != (n,) or not bool(torch.isfinite(self.start).all()):
            raise InputError(f"start must be {n} finite numbers (the state), got {self.start}")

    @property
    def num_runs(self) -> int:
        return self.plant.theta.shape[0]

    @property
    def state_dim(self) -> int:
        return self.plant.state_dim

    @property
    def control_dim(self) -> int:
        return self.plant.control_dim

    @property
    def steps(self) -> int:
        return self.time_limit + self.hold

    @property
    def dtype(self) -> torch.dtype:
        return self.plant.dtype

    def cost(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Stage cost `(*b)` of states x `(*b, n)` and inputs u `(*b, m)`."""
        angle = wrap_angle(x[..., self.angle_index])
        return (self.angle_weight * angle.square() + self.rate_weight
                * x[..., self.rate_index].square() + self.input_weight * u.square().sum(-1))

    def upright(self, x: torch.Tensor) -> torch.Tensor:
        """`(*b)` bool: inside the upright tolerance."""
        return (wrap_angle(x[..., self.angle_index]).abs() <= self.angle_tol) & \
            (x[..., self.rate_index].abs() <= self.rate_tol)


def success_steps(upright: torch.Tensor, time_limit: int, hold: int) -> torch.Tensor:
    """The first step s <= ``time_limit`` from which the run stays upright for ``hold`` steps
    (``upright[s : s + hold]`` all True), per run; -1 where there is none.

    Args:
        upright: `(T, B)` bool, ``upright[t]`` for the state after step t (so step s means
            upright from time ``(s + 1) dt`` on).
    """
    steps, runs = upright.shape
    windows = upright[: time_limit + hold].to(torch.int64)
    if steps < hold:
        return torch.full((runs,), -1, dtype=torch.int64)
    # Counts of upright steps over every window of `hold`, by a cumulative sum.
    total = torch.cat([torch.zeros(1, runs, dtype=torch.int64), windows.cumsum(0)])
    held = (total[hold:] - total[:-hold]) == hold  # (T - hold + 1, B): window from s held
    held = held[: time_limit + 1]
    found = held.any(0)
    first = held.to(torch.int64).argmax(0)
    return torch.where(found, first, torch.full_like(first, -1))


# The pendulum of the balancing task (nominal m = 1, l = 1, b = 0.1), with a torque limit of
# 3 (m g l ~ 9.8): from hanging it needs two or more swings.
PENDULUM_NOMINAL = (1.0, 1.0, 0.1)
PENDULUM_NAMES = ("mass", "length", "damping")


def pendulum_swingup(runs: int, seed: int, dt: float = 0.05, u_max: float = 3.0,
                     noise_std: float = 0.01, prior_log_std: float = 0.3,
                     time_limit_s: float = 12.0, hold_s: float = 1.0,
                     dtype: torch.dtype = torch.float64) -> SwingUpTask:
    """Pendulum swing-up for ``runs`` runs, true ``(m, l, b)`` per run from the log-normal
    prior around the nominal (drawn from ``seed``); 12 s to come up, 1 s to hold."""
    generator = torch.Generator().manual_seed(seed)
    plant = log_normal_plant(pendulum_dynamics(dt), PENDULUM_NOMINAL, PENDULUM_NAMES, 2, runs,
                             generator, u_max, noise_std, prior_log_std, dtype)
    return SwingUpTask(plant, time_limit=round(time_limit_s / dt), hold=round(hold_s / dt),
                       start=torch.tensor([math.pi, 0.0], dtype=dtype))
