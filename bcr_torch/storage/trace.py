"""A controller's records over a run (:class:`Trace`) and their files: written atomically, read
back verified (every field present, the zip members' CRCs, the expected shapes), so a broken
file is reported and recomputed, never half-used."""

from __future__ import annotations

import dataclasses
import io
import typing
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from bcr_torch.storage.output import atomic_path

if typing.TYPE_CHECKING:
    from bcr_torch.systems.tasks import LQTask

__all__ = ["Trace", "TraceBroken", "load_trace", "save_trace", "write_npz"]


@dataclass
class Trace:
    """Per-step records of one controller, `(T, ...)` with T the number of steps after priming.

    Attributes:
        gain_error: `(T, B)` mean over gain entries of ``|L_t - L*|`` (NaN in a run whose
            reference L*, the true plant's DARE, failed).
        cost: `(T, B)` stage cost ``x'Qx + u'Ru`` (without observation noise).
        expected_cost: `(T, B)` J(L_t), the stationary average cost of the true plant under
            the executed gain (:func:`~bcr_torch.control.metrics.stationary_cost`); NaN where the
            closed loop is unstable, for nonlinear plants and after a run diverged.
        gain_first: `(T, B)` the executed gain's first entry ``L_t[0, 0]``.
        gain_mean, gain_var: `(T, m, n)` mean and variance of the executed gain over runs.
        states: `(T, k, n)` trajectories of the first k runs (for the figures).
        param_mean, param_std: `(T, B)` posterior mean and std of the first parameter
            (NaN for controllers without a posterior).
        failed_solves: `(T,)` cumulative count, over all runs, of steps without a stabilizing
            gain up to each step.
        diverged: `(B,)` bool, runs stopped because the state left ``divergence_bound``.
        max_state_norm: `(B,)` the largest ``|x_t|`` after priming.
        new_models: `(B,)` how often the controller adopted a new model (0 if it has none).
        ess: `(T, B)` the particle filter's effective sample size after each step's update
            (NaN for other backends and controllers without a filter).
        resamples: `(B,)` the particle filter's resampling events over the run, priming
            included (0 for other backends).
    """

    gain_error: torch.Tensor
    cost: torch.Tensor
    gain_first: torch.Tensor
    gain_mean: torch.Tensor
    gain_var: torch.Tensor
    states: torch.Tensor
    param_mean: torch.Tensor
    param_std: torch.Tensor
    failed_solves: torch.Tensor
    diverged: torch.Tensor
    expected_cost: torch.Tensor
    max_state_norm: torch.Tensor
    new_models: torch.Tensor
    ess: torch.Tensor
    resamples: torch.Tensor

    # Records per run `(B,)`; every other field is per step `(T, ...)`.
    RUN_FIELDS: typing.ClassVar[tuple[str, ...]] = ("diverged", "max_state_norm", "new_models",
                                                    "resamples")
    STEP_FIELDS: typing.ClassVar[tuple[str, ...]] = (
        "gain_error", "cost", "gain_first", "gain_mean", "gain_var", "states", "param_mean",
        "param_std", "failed_solves", "expected_cost", "ess")

    @classmethod
    def empty(cls, steps: int, task: LQTask, keep_states: int = 5) -> Trace:
        B, m, n = task.num_runs, task.control_dim, task.state_dim
        nan = float("nan")
        f64 = torch.float64
        return cls(
            gain_error=torch.full((steps, B), nan, dtype=f64),
            cost=torch.full((steps, B), nan, dtype=f64),
            gain_first=torch.full((steps, B), nan, dtype=f64),
            gain_mean=torch.full((steps, m, n), nan, dtype=f64),
            gain_var=torch.full((steps, m, n), nan, dtype=f64),
            states=torch.full((steps, min(keep_states, B), n), nan, dtype=f64),
            param_mean=torch.full((steps, B), nan, dtype=f64),
            param_std=torch.full((steps, B), nan, dtype=f64),
            failed_solves=torch.zeros(steps, dtype=torch.int64),
            diverged=torch.zeros(B, dtype=torch.bool),
            expected_cost=torch.full((steps, B), nan, dtype=f64),
            max_state_norm=torch.zeros(B, dtype=f64),
            new_models=torch.zeros(B, dtype=torch.int64),
            ess=torch.full((steps, B), nan, dtype=f64),
            resamples=torch.zeros(B, dtype=torch.int64),
        )

    def as_dict(self) -> dict[str, torch.Tensor]:
        return dict(self.__dict__)


