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

    u = clip(b w + u_max * sat(k_E (E_up - E~) / (m g l)) * sign(w), -u_max, u_max)

so that the energy rises at the largest rate the limit allows (``u_max |w| - b w^2``, full
torque) while it is more than ``m g l / k_E`` below upright, and is regulated to ``E_up``
from either side (A&F's proportional zone). ``sign(0) = +1`` is the kick that starts a
pendulum at rest hanging down (at rest, no energy-increasing direction exists; any torque
breaks the tie).

``E~`` is the energy the plant's own step conserves, not ``E``: the pendulum is stepped by
semi-implicit (symplectic) Euler at ``dt = 0.05``, along which ``E`` itself swings by about
+-0.1 m g l within one near-upright swing (it reads high at the bottom, low at the top), more
than the margin a heavy pendulum can be caught with (``u_max / m g l`` rad from upright at
most, an energy of ``(u_max / m g l)^2 / 2`` m g l: 0.004 m g l at m g l = 34.5). Regulating
``E`` left such runs turning back ~0.25 rad short of upright (95 of the 100 runs of
``pendulum-swingup`` up within 12 s, against 98 with ``E~``). The symplectic Euler step
conserves, to ``O(dt^3)``, the modified Hamiltonian of backward error analysis (Hairer,
Lubich & Wanner, *Geometric Numerical Integration*, 2nd ed. 2006, ch. IX), with ``p = m l^2
w`` and ``H_q = -m g l sin a``:

    E~ = E - (dt/2) H_p H_q + (dt^2/12) (H_pp H_q^2 + H_qq H_p^2)

(zero upright at rest, as ``E``; along an undamped, unforced near-homoclinic swing it stays
within 4e-4 m g l where ``E`` moves by 0.2 m g l: tests). :meth:`EnergySwingUp.energy`
returns ``E~`` and :meth:`EnergySwingUp.physical_energy` ``E``.

Cart-pole (force on the cart, the classic equations with pole half-length ``l``): the pole's
energy is ``E = (2/3) m l^2 w^2 + m g l (cos a - 1)`` and ``dE/dt = -m l w cos(a) xdd`` for
the cart's acceleration ``xdd``, which is A&F's setting exactly. The desired acceleration is
their law (amplitude ``g``) plus a critically damped spring-damper keeping the cart near the
centre of its track,

    xdd* = g * sat(k_E (E_up - E) / (m g l)) * s - w_c^2 x - 2 w_c v,   s = -sign(w cos a)

(``s`` the sign that raises the energy), turned into the force that gives it on the true
model (partial feedback linearisation, Spong 1995, "The swing up control problem for the
acrobot", IEEE Control Systems 15(1)) and clipped to the force limit. ``w_c`` is half the
pole's natural frequency ``w_p = sqrt(3 g / (4 l))`` (an octave below it, so the centring
does not resonate with the pumping); it is sized by the track: the first half swing leaves
the cart a mean velocity of about ``g pi / (2 w_p)`` (4 m/s for the nominal pole), which a
critically damped spring carries at most ``v0 / (e w_c)`` away, plus the stationary swing of
the cart under the square-wave pumping, ``16 l / (3 pi (1 + (w_c/w_p)^2))``: 1.4 m at
``w_c = w_p / 2`` for the nominal pole, inside the 2.4 m track, where ``w_p / 5`` gives 2.7 m
and leaves it (rough superpositions of linear responses; measured on the 100 runs of
``cartpole-swingup``: 65 carts off the track at ``w_p / 5``, 21 at ``0.3 w_p``, none at
``0.5 w_p`` or ``0.7 w_p``). The cart-pole's explicit Euler step
has no conserved energy to regulate instead of ``E`` (it gains energy every step); its catch
has force to spare (the pole's weight is ~1 N against a 10 N limit), so ``E`` serves.

Catch (both): LQR on the linearisation at upright, discretised with the plant's own step
(:meth:`~bcr_torch.systems.nonlinear.NonlinearPlant.linearization`; the Riccati equation is
the library's :func:`~bcr_torch.control.riccati.solve_dare`), ``u = clip(-K x)`` with the
angle wrapped. Q and R by Bryson's rule on the task's own scales: ``1 / tolerance^2`` on the
angle and the rate (the upright tolerance), ``1 / track_limit^2`` and ``1 / (track_limit /
1 s)^2`` on a cart's position and velocity, ``1 / u_max^2`` on the input. A run enters the
catch when its wrapped angle is within ``CATCH_ANGLE`` and the LQR's cost-to-go ``x' P x`` is
within ``CATCH_LEVEL`` in units of one step's stage cost at the scales (``x_s' Q x_s = n``
for the state ``x_s`` of the scales), and leaves it (back to pumping) only when it is
outside twice either: hysteresis, so it does not chatter.

Every constant is one setting for every run and experiment, in physical units (fractions of
``m g l``, of ``g``, of the natural frequency, of the limits); docs/nonlinear.md has the
measurements.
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
CART_SPRING = 0.5  # w_c as a fraction of the pole's natural frequency sqrt(3 g / (4 l))
CATCH_ANGLE = 0.5  # rad: the linearisation is trusted within ~30 degrees of upright
CATCH_LEVEL = 50.0  # x' P x at entry, in units of one step's stage cost at the scales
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
        self.level_unit = float(task.state_dim)  # x_s' Q x_s at the scales: one per state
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
            scales[task.position_index + 1] = track  # the cart's velocity follows its position
        Q = torch.diag(torch.tensor([1.0 / s**2 for s in scales], dtype=dtype))
        R = torch.tensor([[1.0 / task.plant.u_max**2]], dtype=dtype)
        return Q, R

    # ------------------------------------------------------------------ the two laws
    def physical_energy(self, x: torch.Tensor) -> torch.Tensor:
        """`(B,)` the pole's energy ``E`` relative to upright at rest, for states x `(B, n)`."""
        mass, length, inertia = self._pole()
        angle, rate = x[:, self.task.angle_index], x[:, self.task.rate_index]
        return 0.5 * inertia * rate**2 + mass * GRAVITY * length * (torch.cos(angle) - 1.0)

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """`(B,)` the energy the law regulates, for states x `(B, n)`: for the pendulum the
        modified energy ``E~`` its symplectic Euler step conserves (module docstring), for
        the cart-pole ``E``."""
        energy = self.physical_energy(x)
        if self.plant_type != "pendulum":
            return energy
        mass, length, inertia = self._pole()
        weight = mass * GRAVITY * length
        angle, rate = x[:, self.task.angle_index], x[:, self.task.rate_index]
        h = self.task.dt
        h_q = -weight * torch.sin(angle)  # dH/dq; dH/dp = rate, d2H/dp2 = 1 / inertia
        return energy - 0.5 * h * rate * h_q + h**2 / 12.0 * (
            h_q**2 / inertia - weight * torch.cos(angle) * rate**2)

    def _pole(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`(B,)` each: the pole's mass, its length to the centre of mass (the pendulum's
        point mass; the cart-pole's half-length) and its inertia about the pivot."""
        theta = self.task.plant.theta
        if self.plant_type == "pendulum":
            return theta[:, 0], theta[:, 1], theta[:, 0] * theta[:, 1]**2
        return theta[:, 1], theta[:, 2], 4.0 / 3.0 * theta[:, 1] * theta[:, 2]**2

    def pump(self, x: torch.Tensor) -> torch.Tensor:
        """`(B,)` the energy-pumping input (clipped to the limit)."""
        plant, theta = self.task.plant, self.task.plant.theta
        angle, rate = x[:, self.task.angle_index], x[:, self.task.rate_index]
        mass, length, _ = self._pole()
        weight = mass * GRAVITY * length  # m g l
        shortfall = (-self.energy(x) / weight * self.pump_gain).clamp(-1.0, 1.0)
        if self.plant_type == "pendulum":
            direction = torch.where(rate >= 0, 1.0, -1.0).to(x.dtype)  # sign(0) = +1: kick
            u = theta[:, 2] * rate + plant.u_max * shortfall * direction
            return u.clamp(-plant.u_max, plant.u_max)
        power = rate * torch.cos(angle)  # dE/dt = -m l w cos(a) xdd
        direction = torch.where(power >= 0, -1.0, 1.0).to(x.dtype)
        omega = self.cart_spring * torch.sqrt(3.0 * GRAVITY / (4.0 * length))  # w_c
        pos, vel = x[:, self.task.position_index], x[:, self.task.position_index + 1]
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
        of one step's stage cost at the scales) for the angle-wrapped state."""
        z = x.clone()
        z[:, self.task.angle_index] = wrap_angle(x[:, self.task.angle_index])
        u = -(self.catch_gain @ z[..., None])[:, 0, 0]
        level = (z[:, None, :] @ self.cost_to_go @ z[..., None])[:, 0, 0] / self.level_unit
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
