"""An LQ task: the true plant, the cost, the trial structure and the reference gain.

A task holds everything the simulator needs that does not depend on the controller, so every
controller in a comparison faces the very same task ("frozen" plants and noise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from bcr_torch.errors import InputError
from bcr_torch.plants import LinearGaussianPlant
from bcr_torch.riccati import DareSolution, solve_dare

START_KINDS = ("periphery", "sphere")


@dataclass
class LQTask:
    """A batch of LQ control problems.

    Attributes:
        plant: the true plant, batch `(B,)` or shared.
        Q: `(n, n)` or `(B, n, n)` state cost; R: `(m, m)` or `(B, m, m)` input cost.
        num_runs: B, the number of independent runs.
        trial_length: steps per trial; the state is reset to a fresh start after each trial.
        start: how trials start: ``"periphery"`` (planar point mass: positions on a circle of
            radius ``start_radius``, zero velocity) or ``"sphere"`` (uniform direction in R^n at
            radius ``start_radius``).
        start_radius: distance of the start from the origin (the target).
        cost_noise_std: std of the noise on the observed cost (the direct case's sigma).
        reset_bound: a trial whose state norm exceeds this ends early and the next one
            starts (an experimenter stopping a movement that went off the screen); the
            transition is still observed. Infinite by default.
        divergence_bound: a run whose state norm exceeds this is stopped and flagged.
    """

    plant: LinearGaussianPlant
    Q: torch.Tensor
    R: torch.Tensor
    num_runs: int
    trial_length: int
    start: str = "sphere"
    start_radius: float = 1.0
    cost_noise_std: float = 0.0
    divergence_bound: float = 1e6
    reset_bound: float = math.inf
    _optimal: DareSolution | None = field(default=None, repr=False)

    def __post_init__(self):
        if self.num_runs < 1:
            raise InputError(f"num_runs must be >= 1, got {self.num_runs}")
        if self.trial_length < 1:
            raise InputError(f"trial_length must be >= 1, got {self.trial_length}")
        if self.start not in START_KINDS:
            raise InputError(f"start must be one of {', '.join(START_KINDS)}, got {self.start!r}")
        if self.start == "periphery" and self.plant.state_dim != 4:
            raise InputError("start='periphery' needs the planar point mass state "
                             f"(x, vx, y, vy); got state_dim {self.plant.state_dim}")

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

    def initial_states(self, generator: torch.Generator) -> torch.Tensor:
        """`(B, n)` fresh trial starts drawn from ``generator``."""
        B, n = self.num_runs, self.state_dim
        if self.start == "periphery":
            angle = 2 * math.pi * torch.rand(B, generator=generator, dtype=self.dtype)
            x = torch.zeros(B, n, dtype=self.dtype)
            x[:, 0] = self.start_radius * torch.cos(angle)
            x[:, 2] = self.start_radius * torch.sin(angle)
            return x
        direction = torch.randn(B, n, generator=generator, dtype=self.dtype)
        return self.start_radius * direction / direction.norm(dim=-1, keepdim=True)

    def stage_cost(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x'Qx + u'Ru``: x `(B, n)`, u `(B, m)` -> `(B,)`."""
        xQx = (x[..., None, :] @ self.Q @ x[..., :, None])[..., 0, 0]
        uRu = (u[..., None, :] @ self.R @ u[..., :, None])[..., 0, 0]
        return xQx + uRu
