"""A strong swing-up reference on the true parameters: energy pumping, then a saturated LQR
catch near upright (``energy-oracle``).

Pendulum (torque ``u`` on a damped pendulum, angle ``a`` from upright, rate ``w``, true
``(m, l, b)``): the energy relative to upright at rest is ``E = m l^2 w^2 / 2 + m g l
(cos a - 1)`` (``-2 m g l`` hanging at rest, 0 upright), and along the continuous dynamics
``dE/dt = w (u - b w)``. Astrom & Furuta (2000, "Swinging up a pendulum by energy control",
Automatica 36(2), 287-295) pump with ``u = sat(k (E_up - E) * sign(...))``, the sign that
makes the input's power positive; for a torque input that is ``sign(w)`` (their
``sign(theta_dot cos theta)`` is for an input that accelerates the pivot, as on the cart-pole
below). Here, with the true damping cancelled:

    u = clip(b w + u_max * sat(k_E (E_up - E) / (m g l)) * sign(w), -u_max, u_max)

so that ``dE/dt = u_max |w| - b w^2 >= 0`` (full torque) while the energy is more than
``m g l / k_E`` below upright and the energy is regulated to ``E_up`` from either side
(A&F's proportional zone). ``sign(0) = +1`` is the kick that starts a pendulum at rest
hanging down (at rest, no energy-increasing direction exists; any torque breaks the tie).

Cart-pole (force on the cart, the classic equations with pole half-length ``l``): the pole's
energy is ``E = (2/3) m l^2 w^2 + m g l (cos a - 1)`` and ``dE/dt = -m l w cos(a) xdd`` for
the cart's acceleration ``xdd``, which is A&F's setting exactly. The desired acceleration is
their law plus a spring-damper keeping the cart near the centre of its track,

    xdd* = g * sat(k_E (E_up - E) / (m g l)) * sign(w cos a)' - w_c^2 x - 2 w_c v

(``sign(w cos a)`` with the sign that raises the energy, ``w_c`` a fraction of the pole's
natural frequency ``sqrt(3 g / (4 l))``), turned into the force that gives it on the true
model (partial feedback linearisation, Spong 1995) and clipped to the force limit.

Catch (both): LQR on the linearisation at upright, discretised with the plant's own step
(:meth:`~bcr_torch.systems.nonlinear.NonlinearPlant.linearization`; the Riccati equation is
the library's :func:`~bcr_torch.control.riccati.solve_dare`), ``u = clip(-K x)`` with the
angle wrapped. Q and R by Bryson's rule on the task's own scales: ``1 / tolerance^2`` on the
angle and the rate (the upright tolerance), ``1 / track_limit^2`` and ``1 / (track_limit /
1 s)^2`` on a cart's position and velocity, ``1 / u_max^2`` on the input. A run enters the
catch when its wrapped angle is within ``CATCH_ANGLE`` and the LQR's cost-to-go ``x' P x`` is
within ``CATCH_LEVEL`` (in units of the stage cost of one step at the tolerance) and leaves it
(back to pumping) only when it is outside twice both: hysteresis, so it does not chatter.

Every constant is one setting for both plants and every experiment, in physical units
(fractions of ``m g l``, of ``g``, of the natural frequency, of the limits): see
docs/nonlinear.md for how they were chosen.
"""

from __future__ import annotations

import math

import torch

from bcr_torch.control.riccati import solve_dare
from bcr_torch.controllers.base import Controller
from bcr_torch.errors import InputError
from bcr_torch.systems.nonlinear import GRAVITY
from bcr_torch.systems.swingup import wrap_angle

__all__ = ["ENERGY_PLANTS", "EnergySwingUp"]

ENERGY_PLANTS = ("pendulum", "cartpole")  # the plant types it has a swing-up law for

