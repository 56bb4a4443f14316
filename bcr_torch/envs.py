"""A Gymnasium environment on the library's tasks, so an RL agent is scored on the same plants,
costs and noise as the library's controllers.

:class:`LQEnv` is one run of a task (an :class:`~bcr_torch.systems.tasks.LQTask` of any linear or
nonlinear plant type): ``reset(seed=s)`` draws the start and ``step(u)`` the noise exactly as
:func:`~bcr_torch.running.simulate.simulate` with seed ``s`` draws them for that run, so the
cost of a policy here is paired with the library's traces on the same seed (common random numbers).
Gymnasium is an optional dependency (``pip install 'bcr-torch[gym]'``).

Importing this module registers every named system of the suite's catalogue with Gymnasium,
as Gymnasium's own packages do: ``gymnasium.make("bcr/Laplacian-v0")`` after ``import
bcr_torch.envs``, or ``gymnasium.make("bcr_torch.envs:bcr/Laplacian-v0")`` without it
(:data:`ENV_IDS` lists them; ``max_steps``, ``action_bound``, ``run`` and config
``overrides`` pass through ``make``).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from bcr_torch.errors import ConfigError, InputError
from bcr_torch.running.simulate import PLANT_STREAM
from bcr_torch.running.streams import LARGEST_SEED
from bcr_torch.systems.tasks import LQTask

try:
    import gymnasium
    from gymnasium import spaces
except ImportError as error:  # pragma: no cover - exercised only without the extra
    raise ImportError("bcr_torch.envs needs Gymnasium: "
                      "pip install 'bcr-torch[gym]'") from error

__all__ = ["ENV_IDS", "LQEnv", "make_system_env", "register_envs"]


class LQEnv(gymnasium.Env):
    """Run ``run`` of ``task`` as a Gymnasium environment.

    Observation: the state x `(n,)` float64. Action: the input u `(m,)` float64, unbounded as
    for the library's controllers, or in ``[-action_bound, action_bound]`` per entry (an
    action outside is clipped to the box before it acts, as a saturating actuator; then the
    pairing with the library's unbounded controllers holds only while no action is clipped).
    Reward: minus the stage cost ``x'Qx + u'Ru``.
    ``terminated`` when the state leaves ``task.divergence_bound`` (the library flags such a run
    as diverged); ``truncated`` after ``max_steps`` steps. Trials of ``task.trial_length`` steps
    and restarts beyond ``task.reset_bound`` happen inside the episode, as in the simulator.
    ``info`` has ``cost`` (the stage cost), ``t`` and, for linear plants, ``J_star``.

    Args:
        task: the task; its priming phase is not offered (``task.prime_steps`` must be 0: the
            primed protocol's data belong to the library's learners).
        max_steps: episode length (the experiment's ``steps``).
        run: which run of the task's batch (its plant, for random plants, and its noise).
        action_bound: None (unbounded) or a positive number, the box's half-width.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: LQTask, max_steps: int, run: int = 0,
                 action_bound: float | None = None):
        if not isinstance(task, LQTask):
            raise InputError(f"task must be an LQTask, got {type(task).__name__}")
        if task.prime_steps:
            raise InputError("LQEnv starts at the first step: the task must have prime_steps = "
                             f"0 (got {task.prime_steps}; e.g. --set task.prime_steps=0)")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise InputError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        if isinstance(run, bool) or not isinstance(run, int) or not 0 <= run < task.num_runs:
            raise InputError(f"run must be an integer in [0, {task.num_runs}), got {run!r}")
        if action_bound is not None and not (
                isinstance(action_bound, (int, float)) and not isinstance(action_bound, bool)
                and math.isfinite(action_bound) and action_bound > 0):
            raise InputError(f"action_bound: expected None or a positive number, got "
                             f"{action_bound!r}")
        self.task, self.max_steps, self.run = task, max_steps, run
        self.action_bound = None if action_bound is None else float(action_bound)
        n, m = task.state_dim, task.control_dim
        bound = math.inf if action_bound is None else float(action_bound)
        self.observation_space = spaces.Box(-np.inf, np.inf, (n,), np.float64)
        self.action_space = spaces.Box(-bound, bound, (m,), np.float64)
        self.J_star = float(task.optimal_cost[run]) if task.is_linear else None
        self._generator: torch.Generator | None = None
        self._x_all: torch.Tensor | None = None
        self._t = 0
        self._ended = False  # terminated or truncated: the next step needs a reset

    @property
    def optimal_gain(self) -> np.ndarray:
        """K* `(m, n)` of this run's true plant (linear plants): the oracle's ``u = -K* x``."""
        if not self.task.is_linear:
            raise InputError("optimal_gain needs a linear plant")
        K = self.task.optimal.K
        return (K if K.dim() == 2 else K[self.run]).numpy().copy()

    @classmethod
    def from_config(cls, name_or_path: str, overrides=(), run: int = 0,
                    action_bound: float | None = None) -> LQEnv:
        """The environment of an experiment config (a name of ``bcr list`` or a .toml path)
        with ``key=value`` overrides as ``--set`` takes them; episodes of the config's steps."""
        from bcr_torch.controllers.registry import KINDS
        from bcr_torch.running.config import load_config
        from bcr_torch.running.experiment import build_task

        cfg = load_config(name_or_path, overrides)
        if cfg.kind == "swingup":  # its task is a SwingUpTask: no LQ cost, no LQTask
            kinds = ", ".join(kind for kind in KINDS if kind != "swingup")
            raise ConfigError(f"{name_or_path!r} is an experiment of kind 'swingup' (episodes "
                              "from hanging, scored by success): not an LQ task, so not an "
                              f"LQEnv; LQEnv takes the kinds {kinds}")
        return cls(build_task(cfg), cfg.steps, run, action_bound)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)
                                 or not 0 <= seed <= LARGEST_SEED):
            raise InputError(f"seed: expected None or an int in [0, {LARGEST_SEED}] (the "
                             f"simulator's seeds), got {seed!r}")
        super().reset(seed=seed)
        if seed is not None:
            # The simulator's stream for this seed: the same starts and noise as its run.
            self._generator = torch.Generator().manual_seed(int(seed) + PLANT_STREAM)
        elif self._generator is None:
            self._generator = torch.Generator().manual_seed(
                int(self.np_random.integers(2**31)) + PLANT_STREAM)
        self._x_all = self.task.initial_states(self._generator)
        self._t = 0
        self._ended = False
        return self._observation(), {"t": 0, "J_star": self.J_star}

    def step(self, action):
        if self._x_all is None:
            raise InputError("call reset() before step()")
        if self._ended:  # as Gymnasium's order enforcing: an ended episode has no next state
            raise InputError("the episode has ended (terminated or truncated): call reset() "
                             "before step()")
        task, gen, r = self.task, self._generator, self.run
        u = self._action(action)
        B = task.num_runs
        U = torch.zeros(B, task.control_dim, dtype=task.dtype)
        U[r] = u
        # The simulator's draws, in its order, for every run: run r gets its own numbers.
        noise = task.plant.sample_noise((B,), gen)
        torch.randn(B, generator=gen, dtype=task.dtype)  # the cost noise the library draws
        x = self._x_all
        cost = float(task.stage_cost(x, U)[r])
        x_next = task.plant.step(x, U, noise)
        norm = float(torch.linalg.vector_norm(x_next[r]))
        terminated = not norm < task.divergence_bound
        fresh = task.draw_starts(gen)
        self._t += 1
        truncated = self._t >= self.max_steps and not terminated
        self._ended = terminated or truncated
        # A trial's restart inside the episode; the step that ends the episode returns the
        # state it reached (an agent bootstraps from it), not a fresh start.
        if not self._ended and (self._t % task.trial_length == 0 or norm > task.reset_bound):
            x_next = torch.where(torch.arange(B)[:, None] == r, task.starts_from(fresh), x_next)
        self._x_all = x_next
        info = {"cost": cost, "t": self._t, "J_star": self.J_star}
        reward = -cost if math.isfinite(cost) else -math.inf
        return self._observation(), reward, terminated, truncated, info

    def _action(self, action) -> torch.Tensor:
        """``action`` as the input u `(m,)`, or an error showing what came."""
        m = self.task.control_dim
        u = None
        if not isinstance(action, (str, bytes)):  # numpy would read "1.5" as a number
            try:
                u = torch.as_tensor(np.asarray(action, dtype=np.float64)).reshape(-1)
            except (TypeError, ValueError):  # not numbers, or ragged rows
                pass
        if u is None or u.shape != (m,) or not bool(torch.isfinite(u).all()):
            text = repr(action)
            raise InputError(f"action must be {m} finite numbers, got "
                             f"{text[:80] + ('...' if len(text) > 80 else '')}")
        if self.action_bound is not None:
            u = u.clamp(-self.action_bound, self.action_bound)
        return u

    def _observation(self) -> np.ndarray:
        return self._x_all[self.run].numpy().astype(np.float64, copy=True)


