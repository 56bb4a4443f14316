"""An LQ task: the true plant, the cost, the trial structure and the reference gain.

A task holds everything the simulator needs that does not depend on the controller, so every
controller in a comparison faces the very same task ("frozen" plants and noise).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch

from bcr_torch.control.riccati import DareSolution, solve_dare
from bcr_torch.control.stabilizability import unstabilisable_message
from bcr_torch.errors import InputError
from bcr_torch.memory import check_task_memory
from bcr_torch.systems.plants import LinearGaussianPlant, Plant
from bcr_torch.validation import as_tensor, check_float_dtype, check_matrix

START_KINDS = ("periphery", "sphere", "zero", "fixed")
NO_RESETS = 2**62  # trial_length 0: longer than any run, so no trial ever ends


@dataclass
class LQTask:
    """A batch of LQ control problems.

    Attributes:
        plant: the true plant, batch `(B,)` or shared.
        Q: `(n, n)` or `(B, n, n)` state cost; R: `(m, m)` or `(B, m, m)` input cost.
        num_runs: B, the number of independent runs; a batch whose plants and Riccati solves
            cannot fit in the available memory is refused (``MemoryRefused``, the estimate of
            :mod:`bcr_torch.running.resources` that the command line uses).
        trial_length: steps per trial; the state is reset to a fresh start after each trial.
            0, as in a config, means one episode without resets.
        start: how trials start: ``"periphery"`` (planar point mass: positions on a circle of
            radius ``start_radius``, zero velocity), ``"sphere"`` (uniform direction in R^n at
            radius ``start_radius``), ``"zero"`` (the origin; the default) or ``"fixed"`` (at
            ``x0``). Every default here is the config's ``[task]`` default.
            With ``trial_length`` >= the steps and an infinite ``reset_bound`` a run is one
            long episode, as in the regret literature.
        start_radius: distance of the start from the origin (the target).
        x0: `(n,)` the start for ``start="fixed"``.
        cost_noise_std: std of the noise on the observed cost (the direct case's sigma).
        reset_bound: a trial whose state norm exceeds this ends early and the next one
            starts (an experimenter stopping a movement that went off the screen); the
            transition is still observed. Infinite by default.
        divergence_bound: a run whose state norm exceeds this is stopped and flagged.
        prime_steps: steps before the controller acts, under the LQR gain of the true plant
            (its linearisation) for the cost ``(prime_cost_scale * I, I)`` plus input noise of
            std ``prime_excitation`` ("a stabilizing controller is known", Dean et al. 2018).
            Every learner observes the priming data; they are the same for every controller
            and are left out of every metric.
        prime_reset: start the controller's steps from ``x = 0`` after priming (Dean et al.
            2018's protocol) instead of the state priming left behind.
        switch_step: the step (after priming) from which ``switch_plant`` replaces the plant;
            0: the plant never changes. The oracle follows the change; the learners are not
            told (the case for a drift model).
        switch_plant: the linear plant after the switch (same n, m and noise covariance).
    """

    plant: Plant
    Q: torch.Tensor
    R: torch.Tensor
    num_runs: int
    trial_length: int = 0
    start: str = "zero"
    start_radius: float = 1.0
    cost_noise_std: float = 0.0
    divergence_bound: float = 1e6
    reset_bound: float = math.inf
    x0: torch.Tensor | None = None
    prime_steps: int = 0
    prime_cost_scale: float = 1.0
    prime_excitation: float = 1.0
    prime_reset: bool = False
    switch_step: int = 0
    switch_plant: LinearGaussianPlant | None = None
    _optimal: DareSolution | None = field(default=None, repr=False)

    def __post_init__(self):
        for name, low in (("num_runs", 1), ("trial_length", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InputError(f"{name} must be an integer >= {low}, got {value!r}")
        if self.trial_length == 0:  # one episode: a trial longer than any run
            self.trial_length = NO_RESETS
        self._check_plant()
        n, m = self.plant.state_dim, self.plant.control_dim
        for name, size in (("Q", n), ("R", m)):
            value = getattr(self, name)
            if isinstance(value, (int, float)):
                raise InputError(f"{name} must be a ({size}, {size}) matrix (tensor, numpy array "
                                 f"or nested list), got the number {value!r}; for {value!r} * I "
                                 f"pass {value!r} * torch.eye({size}, dtype=torch.float64)")
            value = as_tensor(value, name)
            check_matrix(value, name, size, size)
            setattr(self, name, value)
        plant_batch = tuple(getattr(self.plant, "batch_shape", ()))
        if plant_batch not in ((), (1,), (self.num_runs,)):
            raise InputError(f"plant: expected a shared plant or a batch of num_runs = "
                             f"{self.num_runs} plants, got batch shape {plant_batch}")
        if self.is_linear and plant_batch in ((), (1,)):
            # One plant no controller can stabilise has no J* and no reference: refused here,
            # as the CLI does. A batch of plants keeps its per-run flags (optimal.ok).
            message = unstabilisable_message(
                "LinearGaussianPlant", self.plant.F.reshape(n, n).detach().numpy(),
                self.plant.G.reshape(n, m).detach().numpy())
            if message:
                raise InputError(message)
        for name in ("start_radius", "cost_noise_std", "divergence_bound", "reset_bound"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value >= 0):  # False for NaN
                raise InputError(f"{name} must be a number >= 0, got {value!r}")
        if self.start not in START_KINDS:
            raise InputError(f"start must be one of {', '.join(START_KINDS)}, got {self.start!r}")
        if self.start == "periphery" and self.plant.state_dim != 4:
            raise InputError("start='periphery' needs the planar point mass state "
                             f"(x, vx, y, vy); got state_dim {self.plant.state_dim}")
        if self.start == "fixed":
            if self.x0 is None:
                raise InputError("start='fixed' needs x0, the start state (n,)")
            x0 = torch.as_tensor(self.x0, dtype=self.plant.dtype)
            if x0.shape != (self.plant.state_dim,) or not bool(torch.isfinite(x0).all()):
                raise InputError(f"x0 must be {self.plant.state_dim} finite numbers (the "
                                 f"state), got {self.x0!r}")
            self.x0 = x0
        if not (isinstance(self.prime_steps, int) and self.prime_steps >= 0):
            raise InputError(f"prime_steps must be an int >= 0, got {self.prime_steps!r}")
        if not self.prime_cost_scale > 0:
            raise InputError(f"prime_cost_scale must be > 0, got {self.prime_cost_scale!r}")
        if not self.prime_excitation >= 0:
            raise InputError(f"prime_excitation must be >= 0, got {self.prime_excitation!r}")
        if not isinstance(self.prime_reset, bool):
            raise InputError(f"prime_reset must be True or False, got {self.prime_reset!r}")
        self._check_switch()

    def _check_plant(self) -> None:
        """A plant (what the simulator calls), of a dtype the solves take, and a batch of
        runs that fits in memory (the CLI's estimate: refused before anything is allocated)."""
        if not isinstance(self.plant, Plant):
            raise InputError(f"plant: expected a plant (a LinearGaussianPlant, a NonlinearPlant "
                             f"or another Plant), got {type(self.plant).__name__}")
        check_float_dtype(self.plant.dtype, "plant")
        check_task_memory(self.num_runs, self.plant.state_dim, self.plant.control_dim)

    def _check_switch(self) -> None:
        step, after = self.switch_step, self.switch_plant
        if isinstance(step, bool) or not isinstance(step, int) or step < 0:
            raise InputError(f"switch_step must be an integer >= 0, got {step!r}")
        if (step > 0) != (after is not None):
            raise InputError("switch_step > 0 and switch_plant go together (got switch_step "
                             f"{step} and {'a' if after is not None else 'no'} switch_plant)")
        if after is None:
            return
        if not (self.is_linear and isinstance(after, LinearGaussianPlant)):
            raise InputError("a plant switch needs a linear plant and a linear switch_plant")
        if (after.state_dim, after.control_dim) != (self.state_dim, self.control_dim):
            raise InputError(f"switch_plant must have n = {self.state_dim} and m = "
                             f"{self.control_dim}, got {after.state_dim} and {after.control_dim}")
        if not torch.equal(torch.as_tensor(after.noise_cov).expand_as(self.plant.noise_cov),
                           self.plant.noise_cov):
            raise InputError("switch_plant must keep the plant's noise covariance (only F and "
                             "G change)")

    def after_switch(self) -> LQTask:
        """The same task with ``switch_plant`` as its plant (and no further switch)."""
        if self.switch_plant is None:
            raise InputError("this task has no plant switch")
        return dataclasses.replace(self, plant=self.switch_plant, switch_step=0,
                                   switch_plant=None, _optimal=None)

    def optimal_cost_per_step(self, steps: int) -> torch.Tensor:
        """J* of the plant in force at each step after priming, `(steps, B)` (the plant before
        and after a switch); linear plants only."""
        before = self.optimal_cost.expand(steps, self.num_runs).clone()
        if self.switch_plant is not None and self.switch_step < steps:
            before[self.switch_step:] = self.after_switch().optimal_cost
        return before

    @property
    def state_dim(self) -> int:
        return self.plant.state_dim

    @property
    def control_dim(self) -> int:
        return self.plant.control_dim

    @property
    def dtype(self) -> torch.dtype:
        return self.plant.dtype

    @property
    def optimal(self) -> DareSolution:
        """The DARE solution of the true plant per run (``K`` `(B, m, n)` is L*); for a
        nonlinear plant, of its linearisation at the target."""
        if self._optimal is None:
            F, G = self.plant.linearization()
            B = self.num_runs
            F, G = F.expand(B, *F.shape[-2:]), G.expand(B, *G.shape[-2:])
            self._optimal = solve_dare(F, G, self.Q, self.R)
        return self._optimal

    @property
    def is_linear(self) -> bool:
        """A linear plant: the optimal average cost J* and J(K) are defined."""
        return isinstance(self.plant, LinearGaussianPlant)

    @property
    def optimal_cost(self) -> torch.Tensor:
        """J* `(B,)` = trace(X* Omega_xi), the optimal stationary average stage cost of the true
        plant (NaN where its DARE failed). Linear plants only."""
        if not self.is_linear:
            raise InputError("optimal_cost needs a linear plant (J* is not defined here)")
        opt = self.optimal
        noise = self.plant.noise_cov.expand(self.num_runs, self.state_dim, self.state_dim)
        value = (opt.X * noise).sum((-2, -1))
        return torch.where(opt.ok, value, torch.nan)

    def priming_gain(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(K (B, m, n), ok (B,))``: the LQR gain of the true plant (linearised at the target)
        for the cost ``(prime_cost_scale * I, I)``; zero where that DARE fails."""
        F, G = self.plant.linearization()
        B, n, m = self.num_runs, self.state_dim, self.control_dim
        F, G = F.expand(B, n, n), G.expand(B, n, m)
        eye_n, eye_m = torch.eye(n, dtype=self.dtype), torch.eye(m, dtype=self.dtype)
        sol = solve_dare(F, G, self.prime_cost_scale * eye_n, eye_m)
        return torch.where(sol.ok[:, None, None], sol.K, 0.0), sol.ok

    def initial_states(self, generator: torch.Generator) -> torch.Tensor:
        """`(B, n)` fresh trial starts drawn from ``generator`` (``zero`` and ``fixed`` draw
        as many numbers as ``sphere`` and discard them)."""
        return self.starts_from(self.draw_starts(generator))

    def draw_starts(self, generator: torch.Generator) -> torch.Tensor:
        """The random numbers of one :meth:`initial_states` call, drawn from ``generator``:
        `(B,)` angles in [0, 2 pi) for ``periphery``, else `(B, n)` standard normals. The
        simulator draws them every step (the stream must not depend on which runs restart)
        and builds states from them only when some run does."""
        B, n = self.num_runs, self.state_dim
        if self.start == "periphery":
            return 2 * math.pi * torch.rand(B, generator=generator, dtype=self.dtype)
        return torch.randn(B, n, generator=generator, dtype=self.dtype)

    def starts_from(self, draws: torch.Tensor) -> torch.Tensor:
        """`(B, n)` trial starts from :meth:`draw_starts`' numbers."""
        B, n = self.num_runs, self.state_dim
        if self.start in ("zero", "fixed"):
            x0 = torch.zeros(n, dtype=self.dtype) if self.start == "zero" else self.x0
            return x0.expand(B, n).clone()
        if self.start == "periphery":
            x = torch.zeros(B, n, dtype=self.dtype)
            x[:, 0] = self.start_radius * torch.cos(draws)
            x[:, 2] = self.start_radius * torch.sin(draws)
            return x
        return self.start_radius * draws / draws.norm(dim=-1, keepdim=True)

    def stage_cost(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x'Qx + u'Ru``: x `(B, n)`, u `(B, m)` -> `(B,)`."""
        xQx = (x[..., None, :] @ self.Q @ x[..., :, None])[..., 0, 0]
        uRu = (u[..., None, :] @ self.R @ u[..., :, None])[..., 0, 0]
        return xQx + uRu