class TraceBroken(Exception):
    """A trace file exists but is incomplete or corrupt; the message says how."""


def save_trace(trace, path: str | Path) -> None:
    """A :class:`Trace` as an ``.npz``, written atomically (members
    deflated where that pays, see :func:`write_npz`)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            write_npz(handle, {k: v.numpy() for k, v in trace.as_dict().items()})


DEFLATE_PROBE = 8, 1 << 13  # 8 samples of 8 KiB, spread over a member, judge whether
DEFLATE_RATIO = 0.5  # deflating it pays: it does if they shrink to this fraction or less


def write_npz(handle, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` to the open binary file ``handle`` as an ``.npz`` that ``np.load``
    reads like ``np.savez_compressed``'s (one ``NAME.npy`` zip member per array, CRC-checked).

    A member is deflated (zlib level 1) only where that pays: a small one always, a large one
    when samples spread over it (``DEFLATE_PROBE``: a record can be NaN early and noisy later)
    deflate to ``DEFLATE_RATIO`` or less (NaN-filled or piecewise-constant records shrink
    many-fold); the others, noisy float64 records that barely shrink and deflate slowly, are
    stored.
    """
    with zipfile.ZipFile(handle, "w", allowZip64=True) as archive:
        for name, array in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asanyarray(array), allow_pickle=False)
            data = buffer.getvalue()
            deflate = len(data) <= DEFLATE_PROBE[0] * DEFLATE_PROBE[1] or _deflates(data)
            archive.writestr(f"{name}.npy", data, compresslevel=1,  # zlib's fastest level
                             compress_type=zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED)


def _deflates(data: bytes) -> bool:
    """Whether ``DEFLATE_PROBE`` samples spread over ``data`` deflate to ``DEFLATE_RATIO``."""
    count, size = DEFLATE_PROBE
    stride = (len(data) - size) // (count - 1)
    probe = b"".join(data[i * stride: i * stride + size] for i in range(count))
    return len(zlib.compress(probe, 1)) <= DEFLATE_RATIO * len(probe)


def load_trace(path: str | Path, steps: int | None = None, runs: int | None = None):
    """Read and verify a trace written by :func:`save_trace`.

    Args:
        steps, runs: the shape the trace must have (T steps, B runs); None skips the check.

    Raises:
        TraceBroken: the file is truncated, corrupt (a CRC mismatch), lacks a field or has
            the wrong shape.
    """
    names = {f.name for f in dataclasses.fields(Trace)}
    try:
        with np.load(path) as data:  # reading every member checks its CRC
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as error:
        raise TraceBroken(f"unreadable ({type(error).__name__}: {error})") from None
    except Exception as error:  # zlib.error and friends from a damaged member
        raise TraceBroken(f"corrupt ({type(error).__name__}: {error})") from None
    if set(arrays) != names:
        missing = sorted(names - set(arrays))
        raise TraceBroken(f"fields missing: {', '.join(missing) or 'none'}; "
                          f"unknown: {', '.join(sorted(set(arrays) - names)) or 'none'}")
    if steps is not None and arrays["cost"].shape[0] != steps:
        raise TraceBroken(f"holds {arrays['cost'].shape[0]} steps, expected {steps}")
    if runs is not None and arrays["diverged"].shape != (runs,):
        raise TraceBroken(f"holds {arrays['diverged'].shape} runs, expected {runs}")
    return Trace(**{k: torch.from_numpy(v) for k, v in arrays.items()})
