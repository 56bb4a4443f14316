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

__all__ = ["SWINGUP_LAYOUTS", "SwingUpLayout", "SwingUpTask", "pendulum_swingup", "success_steps",
           "swingup_task", "wrap_angle"]


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """The angle in ``[-pi, pi)``, elementwise."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


OFF_TRACK_PENALTY = 100.0  # stage cost added while a cart is beyond its track


@dataclass
class SwingUpTask:
    """A batch of swing-up episodes, one per run.

    Attributes:
        plant: the true plants `(B,)` (:class:`NonlinearPlant`; its ``u_max`` is the limit).
        dt: the plant's time step (planning horizons are set in seconds).
        time_limit: steps within which the pendulum must be upright.
        hold: steps it must then stay upright; an episode has ``time_limit + hold`` steps.
        start: `(n,)` the start of every episode (hanging at rest).
        angle_index, rate_index: where the pole's angle from upright and its rate sit in x.
        state_weights: `(n,)` the stage cost's weights ``w``: ``sum_i w_i x_i^2`` with the
            angle wrapped to ``[-pi, pi)``, plus ``input_weight * |u|^2``.
        input_weight: see ``state_weights``.
        angle_tol, rate_tol: upright means ``|wrap(angle)| <= angle_tol`` and
            ``|rate| <= rate_tol``.
        position_index, track_limit: a cart's position and the half-length of its track: a
            run whose cart leaves it has failed (it stays where it left, costing
            OFF_TRACK_PENALTY more per step, and never counts as upright). None / inf: no
            track.
    """

    plant: NonlinearPlant
    dt: float
    time_limit: int
    hold: int
    start: torch.Tensor
    angle_index: int = 0
    rate_index: int = 1
    state_weights: tuple[float, ...] = (1.0, 0.1)
    input_weight: float = 0.001
    angle_tol: float = 0.2
    rate_tol: float = 1.0
    position_index: int | None = None
    track_limit: float = math.inf

    def __post_init__(self):
        n = self.plant.state_dim
        for name, low in (("time_limit", 1), ("hold", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InputError(f"{name} must be an integer >= {low}, got {value!r}")
        for name in ("angle_tol", "rate_tol", "input_weight"):
            _check_number(name, getattr(self, name))
        if not (isinstance(self.dt, (int, float)) and 0 < self.dt < math.inf):
            raise InputError(f"dt must be a finite number > 0, got {self.dt!r}")
        if not (isinstance(self.track_limit, (int, float)) and self.track_limit > 0):
            raise InputError(f"track_limit must be a number > 0 (inf: no track), got "
                             f"{self.track_limit!r}")
        weights = tuple(self.state_weights)
        if len(weights) != n:
            raise InputError(f"state_weights must be {n} numbers (one per state), got "
                             f"{len(weights)}")
        for value in weights:
            _check_number("state_weights", value)
        self.state_weights = weights
        self._weights: dict[torch.dtype, torch.Tensor] = {}
        indices = [self.angle_index, self.rate_index] + (
            [] if self.position_index is None else [self.position_index])
        if len(set(indices)) != len(indices) or not all(
                isinstance(i, int) and 0 <= i < n for i in indices):
            raise InputError(f"angle_index, rate_index and position_index must be distinct "
                             f"state indices in [0, {n}), got {indices}")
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
        weights = self._weights.get(x.dtype)
        if weights is None:  # made once per dtype: the planner calls this every horizon step
            weights = self._weights[x.dtype] = torch.tensor(self.state_weights, dtype=x.dtype)
        squares = x.square()
        angle = wrap_angle(x[..., self.angle_index]).square()
        squares = torch.cat([squares[..., :self.angle_index], angle[..., None],
                             squares[..., self.angle_index + 1:]], dim=-1)
        cost = squares @ weights + self.input_weight * u.square().sum(-1)
        if self.position_index is not None and math.isfinite(self.track_limit):
            cost = cost + OFF_TRACK_PENALTY * self.off_track(x)
        return cost

    def off_track(self, x: torch.Tensor) -> torch.Tensor:
        """`(*b)` bool: the cart is beyond its track (never, without a track)."""
        if self.position_index is None:
            return torch.zeros(x.shape[:-1], dtype=torch.bool)
        return x[..., self.position_index].abs() > self.track_limit

    def upright(self, x: torch.Tensor) -> torch.Tensor:
        """`(*b)` bool: inside the upright tolerance (and on the track)."""
        return (wrap_angle(x[..., self.angle_index]).abs() <= self.angle_tol) & \
            (x[..., self.rate_index].abs() <= self.rate_tol) & ~self.off_track(x)


def _check_number(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not 0 <= value < math.inf:
        raise InputError(f"{name} must be a finite number >= 0, got {value!r}")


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
    return swingup_task(plant, "pendulum", dt, round((time_limit_s + hold_s) / dt), hold_s)


@dataclass(frozen=True)
class SwingUpLayout:
    """Where a plant type keeps its pole, its cart and the default stage-cost weights."""

    angle_index: int
    rate_index: int
    position_index: int | None
    state_weights: tuple[float, ...]


# The plant types that swing up (names of :mod:`bcr_torch.systems.plant_types`). Weights: the
# angle dominates; the cart-pole's cart is kept near the middle of its track.
SWINGUP_LAYOUTS = {
    "pendulum": SwingUpLayout(0, 1, None, (1.0, 0.1)),
    "cartpole": SwingUpLayout(2, 3, 0, (0.1, 0.01, 1.0, 0.1)),
}


def swingup_task(plant: NonlinearPlant, plant_type: str, dt: float, steps: int, hold_s: float,
                 angle_tol: float = 0.2, rate_tol: float = 1.0,
                 state_weights: tuple[float, ...] | None = None, input_weight: float = 0.001,
                 track_limit: float = math.inf) -> SwingUpTask:
    """The swing-up episode of ``steps`` steps for a plant of ``plant_type`` (a key of
    :data:`SWINGUP_LAYOUTS`): hanging at rest at the start, ``hold_s`` seconds to hold."""
    if plant_type not in SWINGUP_LAYOUTS:
        raise InputError(f"plant_type must be one of {', '.join(SWINGUP_LAYOUTS)}, got "
                         f"{plant_type!r}")
    layout = SWINGUP_LAYOUTS[plant_type]
    hold = round(hold_s / dt)
    start = torch.zeros(plant.state_dim, dtype=plant.dtype)
    start[layout.angle_index] = math.pi
    return SwingUpTask(plant, dt, time_limit=steps - hold, hold=hold, start=start,
                       angle_index=layout.angle_index, rate_index=layout.rate_index,
                       state_weights=tuple(state_weights or layout.state_weights),
                       input_weight=input_weight, angle_tol=angle_tol, rate_tol=rate_tol,
                       position_index=layout.position_index, track_limit=track_limit)