def _env_id(system: str) -> str:
    """``laplacian`` -> ``bcr/Laplacian-v0``, ``point-mass`` -> ``bcr/PointMass-v0``."""
    words = {"uav": "UAV"}
    name = "".join(words.get(part, part[:1].upper() + part[1:]) for part in system.split("-"))
    return f"bcr/{name}-v0"


def make_system_env(system: str, max_steps: int = 1000, run: int = 0,
                    action_bound: float | None = None, overrides=(),
                    render_mode: str | None = None) -> LQEnv:
    """The named system ``system`` of the catalogue (its plant, cost and task tables, as the
    suite runs it) as an :class:`LQEnv` of ``max_steps`` steps, one run, unprimed; further
    config ``overrides`` as ``--set`` takes them (e.g. ``["seed=3"]`` picks the task seed of
    a system with random plants). Gymnasium's ``make`` calls this."""
    from bcr_torch.running.config import config_from_data
    from bcr_torch.running.experiment import build_task
    from bcr_torch.systems.catalogue import get_system

    entry = get_system(system)
    if render_mode is not None:
        raise InputError(f"render_mode: these environments draw nothing (None), got "
                         f"{render_mode!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise InputError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    data = {"name": _env_id(system), "description": entry.description, "kind": "indirect",
            "plant": dict(entry.plant), "cost": dict(entry.cost),
            "task": {**entry.task, "prime_steps": 0}, "controllers": ["oracle"]}
    cfg = config_from_data(data, [f"runs={run + 1}", f"steps={max_steps}", "window=1",
                                  *overrides])
    return LQEnv(build_task(cfg), max_steps, run, action_bound)


def _system_names() -> tuple[str, ...]:
    """The state-feedback systems (an output-feedback one would hand its state to the
    agent: LQEnv observes x)."""
    from bcr_torch.systems.catalogue import SYSTEMS, output_feedback_systems

    return tuple(name for name in SYSTEMS if name not in output_feedback_systems())


# id -> system name, for every named system (registered with Gymnasium at import).
ENV_IDS: dict[str, str] = {_env_id(name): name for name in _system_names()}


def register_envs() -> None:
    """Register :data:`ENV_IDS` with Gymnasium (idempotent: an id already there is kept)."""
    registry = gymnasium.envs.registration.registry
    for env_id, system in ENV_IDS.items():
        if env_id not in registry:
            gymnasium.register(env_id, entry_point=make_system_env,
                               kwargs={"system": system})


register_envs()
