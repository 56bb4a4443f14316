"""The controller interface the simulator talks to.

A controller acts with a linear feedback ``u = -L x`` (plus, for policy iteration, exploration
noise) and learns from each transition. New controllers subclass :class:`Controller`; the
simulator needs nothing else from them.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch

from bcr_torch.systems.tasks import LQTask


class Controller(ABC):
    """One controller driving a batch of B independent runs.

    Lifecycle: ``start(task, generator)`` once, then per step ``act(x)`` and
    ``observe(x, u, x_next, cost, alive)``. ``generator`` is the controller's own random
    stream (posterior samples, exploration noise), separate from the plant's.

    Attributes:
        key: short name used in results (``ce``, ``bcr``, ``pi``, ``oracle``).
        failed_solves: `(B,)` int64, steps on which no stabilizing gain could be computed for
            the run (the previous gain was kept).
        new_models: `(B,)` int64, how often the run adopted a new model (a posterior sample
            or mean) and its gain; 0 for controllers that do not learn a model.
    """

    key: str = "controller"

    def start(self, task: LQTask, generator: torch.Generator) -> None:
        self.task = task
        self.generator = generator
        B, m, n = task.num_runs, task.control_dim, task.state_dim
        self.gain = torch.zeros(B, m, n, dtype=task.dtype)
        self.failed_solves = torch.zeros(B, dtype=torch.int64)
        self.new_models = torch.zeros(B, dtype=torch.int64)
        self._inputs_checked = False  # a new task: check the first update's inputs again
        self._start()

    def _start(self) -> None:  # noqa: B027 - optional hook
        """Set up per-run state (posterior, estimators) after ``start``."""

    def plant_switched(self, task: LQTask) -> None:  # noqa: B027 - optional hook
        """The true plant changed (a task's ``switch_step``): ``task`` is the task from now on.
        Only a controller that knows the truth (the oracle) uses it; learners are not told."""

    @abstractmethod
    def act(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x `(B, n)` -> (u `(B, m)`, executed gain L `(B, m, n)`)."""

    def observe(self, x: torch.Tensor, u: torch.Tensor, x_next: torch.Tensor,  # noqa: B027
                cost: torch.Tensor, alive: torch.Tensor) -> None:
        """Learn from a transition: x `(B, n)`, u `(B, m)`, x_next `(B, n)`, observed cost
        `(B,)`; ``alive`` `(B,)` bool is False for runs that must not learn this step."""

    def prime(self, x: torch.Tensor, u: torch.Tensor, x_next: torch.Tensor,
              cost: torch.Tensor, alive: torch.Tensor) -> None:
        """Learn from a priming transition (a known stabilizing controller acted, not this
        one); same arguments as :meth:`observe`, which it calls by default."""
        self.observe(x, u, x_next, cost, alive)

    def parameter_trace(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Posterior mean and std of the first parameter, `(B,)` each, for the figures."""
        return None

    def filter_diagnostics(self) -> dict[str, torch.Tensor] | None:
        """``{"ess": (B,), "resamples": (B,)}`` of a particle-filter posterior, else None."""
        return None

    # ----------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {"gain": self.gain.clone(), "failed_solves": self.failed_solves.clone(),
                "new_models": self.new_models.clone(), "generator": self.generator.get_state(),
                **self._extra_state()}

    def load_state_dict(self, state: dict) -> None:
        self.gain = state["gain"].clone()
        self.failed_solves = state["failed_solves"].clone()
        self.new_models = state["new_models"].clone()
        self.generator.set_state(state["generator"])
        self._load_extra_state(state)

    def _extra_state(self) -> dict:
        return {}

    def _load_extra_state(self, state: dict) -> None:  # noqa: B027 - optional hook
        pass


class PosteriorController(Controller):
    """A controller that learns through an ``inference`` filter held in ``self.filter``
    (None for one that does not learn): figures and checkpoints come from the filter."""

    filter = None
    _inputs_checked = False

    def _learn(self, observation: torch.Tensor, context: torch.Tensor,
               alive: torch.Tensor) -> None:
        """Update the filter with observation `(B, k)`, context `(B, c)` and mask ``alive``
        `(B,)`: the first call goes through the checked :meth:`~inference.Filter.update`
        (shapes, dtypes, finiteness), later ones through ``trusted_update`` since the
        simulator hands over the same kind of tensors every step. Failure stays per run: a
        run whose update is not finite is rejected and flagged in ``filter.ok``."""
        if self._inputs_checked:
            self.filter.trusted_update(observation, context, alive)
        else:
            self.filter.update(observation, context, mask=alive)
            self._inputs_checked = True

    def parameter_trace(self):
        if self.filter is None:
            return None
        return self.filter.mean[:, 0], self.filter.covariance[:, 0, 0].clamp_min(0).sqrt()

    def filter_diagnostics(self):
        if self.filter is None or not hasattr(self.filter, "resample_count"):
            return None
        return {"ess": self.filter.effective_sample_size, "resamples": self.filter.resample_count}

    def _extra_state(self):
        return {"filter": self.filter.state_dict()} if self.filter is not None else {}

    def _load_extra_state(self, state):
        if self.filter is not None:
            self.filter.load_state_dict(state["filter"])


def feedback(gain: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``u = -L x``: gain `(B, m, n)`, x `(B, n)` -> `(B, m)`."""
    return -(gain @ x[..., None])[..., 0]
