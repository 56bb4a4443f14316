"""Closed-loop simulation of one controller on a batch of runs, with checkpoints.

Common random numbers: the plant's noise, the cost noise and the trial starts come from one
generator seeded by the experiment seed and are drawn in the same order whatever the
controller does, so every controller in a comparison meets identical ("frozen") noise. The
controller's own sampling has its own generator, a different stream for every controller
(:mod:`bcr_torch.running.streams`).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

import torch

from bcr_torch.control.metrics import GainCost
from bcr_torch.controllers.base import Controller, feedback
from bcr_torch.errors import InputError, Interrupted
from bcr_torch.running import loop_kernel
from bcr_torch.running.compiled_step import CompiledStep
from bcr_torch.running.progress import progress_bar
from bcr_torch.running.runtime import flush_denormal, intra_op_threads
from bcr_torch.running.streams import (  # noqa: F401 - the offsets' old home re-exports them
    CONTROLLER_ROLE,
    LARGEST_SEED,
    PLANT_STREAM,
    PRIMING_STREAM,
    TASK_STREAM,
    stream_generator,
)
from bcr_torch.storage.checkpoint import CheckpointStore
from bcr_torch.storage.trace import Trace
from bcr_torch.systems.tasks import LQTask

# The offsets of the common random streams (PLANT_STREAM: plant noise and starts,
# PRIMING_STREAM: the priming data, TASK_STREAM: the task's plants and costs) live in
# bcr_torch.running.streams with the controllers' own streams (a hash of the seed, the
# controller's label and "controller"); they are imported here for the modules that take
# them from this one.


@contextlib.contextmanager
def _deferred_interrupt():
    """Turn Ctrl-C (SIGINT) and SIGTERM into a flag checked between steps, so a checkpoint
    never holds half a step.

    Yields a one-element list that becomes ``[signum]`` once a signal came. A SIGINT that the
    process inherited as ignored (a shell's background job) stays ignored, as in every other
    command. Outside the main thread (where signals cannot be caught) the flag never flips.
    """
    flag = [False]
    with flush_denormal():  # subnormal arithmetic is slow; the caller's setting comes back
        yield from _signals(flag)


def _signals(flag):
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):
        flag[0] = signum

    watched = [signal.SIGTERM]
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        watched.append(signal.SIGINT)
    previous = {signum: signal.signal(signum, handler) for signum in watched}
    try:
        yield flag
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


def _interrupted_by(signum: int) -> str:
    return "interrupted" if signum == signal.SIGINT else \
        f"stopped by {signal.Signals(signum).name}"


def simulate(task: LQTask, controller: Controller, steps: int, seed: int,
             checkpoint_path: str | None = None, checkpoint_every: int = 500,
             progress=None, expected_cost: bool = True, threads: int | None = 1,
             kernel: str | None = None, *, stream: str | None = None) -> Trace:
    """Run ``controller`` on ``task`` for ``steps`` steps (after ``task.prime_steps`` steps of
    priming, see :func:`prime`).

    Args:
        task: the plant, cost and trial structure for B runs.
        controller: any :class:`Controller`.
        steps: number of time steps T after priming.
        seed: the experiment seed; plant noise and starts use ``seed + PLANT_STREAM`` (the
            same for every controller), the controller ``stream_generator(seed, stream,
            "controller")`` (:mod:`bcr_torch.running.streams`), and a stochastic filter a
            seed drawn from that generator when the controller starts.
        checkpoint_path: a folder (:class:`~bcr_torch.storage.checkpoint.CheckpointStore`); if
            given, the state is saved there every ``checkpoint_every`` steps and on Ctrl-C (only
            the records since the last save are added, so a save does not grow with the run);
            if it holds a checkpoint the run resumes from the newest good one and ends with
            the same numbers as an uninterrupted run.
        progress: a callable ``progress(steps_done)`` (e.g. a tqdm ``update``), True for a
            tqdm bar, False for none; None (default) shows a bar when running interactively
            (a terminal or a notebook).
        expected_cost: record J(L_t) per step (linear plants; a Lyapunov solve for every run
            whose gain changed); False leaves ``trace.expected_cost`` NaN.
        threads: torch intra-op threads while simulating (the caller's count is restored);
            one is fastest for these small matrices. None leaves the count as it is.
        kernel: the compiled closed-loop step, ``"auto"`` (where it applies: ``bcr`` at a
            fixed temperature and ``ce`` with a Kalman posterior on a linear plant, the
            Kalman and Riccati kernels in use, see :mod:`bcr_torch.running.compiled_step`),
            ``"cpp"`` (the same, raising if it applies but cannot be built) or ``"torch"``
            (the controller's Python path every step); None takes the process default
            (``BCR_LOOP_BACKEND``). The two agree to round-off.
        stream: the name the controller's own random stream is derived from; None (default)
            is ``controller.key``. Two controllers of one comparison that share a key (two
            parameterised variants, e.g. ``ce-explore(sigma0=0.3)`` beside
            ``ce-explore(sigma0=1)``) are told apart by passing their labels here;
            :func:`~bcr_torch.running.experiment.run_experiment` passes the config's name of
            the controller (its entry in ``controllers``).

    Returns:
        The :class:`Trace`. A run whose state diverges (non-finite or beyond
        ``task.divergence_bound``) is flagged in ``trace.diverged``, stops learning and is
        held at the origin; the other runs are untouched.
    """
    steps = _check_steps(steps, checkpoint_every)
    _check_arguments(task, controller, seed)
    loop_kernel.KERNEL.choice(kernel)  # a bad choice raises here, whatever the controller
    with intra_op_threads(threads), _progress_bar(progress, steps) as report:
        return _simulate(task, controller, steps, seed, checkpoint_path, checkpoint_every,
                         report, expected_cost, kernel, stream)


def _check_arguments(task, controller, seed) -> None:
    """The task, the controller (an instance, not its class) and the seed (the CLI's range),
    each named when wrong."""
    if not isinstance(task, LQTask):
        raise InputError(f"task: expected an LQTask, got {type(task).__name__}")
    if getattr(task.plant, "C", None) is not None:
        raise InputError("task: its plant is output feedback (it has C): its controllers see "
                         "y = C x + v, not x; run it with bcr_torch.running.output_feedback."
                         "simulate_output_feedback")
    if isinstance(controller, type):
        raise InputError(f"controller: expected a Controller instance, got the class "
                         f"{controller.__name__} (call it: {controller.__name__}(...))")
    if not isinstance(controller, Controller):
        raise InputError(f"controller: expected a Controller, got {type(controller).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= LARGEST_SEED:
        raise InputError(f"seed: expected an int in [0, {LARGEST_SEED}] (the random streams "
                         f"add offsets to it), got {seed!r}")


def _simulate(task, controller, steps, seed, checkpoint_path, checkpoint_every, progress,
              expected_cost, kernel, stream) -> Trace:
    plant_gen = torch.Generator().manual_seed(seed + PLANT_STREAM)
    ctrl_gen = controller_generator(seed, controller, stream)
    controller.start(task, ctrl_gen)
    trace = Trace.empty(steps, task)
    optimal = _reference_gain(task)
    x = task.initial_states(plant_gen)
    start = 0
    store = CheckpointStore(checkpoint_path, Trace.STEP_FIELDS) if checkpoint_path else None
    expected = _ExpectedCost(task) if task.is_linear and expected_cost else None
    state = store.load(trace.as_dict()) if store is not None else None
    resume = state is not None
    if resume:
        try:
            start, x = state["t"], state["x"]
            plant_gen.set_state(state["plant_generator"])
            controller.load_state_dict(state["controller"])
            for key in Trace.RUN_FIELDS:
                setattr(trace, key, state["runs"][key].clone())
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise InputError(f"checkpoint in {checkpoint_path} does not fit this run "
                             f"({type(error).__name__}: {error}); delete it to start over"
                             ) from None
        if progress:
            progress(start)

    def save(t):
        if store is not None:
            runs = {key: getattr(trace, key) for key in Trace.RUN_FIELDS}
            store.save(t, {"x": x, "plant_generator": plant_gen.get_state(),
                           "controller": controller.state_dict(), "runs": runs},
                       trace.as_dict())

    compiled = CompiledStep.build(task, controller, optimal, kernel)
    with _deferred_interrupt() as interrupted:
        if not resume and task.prime_steps:
            x, lost = prime(task, controller, x, seed)
            trace.diverged |= lost
            x = torch.where(lost[:, None], 0.0, x)
            if interrupted[0]:  # Ctrl-C while priming: keep what priming taught
                save(0)
                raise Interrupted(f"{_interrupted_by(interrupted[0])} after priming" + (
                    f"; state saved to {checkpoint_path}" if checkpoint_path else ""),
                    interrupted[0])
        # Whether some run has diverged: until one does (the usual case) the masks below are
        # all True and their ops are skipped; the numbers are the same either way.
        lost_any = bool(trace.diverged.any())
        plant = task.plant
        switch = task.switch_step if task.switch_plant is not None else None
        for t in range(start, steps):
            if switch is not None and t == max(switch, start):  # the plant changes (or had)
                now = task.after_switch()
                plant, optimal = now.plant, _reference_gain(now)
                expected = _ExpectedCost(now) if expected is not None else None
                controller.plant_switched(now)
            # The compiled step, while no run is lost; a step it hands back runs below.
            done = (compiled(x, plant_gen, trace, t) if compiled is not None and not lost_any
                    else None)
            if done is not None:  # it wrote the step's records but the failed solves
                gain, x_next, norm, fresh = done
                all_fine, live = True, None
                trace.failed_solves[t] = controller.failed_solves.sum()
            else:
                gain, x_next, norm, all_fine, live = _reference_step(
                    task, plant, controller, trace, t, optimal, x, plant_gen, lost_any)
                # Fresh starts are drawn every step, used or not, so that the random stream
                # does not depend on which runs end a trial early.
                fresh = task.draw_starts(plant_gen)
            if expected is not None:
                value = expected(gain)
                if lost_any:
                    value = torch.where(live, value, torch.nan)
                trace.expected_cost[t] = torch.where(torch.isfinite(value), value, torch.nan)
            # States are built from the fresh starts only when some run restarts.
            if (t + 1) % task.trial_length == 0:
                x = task.starts_from(fresh)
            else:
                restart = norm > task.reset_bound
                x = (torch.where(restart[:, None], task.starts_from(fresh), x_next)
                     if bool(restart.any()) else x_next)
            lost_any = lost_any or not all_fine
            if lost_any:
                x = torch.where(trace.diverged[:, None], 0.0, x)
            if progress:
                progress(1)
            if interrupted[0]:
                save(t + 1)
                raise Interrupted(f"{_interrupted_by(interrupted[0])} after step {t + 1} of "
                                  f"{steps}" + (f"; state saved to {checkpoint_path}"
                                                if checkpoint_path else ""), interrupted[0])
            if checkpoint_path and (t + 1) % checkpoint_every == 0 and t + 1 < steps:
                save(t + 1)
    trace.new_models = controller.new_models.clone()
    diagnostics = controller.filter_diagnostics()
    if diagnostics is not None:
        trace.resamples = diagnostics["resamples"].clone()
    return trace


def _reference_step(task, plant, controller, trace, t, optimal, x, plant_gen, lost_any):
    """One step through the controller's Python path (act, plant step, observe, records).

    Returns ``(gain (B, m, n), x_next (B, n), norm (B,), all_fine, live)``: ``all_fine``
    whether every run stayed within the divergence bound; ``live`` `(B,)` the runs not
    diverged before this step (only meaningful when ``lost_any``).
    """
    B = task.num_runs
    live = None
    u, gain = controller.act(x)
    noise = plant.sample_noise((B,), plant_gen)
    cost_noise = torch.randn(B, generator=plant_gen, dtype=task.dtype)
    if lost_any:
        live = ~trace.diverged
        u = torch.where(live[:, None], u, 0.0)
    x_next = plant.step(x, u, noise)
    cost = task.stage_cost(x, u)
    norm = torch.linalg.vector_norm(x_next, dim=-1)
    # False for a NaN or infinite norm, i.e. exactly where x_next is not finite (or so large
    # that its norm overflows) or beyond the bound.
    fine = norm < task.divergence_bound
    all_fine = bool(fine.all())
    alive = live & fine if lost_any else fine
    controller.observe(x, u, x_next, cost + task.cost_noise_std * cost_noise, alive)
    if not all_fine:
        trace.diverged |= ~fine
    _record(trace, t, gain, optimal, cost, x, controller, all_live=not lost_any and all_fine)
    if lost_any or not all_fine:
        if not lost_any:
            live = torch.ones(B, dtype=torch.bool)
        trace.max_state_norm = torch.where(
            live, torch.maximum(trace.max_state_norm, norm.nan_to_num(nan=torch.inf)),
            trace.max_state_norm)
    else:  # every norm is finite (below the bound)
        trace.max_state_norm = torch.maximum(trace.max_state_norm, norm)
    return gain, x_next, norm, all_fine, live


@contextlib.contextmanager
def _progress_bar(progress, steps: int):
    """The ``progress`` argument of :func:`simulate` as a callable (or None)."""
    if progress is None:
        progress = sys.stderr.isatty() or "ipykernel" in sys.modules
    if callable(progress) or not progress:
        yield progress or None
        return
    bar = progress_bar(steps, notebook=True)
    try:
        yield bar.update
    finally:
        bar.close()


def controller_generator(seed: int, controller: Controller,
                         stream: str | None = None) -> torch.Generator:
    """The controller's own generator for experiment seed ``seed``:
    ``stream_generator(seed, stream or controller.key, "controller")``."""
    if stream is not None and not isinstance(stream, str):
        raise InputError(f"stream must be a string or None, got {stream!r}")
    return stream_generator(seed, controller.key if stream is None else stream, CONTROLLER_ROLE)


def _check_steps(steps, checkpoint_every) -> int:
    for name, value, low in (("steps", steps, 0), ("checkpoint_every", checkpoint_every, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise InputError(f"{name} must be an integer >= {low}, got {value!r}")
    return steps


def prime(task: LQTask, controller: Controller, x: torch.Tensor,
          seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Drive the plant for ``task.prime_steps`` steps with a known stabilizing controller and
    let ``controller`` learn from every transition (:meth:`Controller.prime`).

    The priming input is ``u = -K x + prime_excitation * e``, K the LQR gain of the true plant
    for the cost ``(prime_cost_scale * I, I)`` (:meth:`LQTask.priming_gain`); its noise comes
    from its own stream (``seed + PRIMING_STREAM``), so the data are identical for every
    controller and priming changes no random number that follows it. Runs whose priming
    gain cannot be computed are not learned from.

    Args:
        x: `(B, n)` the start states.

    Returns:
        ``(x, lost)``: the state after priming `(B, n)` (zero with ``task.prime_reset``) and
        `(B,)` bool, runs whose state diverged while priming (flagged as diverged by
        :func:`simulate`).
    """
    gen = torch.Generator().manual_seed(seed + PRIMING_STREAM)
    gain, gain_ok = task.priming_gain()
    B, m = task.num_runs, task.control_dim
    lost = torch.zeros(B, dtype=torch.bool)
    for _ in range(task.prime_steps):
        excitation = torch.randn(B, m, generator=gen, dtype=task.dtype)
        noise = task.plant.sample_noise((B,), gen)
        cost_noise = torch.randn(B, generator=gen, dtype=task.dtype)
        u = feedback(gain, x) + task.prime_excitation * excitation
        x_next = task.plant.step(x, u, noise)
        fine = torch.isfinite(x_next).all(-1) & (x_next.norm(dim=-1) < task.divergence_bound)
        cost = task.stage_cost(x, u) + task.cost_noise_std * cost_noise
        controller.prime(x, u, x_next, cost, ~lost & fine & gain_ok)
        lost |= ~fine
        x = torch.where(lost[:, None], 0.0, x_next)
    if task.prime_reset:
        x = torch.zeros_like(x)
    return x, lost


class _ExpectedCost:
    """J(L_t) of the true plant per run, recomputed only for the runs whose gain changed since
    the last call (a lazy controller or the oracle keeps its gain for many steps)."""

    def __init__(self, task: LQTask):
        B, n, m = task.num_runs, task.state_dim, task.control_dim
        plant = task.plant
        self.cost = GainCost(plant.F, plant.G, task.Q, task.R, plant.noise_cov, B)
        self.gain = torch.full((B, m, n), torch.nan, dtype=task.dtype)
        self.value = torch.full((B,), torch.nan, dtype=task.dtype)

    def __call__(self, gain: torch.Tensor) -> torch.Tensor:
        changed = (gain != self.gain).any(-1).any(-1)
        if bool(changed.all()):  # BCR: a new gain every step; no gathers and scatters
            self.value = self.cost(gain)
            self.gain = gain.clone()
        elif bool(changed.any()):
            i = changed.nonzero()[:, 0]
            self.value[i] = self.cost(gain[i], i)
            self.gain[i] = gain[i]
        return self.value.clone()


def _reference_gain(task) -> torch.Tensor:
    """L* of the true plants, NaN in the runs whose DARE failed: their gain error is then NaN,
    never a distance to a gain that is not the optimum."""
    solution = task.optimal
    if bool(solution.ok.all()):
        return solution.K
    return torch.where(solution.ok[..., None, None], solution.K, torch.nan)


def _record(trace: Trace, t: int, gain, optimal, cost, x, controller, all_live: bool) -> None:
    """Write step t's records for the runs not diverged (up to and including this step;
    ``all_live``: none has).

    No boolean indexing (a data-dependent copy and a sync per use): when every run is live
    (the usual case) the statistics are plain reductions, else masked sums.
    """
    err = (gain - optimal).abs().mean((-2, -1))
    trace.gain_first[t] = gain[:, 0, 0]
    if all_live:
        trace.gain_error[t] = err
        trace.cost[t] = cost
        if gain.shape[0] > 1:
            trace.gain_var[t], trace.gain_mean[t] = torch.var_mean(gain, 0)
        else:
            trace.gain_mean[t], trace.gain_var[t] = gain[0], torch.nan
    else:
        live = ~trace.diverged
        trace.gain_error[t] = torch.where(live, err, torch.nan)
        trace.cost[t] = torch.where(live, cost, torch.nan)
        count = live.sum().to(gain.dtype)
        keep = live[:, None, None]
        mean = torch.where(keep, gain, 0.0).sum(0) / count  # NaN when no run is live
        spread = torch.where(keep, (gain - mean).square(), 0.0).sum(0)
        trace.gain_mean[t] = mean
        trace.gain_var[t] = torch.where(count > 1, spread / (count - 1), torch.nan)
    trace.states[t] = x[: trace.states.shape[1]]
    params = controller.parameter_trace()
    if params is not None:
        trace.param_mean[t], trace.param_std[t] = params
    diagnostics = controller.filter_diagnostics()
    if diagnostics is not None:
        trace.ess[t] = diagnostics["ess"]
    trace.failed_solves[t] = controller.failed_solves.sum()
