"""Model-predictive control on sampled models: MPPI planning against the true parameters, the
posterior's point estimate, one posterior sample, or the expected cost over several draws.

The planner is pytorch-mppi's ``MPPI_Batched`` (a maintained library): it batches the runs
into one dynamics call per horizon step, clips the inputs to the plant's limit and warm-starts
each plan from the last. Planning against S models at once (``bayes-mpc``) folds the models
into the planner's state: a state `(S * n)` holds one copy of the plant state per model, each
stepped under its own parameters, and the stage cost is their mean, so every candidate input
sequence is scored by its expected cost over the draws. The library draws its perturbations
from torch's global generator; each call runs inside ``torch.random.fork_rng`` seeded from
the controller's own generator, so plans are reproducible, common to a resume, and the
caller's global random state is left as it was.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch

from bcr_torch.controllers.base import PosteriorController
from bcr_torch.controllers.indirect import LazySchedule, precision_logdet
from bcr_torch.controllers.nonlinear import parameter_model
from bcr_torch.controllers.posterior import PosteriorSpec
from bcr_torch.errors import InputError

__all__ = ["MPC_MODES", "MPPISettings", "SampledModelMPC"]

MPC_MODES = ("oracle", "ce", "bcr", "ts", "bayes-mpc")


@dataclass(frozen=True)
class MPPISettings:
    """The planner's settings: one set for every controller of a comparison.

    Attributes:
        samples: K candidate input sequences per run and step.
        horizon_s: seconds planned ahead (``round(horizon_s / dt)`` steps of the task).
        mppi_lambda: the MPPI temperature (smaller: the plan follows the best candidates).
        noise_fraction: std of the input perturbations, as a fraction of ``u_max``.
        draws: posterior draws a ``bayes-mpc`` plan averages its cost over.
    """

    samples: int = 128
    horizon_s: float = 1.5
    mppi_lambda: float = 0.1
    noise_fraction: float = 2.0 / 3.0
    draws: int = 8

    def __post_init__(self):
        for name in ("samples", "draws"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"mpc.{name} must be an integer >= 1, got {value!r}")
        for name in ("horizon_s", "mppi_lambda", "noise_fraction"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                    not 0 < value < float("inf"):
                raise InputError(f"mpc.{name} must be a finite number > 0, got {value!r}")


class SampledModelMPC(PosteriorController):
    """MPPI against a model of the plant; the model comes from ``mode``:

    - ``oracle``: the true parameters;
    - ``ce``: ``exp`` of the posterior mean of ``log theta`` (theta's posterior median);
    - ``bcr``: one posterior draw per run and step (the Bayesian control rule), its spread
      scaled by ``temperature`` as for the linear sampling controllers;
    - ``ts``: one posterior draw per run, renewed on the lazy schedule
      (:class:`~bcr_torch.controllers.indirect.LazySchedule`: when the posterior's precision
      determinant has doubled, or after ``max_period`` steps), as the linear ``ts``;
    - ``bayes-mpc``: ``settings.draws`` posterior draws per run and step, the plan minimising
      the mean cost over them.

    Args:
        mode: one of :data:`MPC_MODES`.
        posterior: backend, prior over ``log theta`` and drift; unused by the oracle.
        settings: the planner's :class:`MPPISettings`.
        temperature: T >= 0 for the draws of ``bcr`` and ``ts`` (1: the posterior).
        max_period: ``ts``: the longest a draw is kept, in steps.
    """

    def __init__(self, mode: str, posterior: PosteriorSpec | None = None,
                 settings: MPPISettings | None = None, temperature: float = 1.0,
                 max_period: int = 100):
        if mode not in MPC_MODES:
            raise InputError(f"mode must be one of {', '.join(MPC_MODES)}, got {mode!r}")
        if mode != "oracle" and posterior is None:
            raise InputError(f"mode {mode!r} needs a posterior")
        if isinstance(temperature, bool) or not isinstance(temperature, (int, float)) or \
                not 0 <= temperature < float("inf"):
            raise InputError(f"temperature must be a finite number >= 0, got {temperature!r}")
        self.key = mode
        self.mode = mode
        self.posterior = posterior
        self.settings = settings or MPPISettings()
        self.temperature = float(temperature)
        self.schedule = LazySchedule(max_period) if mode == "ts" else None

    @property
    def models(self) -> int:
        """S, the models each plan is scored against."""
        return self.settings.draws if self.mode == "bayes-mpc" else 1

    @property
    def horizon_steps(self) -> int:
        """The planning horizon in steps of the task's ``dt`` (at least one)."""
        return max(1, round(self.settings.horizon_s / self.task.dt))

    def _start(self):
        from pytorch_mppi.mppi import MPPI_Batched  # imported where MPC is used

        task, plant, settings = self.task, self.task.plant, self.settings
        n, m, S, K = plant.state_dim, plant.control_dim, self.models, settings.samples
        self.filter = None
        if self.mode != "oracle":
            self.filter = self.posterior.build(parameter_model(plant), task.num_runs,
                                               task.dtype, self.generator)
        self._plan_theta = None  # (B * K, S, p): the models of the current plan
        self._kept = None  # ts: each run's current draw (B, 1, p)
        if self.schedule is not None:
            self.schedule.start(task.num_runs, task.dtype)
        limit = torch.full((m,), float(plant.u_max), dtype=task.dtype)

        def dynamics(state, u):  # state (B K, S n), u (B K, m), already within the limit
            x = state.reshape(-1, S, n)
            nxt = plant.dynamics(x, u.unsqueeze(-2), self._plan_theta)
            return nxt.reshape(-1, S * n)

        def running_cost(state, u):
            return task.cost(state.reshape(-1, S, n), u.unsqueeze(-2)).mean(-1)

        sigma = (settings.noise_fraction * plant.u_max) ** 2 * torch.eye(m, dtype=task.dtype)
        with self._planner_random_state():
            self.planner = MPPI_Batched(dynamics, running_cost, S * n, sigma,
                                        num_envs=task.num_runs, num_samples=K,
                                        horizon=self.horizon_steps,
                                        lambda_=settings.mppi_lambda, u_min=-limit,
                                        u_max=limit)

    @contextlib.contextmanager
    def _planner_random_state(self):
        """A scope in which torch's global generator is seeded from this controller's own
        stream; the caller's global state comes back when it ends."""
        seed = int(torch.randint(0, 2**62, (), generator=self.generator))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            yield

    def _models(self) -> torch.Tensor:
        """`(B, S, p)` the parameters to plan against this step."""
        plant = self.task.plant
        if self.mode == "oracle":
            return plant.theta.unsqueeze(1)
        if self.mode == "ce":
            return torch.exp(self.filter.mean).unsqueeze(1)
        if self.mode in ("bcr", "ts"):
            draw = torch.exp(self.filter.sample(self.generator, temperature=self.temperature))
            if self.mode == "bcr":
                return draw.unsqueeze(1)
            # ts: every run draws (one random stream whatever is due); the due ones take it.
            logdet = precision_logdet(self.filter.covariance)
            due = self.schedule.due(logdet)
            self._kept = draw.unsqueeze(1) if self._kept is None else torch.where(
                due[:, None, None], draw.unsqueeze(1), self._kept)
            self.schedule.renewed(due, logdet)
            self.schedule.tick()
            self._renewed = due
            return self._kept
        draws = self.filter.sample(self.generator, (self.models,))  # (S, B, p)
        return torch.exp(draws).transpose(0, 1)

    def act(self, x):
        theta = self._models()
        if self.mode == "ts":
            self.new_models += self._renewed.long()
        elif self.mode != "oracle":
            self.new_models += 1
        K = self.settings.samples
        self._plan_theta = theta.repeat_interleave(K, dim=0)  # row r: run r // K
        with self._planner_random_state():
            u = self.planner.command(x.repeat(1, self.models))
        return self.task.plant.clip(u), self.gain

    def observe(self, x, u, x_next, cost, alive):
        if self.filter is not None:
            self._learn(x_next, torch.cat([x, u], dim=-1), alive)

    def _extra_state(self):
        extra = {**super()._extra_state(), "plan": self.planner.U.clone()}
        if self.schedule is not None:
            extra["schedule"] = self.schedule.state_dict()
            extra["kept"] = None if self._kept is None else self._kept.clone()
        return extra

    def _load_extra_state(self, state):
        super()._load_extra_state(state)
        self.planner.U = state["plan"].clone()
        if self.schedule is not None:
            self.schedule.load_state_dict(state["schedule"])
            self._kept = None if state["kept"] is None else state["kept"].clone()