PUMP_GAIN = 10.0  # k_E: full input until the energy is within m g l / 10 of upright
CART_SPRING = 0.2  # w_c as a fraction of the pole's natural frequency sqrt(3 g / (4 l))
CATCH_ANGLE = 0.5  # rad: the linearisation is trusted within ~30 degrees of upright
CATCH_LEVEL = 50.0  # x' P x at entry, in units of one step's stage cost at the tolerance
LEAVE_FACTOR = 2.0  # hysteresis: leave the catch only beyond twice the entry region


class EnergySwingUp(Controller):
    """``energy-oracle``: energy pumping on the true parameters, then a saturated LQR catch.

    Args:
        plant_type: ``pendulum`` or ``cartpole`` (:data:`ENERGY_PLANTS`); the task it starts
            on must have that plant's state layout.
        pump_gain, cart_spring, catch_angle, catch_level, leave_factor: the module's
            constants (one setting for every experiment; arguments for tests and studies).

    Attributes (after ``start``):
        catch_gain: `(B, m, n)` the LQR gain of each run's linearisation at upright.
        catching: `(B,)` bool, the runs under the catch law now.
    """

    key = "energy-oracle"

    def __init__(self, plant_type: str, pump_gain: float = PUMP_GAIN,
                 cart_spring: float = CART_SPRING, catch_angle: float = CATCH_ANGLE,
                 catch_level: float = CATCH_LEVEL, leave_factor: float = LEAVE_FACTOR):
        if plant_type not in ENERGY_PLANTS:
            raise InputError(f"energy-oracle: no swing-up law for plant type {plant_type!r} "
                             f"(it has one for {', '.join(ENERGY_PLANTS)})")
        for name, value in (("pump_gain", pump_gain), ("cart_spring", cart_spring),
                            ("catch_angle", catch_angle), ("catch_level", catch_level),
                            ("leave_factor", leave_factor)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                    not 0 < value < math.inf:
                raise InputError(f"energy-oracle: {name} must be a finite number > 0, got "
                                 f"{value!r}")
        if leave_factor < 1:
            raise InputError(f"energy-oracle: leave_factor must be >= 1, got {leave_factor!r}")
        self.plant_type = plant_type
        self.pump_gain = float(pump_gain)
        self.cart_spring = float(cart_spring)
        self.catch_angle = float(catch_angle)
        self.catch_level = float(catch_level)
        self.leave_factor = float(leave_factor)

    def _start(self):
        task, plant = self.task, self.task.plant
        expected = (2, 0, 1, None) if self.plant_type == "pendulum" else (4, 2, 3, 0)
        layout = (plant.state_dim, task.angle_index, task.rate_index, task.position_index)
        if layout != expected or plant.control_dim != 1 or plant.param_dim != 3:
            raise InputError(f"energy-oracle: the task is not a {self.plant_type} swing-up "
                             f"(state dim, angle, rate, position indices {layout}, expected "
                             f"{expected})")
        self.Q, self.R = self.catch_weights()
        A, B = plant.linearization()
        sol = solve_dare(A, B, self.Q, self.R)
        self.catch_ok = sol.ok
        self.catch_gain = sol.K
        self.cost_to_go = sol.X
        self.gain = sol.K.clone()
        self.failed_solves += (~sol.ok).long()
        self.catching = torch.zeros(task.num_runs, dtype=torch.bool)

    def catch_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(Q (n, n), R (1, 1))`` of the catch: Bryson's rule on the task's scales."""
        task, dtype = self.task, self.task.dtype
        scales = [0.0] * task.state_dim
        scales[task.angle_index] = task.angle_tol
        scales[task.rate_index] = task.rate_tol
        if task.position_index is not None:
            track = task.track_limit if math.isfinite(task.track_limit) else 1.0
            scales[task.position_index] = track
            scales[1 - task.position_index if task.position_index < 2 else 1] = track
        Q = torch.diag(torch.tensor([1.0 / s**2 for s in scales], dtype=dtype))
        R = torch.tensor([[1.0 / task.plant.u_max**2]], dtype=dtype)
        return Q, R

    # ------------------------------------------------------------------ the two laws
    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """`(B,)` the pole's energy relative to upright at rest, for states x `(B, n)`."""
        theta = self.task.plant.theta
        mass, length = (theta[:, 0], theta[:, 1]) if self.plant_type == "pendulum" else \
            (theta[:, 1], theta[:, 2])
        inertia = mass * length**2 * (1.0 if self.plant_type == "pendulum" else 4.0 / 3.0)
        angle, rate = x[:, self.task.angle_index], x[:, self.task.rate_index]
        return 0.5 * inertia * rate**2 + mass * GRAVITY * length * (torch.cos(angle) - 1.0)

    def pump(self, x: torch.Tensor) -> torch.Tensor:
        """`(B,)` the energy-pumping input (clipped to the limit)."""
        plant, theta = self.task.plant, self.task.plant.theta
        angle, rate = x[:, self.task.angle_index], x[:, self.task.rate_index]
        if self.plant_type == "pendulum":
            weight = theta[:, 0] * GRAVITY * theta[:, 1]  # m g l
            shortfall = (-self.energy(x) / weight * self.pump_gain).clamp(-1.0, 1.0)
            direction = torch.where(rate >= 0, 1.0, -1.0).to(x.dtype)  # sign(0) = +1: kick
            u = theta[:, 2] * rate + plant.u_max * shortfall * direction
            return u.clamp(-plant.u_max, plant.u_max)
        cart, pole, half = theta[:, 0], theta[:, 1], theta[:, 2]
        weight = pole * GRAVITY * half
        shortfall = (-self.energy(x) / weight * self.pump_gain).clamp(-1.0, 1.0)
        power = rate * torch.cos(angle)  # dE/dt = -m l w cos(a) xdd
        direction = torch.where(power >= 0, -1.0, 1.0).to(x.dtype)
        omega = self.cart_spring * torch.sqrt(3.0 * GRAVITY / (4.0 * half))
        pos, vel = x[:, self.task.position_index], x[:, 1]
        accel = GRAVITY * shortfall * direction - omega**2 * pos - 2.0 * omega * vel
        return self._force(x, accel).clamp(-plant.u_max, plant.u_max)

    def _force(self, x: torch.Tensor, accel: torch.Tensor) -> torch.Tensor:
        """`(B,)` the force that gives the cart the acceleration ``accel`` `(B,)` on the true
        cart-pole (the classic equations solved for the force)."""
        theta = self.task.plant.theta
        cart, pole, half = theta[:, 0], theta[:, 1], theta[:, 2]
        angle, rate = x[:, 2], x[:, 3]
        sin, cos = torch.sin(angle), torch.cos(angle)
        angle_acc = (GRAVITY * sin - cos * accel) / (4.0 / 3.0 * half)
        return (cart + pole) * accel + pole * half * (angle_acc * cos - rate**2 * sin)

    def catch(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(u `(B,)` the saturated LQR input, level `(B,)` its cost-to-go ``x' P x`` in units
        of one step's stage cost at the tolerance) for the angle-wrapped state."""
        z = x.clone()
        z[:, self.task.angle_index] = wrap_angle(x[:, self.task.angle_index])
        u = -(self.catch_gain @ z[..., None])[:, 0, 0]
        level = (z[:, None, :] @ self.cost_to_go @ z[..., None])[:, 0, 0]
        u_max = self.task.plant.u_max
        return u.clamp(-u_max, u_max), level

    def act(self, x):
        u_catch, level = self.catch(x)
        angle = wrap_angle(x[:, self.task.angle_index]).abs()
        inside = self.catch_ok & (angle <= self.catch_angle) & (level <= self.catch_level)
        outside = (angle > self.leave_factor * self.catch_angle) | \
            (level > self.leave_factor * self.catch_level) | ~self.catch_ok
        self.catching = (self.catching | inside) & ~outside
        u = torch.where(self.catching, u_catch, self.pump(x))
        return u[:, None], self.gain

    def _extra_state(self):
        return {"catching": self.catching.clone()}

    def _load_extra_state(self, state):
        self.catching = state["catching"].clone()
