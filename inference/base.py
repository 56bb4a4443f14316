"""The filter protocol and the one place where inputs are checked and canonicalised.

Every backend subclasses :class:`Filter` and implements ``_initial_state`` and ``_step`` on
canonical tensors only (like torchdiffeq's ``_check_inputs``): observations `(*batch, k)`,
contexts `(*batch, c)`, the filter's dtype and device, no masks. ``update`` then applies the
mask and commits. A step is computed functionally and committed at the end, so an error
(always raised before anything is computed) leaves the state exactly as it was.
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np
import torch

from . import _kalman_kernel
from ._linalg import is_positive_definite, robust_cholesky
from .drift import Drift
from .errors import InferenceInputError
from .models import ObservationModel
from .options import BackendOptions, resolve_options

__all__ = ["Filter", "GaussianFilter"]

State = dict[str, torch.Tensor]


def _shape(x) -> str:
    return str(tuple(x.shape)) if isinstance(x, torch.Tensor) else type(x).__name__


def _as_float_tensor(x, name: str, dtype: torch.dtype | None = None) -> torch.Tensor:
    try:
        x = torch.as_tensor(x)
    except (TypeError, ValueError, RuntimeError) as error:
        raise InferenceInputError(f"{name}: expected a tensor, got {type(x).__name__}") from error
    if x.is_complex():
        raise InferenceInputError(f"{name}: expected real numbers, got a {x.dtype} tensor")
    if dtype is not None:
        return x.to(dtype)
    return x if x.is_floating_point() else x.to(torch.get_default_dtype())


def check_temperature(temperature, batch_shape: torch.Size) -> float | torch.Tensor:
    """``temperature`` as a float or a `(*batch,)` tensor (one per run), or
    :class:`InferenceInputError` unless every entry is finite and >= 0."""
    if isinstance(temperature, torch.Tensor):
        if temperature.is_complex() or not _broadcasts_to(temperature.shape, batch_shape):
            raise InferenceInputError(
                f"temperature: expected a number or a real tensor broadcastable to the batch "
                f"{tuple(batch_shape)}, got {temperature.dtype} {tuple(temperature.shape)}")
        if not bool(((temperature >= 0) & (temperature < math.inf)).all()):
            raise InferenceInputError("temperature: expected finite entries >= 0")
        return temperature
    if isinstance(temperature, bool) or not isinstance(temperature, (int, float)) or not (
            0 <= temperature < math.inf):
        raise InferenceInputError(
            f"temperature: expected a finite number >= 0, got {temperature!r}")
    return float(temperature)


def temper(draws: torch.Tensor, mean: torch.Tensor, temperature) -> torch.Tensor:
    """``mean + sqrt(T) (draws - mean)``: draws `(*sample, *batch, d)`, mean `(*batch, d)`, T a
    float or `(*batch,)`; exactly the mean where T = 0."""
    if isinstance(temperature, float):
        if temperature == 1.0:
            return draws
        if temperature == 0.0:
            return mean.expand_as(draws).clone()
        return mean + math.sqrt(temperature) * (draws - mean)
    T = temperature.to(draws.dtype)[..., None]
    return torch.where(T == 0, mean, mean + T.sqrt() * (draws - mean))


def _broadcasts_to(shape: torch.Size, target: torch.Size) -> bool:
    if shape == target or not shape:  # the usual cases
        return True
    try:  # numpy's: torch.broadcast_shapes imports sympy (~0.5 s) on first use
        return np.broadcast_shapes(shape, target) == tuple(target)
    except ValueError:
        return False


def _check_model_and_drift(model, drift) -> None:
    """:class:`InferenceInputError` unless ``model`` is an ObservationModel and ``drift`` a
    Drift or None."""
    if not isinstance(model, ObservationModel):
        raise InferenceInputError(
            f"model: expected an inference.ObservationModel, got {type(model).__name__}"
        )
    if drift is not None and not isinstance(drift, Drift):
        raise InferenceInputError(
            f"drift: expected an inference Drift or None, got {type(drift).__name__}"
        )


def _checked_priors(model, prior_mean, prior_cov) -> tuple[torch.Tensor, torch.Tensor]:
    """The prior mean `(*b, d)` and covariance `(*b, d, d)` as tensors of the mean's dtype
    and device, checked: shapes, a finite mean, a symmetric positive-definite covariance."""
    d = model.param_dim
    mean = _as_float_tensor(prior_mean, "prior_mean")
    if mean.dim() < 1 or mean.shape[-1] != d:
        raise InferenceInputError(
            f"prior_mean: expected shape (d,) or (*batch, d) with d={d}, got {_shape(mean)}"
        )
    cov = _as_float_tensor(prior_cov, "prior_cov", mean.dtype).to(mean.device)
    if cov.dim() < 2 or tuple(cov.shape[-2:]) != (d, d):
        raise InferenceInputError(
            f"prior_cov: expected shape (d, d) or (*batch, d, d) with d={d}, got {_shape(cov)}"
        )
    if not bool(torch.isfinite(mean).all()):
        raise InferenceInputError("prior_mean: expected finite entries, got non-finite values")
    if not is_positive_definite(cov):
        raise InferenceInputError(
            "prior_cov: expected a symmetric positive-definite matrix, got one that is not"
        )
    return mean, cov


def _checked_batch_shape(model, mean, cov, batch_shape) -> torch.Size:
    """The runs: ``batch_shape``, or the broadcast of the priors' batch dims where None;
    checked against the priors' and the model's noise covariance's batch dims."""
    try:
        implied = torch.Size(np.broadcast_shapes(mean.shape[:-1], cov.shape[:-2]))
    except ValueError as error:
        raise InferenceInputError(
            f"prior_mean/prior_cov: batch dims {tuple(mean.shape[:-1])} and "
            f"{tuple(cov.shape[:-2])} do not broadcast"
        ) from error
    if batch_shape is None:
        batch_shape = implied
    batch_shape = torch.Size(batch_shape)
    if any(size < 1 for size in batch_shape):
        raise InferenceInputError(
            f"batch_shape: expected sizes >= 1 (runs), got {tuple(batch_shape)}"
        )
    if not _broadcasts_to(implied, batch_shape):
        raise InferenceInputError(
            f"batch_shape: expected a shape the priors' batch dims {tuple(implied)} "
            f"broadcast to, got {tuple(batch_shape)}"
        )
    noise_batch = model.noise_cov.shape[:-2]
    if not _broadcasts_to(noise_batch, batch_shape):
        raise InferenceInputError(
            f"model.noise_cov: expected batch dims broadcastable to {tuple(batch_shape)}, "
            f"got {tuple(noise_batch)}"
        )
    return batch_shape


class Filter(ABC):
    """Batched Bayesian filter of a drifting parameter ``theta`` `(*batch, d)`.

    Args:
        model: an :class:`~inference.models.ObservationModel` (d = ``model.param_dim``).
        prior_mean: `(d,)` or `(*batch, d)`.
        prior_cov: `(d, d)` or `(*batch, d, d)`, symmetric positive definite.
        drift: a :class:`~inference.drift.Drift`, or None for a static parameter.
        batch_shape: the runs; defaults to the broadcast of the priors' leading dims.

    Every backend's constructor has the same shape, ``Backend(model, prior_mean, prior_cov,
    drift=None, batch_shape=None, options=None, *, kernel=None, **values)``: its options
    (:attr:`Options`, a frozen dataclass) as an object or as keywords, and ``kernel`` =
    ``"auto" | "cpp" | "torch"`` or None (the process default, ``BCR_KALMAN_BACKEND``) for the
    compiled float64 CPU kernels (:mod:`inference._kalman_kernel`), the same numbers to
    round-off either way.

    The dtype is the prior mean's (float64 unless a float32 prior is given).
    """

    name: str = "filter"
    #: The backend's options (a frozen dataclass; its fields are the option names).
    Options: ClassVar[type[BackendOptions]] = BackendOptions
    #: The compiled-kernel choice (None: the process default); set by :meth:`_take_options`.
    kernel: str | None = None

    def _take_options(self, options, values: dict, kernel: str | None) -> BackendOptions:
        """This backend's options from an object or keywords, and the kernel choice, checked
        before anything is built (a bad value fails here, not mid-run)."""
        self.options = resolve_options(self.name, self.Options, options, values)
        _kalman_kernel.KERNEL.choice(kernel)
        self.kernel = kernel
        return self.options

    def __init__(
        self,
        model: ObservationModel,
        prior_mean: torch.Tensor,
        prior_cov: torch.Tensor,
        drift: Drift | None = None,
        batch_shape: torch.Size | tuple[int, ...] | None = None,
    ):
        _check_model_and_drift(model, drift)
        mean, cov = _checked_priors(model, prior_mean, prior_cov)
        batch_shape = _checked_batch_shape(model, mean, cov, batch_shape)
        d = model.param_dim
        self.model = model
        self.drift = drift
        self.dtype = mean.dtype
        self.device = mean.device
        self._batch_shape = batch_shape
        mean = mean.expand(*batch_shape, d).clone()
        cov = cov.expand(*batch_shape, d, d).clone()
        drift_state = self._initial_drift_state(batch_shape, d)
        self._state: State = {**self._initial_state(mean, cov), **drift_state}
        # Per run: did the last unmasked update produce finite numbers (else it was rejected).
        self.ok = torch.ones(batch_shape, dtype=torch.bool, device=self.device)

    def _initial_drift_state(self, batch_shape: torch.Size, d: int) -> State:
        """The drift's initial state (empty without a drift), its covariance's batch dims
        checked against ``batch_shape``."""
        if self.drift is None:
            return {}
        drift_state = self.drift.initial_state(batch_shape, d, self.dtype, self.device)
        omega = self._drift_covariance(drift_state)
        if not _broadcasts_to(omega.shape[:-2], batch_shape):
            raise InferenceInputError(
                f"drift covariance: expected batch dims broadcastable to "
                f"{tuple(batch_shape)}, got {tuple(omega.shape[:-2])}"
            )
        return drift_state

    # ------------------------------------------------------------------ protocol
    @property
    def batch_shape(self) -> torch.Size:
        """The independent runs."""
        return self._batch_shape

    @property
    def param_dim(self) -> int:
        """d, the size of theta."""
        return self.model.param_dim

    @property
    @abstractmethod
    def mean(self) -> torch.Tensor:
        """Posterior mean `(*batch, d)`."""

    @property
    @abstractmethod
    def covariance(self) -> torch.Tensor:
        """Posterior covariance `(*batch, d, d)` (empirical where the posterior is not Gaussian)."""

    def sample(
        self,
        generator: torch.Generator | None = None,
        sample_shape: torch.Size | tuple[int, ...] = (),
        temperature: float = 1.0,
    ) -> torch.Tensor:
        """Draw parameters from the posterior, `(*sample_shape, *batch, d)`.

        Args:
            generator: the only source of randomness (torch's default generator when None).
            sample_shape: leading shape of the draws.
            temperature: T >= 0, a number or a `(*batch,)` tensor (one per run): the spread of
                the draws, ``mean + sqrt(T) (theta - mean)`` for a posterior draw theta, so
                their covariance is T times the posterior's (1: the posterior itself; 0:
                exactly the posterior mean, with the same random numbers consumed). Gaussian
                backends scale their factor's draw; the particle filter shrinks the drawn
                particle towards the cloud's mean.
        """
        if generator is not None and not isinstance(generator, torch.Generator):
            raise InferenceInputError(
                f"generator: expected a torch.Generator or None, got {type(generator).__name__}"
            )
        temperature = check_temperature(temperature, self._batch_shape)
        return self._sample(generator, torch.Size(sample_shape), temperature)

    def update(
        self,
        observation: torch.Tensor,
        context: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> None:
        """Drift (predict) then condition on one observation per run.

        Args:
            observation: `(*batch, k)` (leading dims broadcast to ``batch_shape``).
            context: `(*batch, c)`.
            mask: `(*batch,)` bool or None; runs with False are left untouched (their
                observation and context may then be non-finite).

        Runs whose update produced non-finite numbers keep their old state and get
        ``ok`` False; a bad argument raises :class:`InferenceInputError` and changes nothing.
        """
        observation, context, mask = self._check_inputs(observation, context, mask)
        if mask is not None and not bool(mask.any()):
            return
        self._commit_step(observation, context, mask)

    def trusted_update(
        self,
        observation: torch.Tensor,
        context: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> None:
        """:meth:`update` for a caller that checked its inputs once, at its own boundary (a
        controller feeding the filter from a simulation loop): no shape, dtype or finiteness
        checks and no canonicalisation.

        Args:
            observation: `(*batch, k)` with exactly the filter's ``batch_shape``, dtype and
                device.
            context: `(*batch, c)`, likewise.
            mask: `(*batch,)` bool or None, as in :meth:`update`.

        The per-run failure semantics are those of :meth:`update`: a run whose update gives
        non-finite numbers (a non-finite input included) keeps its state and gets ``ok``
        False; masked-out runs are untouched.
        """
        if mask is not None:
            if bool(mask.all()):
                mask = None
            elif not bool(mask.any()):
                return
            else:  # masked-out runs may carry NaN/inf; no kernel should see them
                observation = torch.where(mask[..., None], observation, 0.0)
                context = torch.where(mask[..., None], context, 0.0)
        self._commit_step(observation, context, mask)

    def _drift_covariance(self, drift_state) -> torch.Tensor:
        """The drift's Omega in this filter's dtype and device, cast once per tensor the drift
        returns (a drift object may serve filters of several dtypes: the cast is the
        filter's, never the drift's)."""
        cov = self.drift.covariance(drift_state)
        if cov.dtype == self.dtype and cov.device == self.device:
            return cov
        cached = getattr(self, "_drift_cast", None)
        if cached is None or cached[0] is not cov:
            cached = self._drift_cast = (cov, cov.to(dtype=self.dtype, device=self.device))
        return cached[1]

    def _commit_step(self, observation, context, mask) -> None:
        """Step every run on canonical inputs, then commit the finite, unmasked runs."""
        drift_state = {k: self._state[k] for k in self._drift_keys()}
        drift_cov = None if self.drift is None else self._drift_covariance(drift_state)
        with torch.no_grad():
            new_state, mean_shift, *known = self._step(self._state, observation, context,
                                                       drift_cov)
            # A fused step may have adapted the drift itself (it returned the drift's keys).
            adapted = {}
            if self.drift is not None and not (drift_state
                                               and drift_state.keys() <= new_state.keys()):
                adapted = self.drift.adapt(drift_state, mean_shift)
                new_state.update(adapted)
            # Tested here: everything new, or what the step did not test itself (a fused
            # kernel returns its outputs' flags). A sum is non-finite iff some entry is
            # (inf - inf is NaN) or it overflows (then the run is rejected too); cheaper than
            # isfinite on every entry.
            tested = new_state if not known else {k: new_state[k] for k in adapted}
            finite = known[0] if known else None
            if tested:
                sums = [v.reshape(*self._batch_shape, -1).sum(-1) for v in tested.values()]
                ours = torch.isfinite(functools.reduce(torch.add, sums))
                finite = ours if finite is None else finite & ours
            keep = finite if mask is None else finite & mask
            if bool(keep.all()):
                self._state = {key: new_state[key] for key in self._state}
            else:
                self._state = {
                    key: self._select(keep, new_state[key], old) for key, old in self._state.items()
                }
            self.ok = finite if mask is None else torch.where(mask, finite, self.ok)
        self._after_commit()

    def state_dict(self) -> dict:
        """Everything needed to resume bit-exactly (tensors cloned, generator state included)."""
        return {
            "backend": self.name,
            "batch_shape": tuple(self._batch_shape),
            "param_dim": self.param_dim,
            "state": {key: value.clone() for key, value in self._state.items()},
            "ok": self.ok.clone(),
            "extra": self._extra_state(),
        }

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore a :meth:`state_dict`; checks backend, keys, shapes and dtypes first."""
        if not isinstance(state_dict, dict) or state_dict.get("backend") != self.name:
            got = state_dict.get("backend") if isinstance(state_dict, dict) else state_dict
            raise InferenceInputError(
                f"state_dict: expected a state_dict of a {self.name!r} filter, got {got!r}"
            )
        state = state_dict.get("state", {})
        if set(state) != set(self._state):
            raise InferenceInputError(
                f"state_dict: expected state keys {sorted(self._state)}, got {sorted(state)}"
            )
        for key, value in state.items():
            old = self._state[key]
            if not isinstance(value, torch.Tensor):
                raise InferenceInputError(
                    f"state_dict['state'][{key!r}]: expected a tensor, got {type(value).__name__}"
                )
            if value.shape != old.shape or value.dtype != old.dtype:
                raise InferenceInputError(
                    f"state_dict['state'][{key!r}]: expected {tuple(old.shape)} {old.dtype}, "
                    f"got {tuple(value.shape)} {value.dtype}"
                )
        ok = state_dict.get("ok")
        if not (isinstance(ok, torch.Tensor) and ok.dtype == torch.bool
                and ok.shape == self._batch_shape):
            got = f"{ok.dtype} {tuple(ok.shape)}" if isinstance(ok, torch.Tensor) else repr(ok)
            raise InferenceInputError(
                f"state_dict['ok']: expected a bool tensor of shape {tuple(self._batch_shape)}, "
                f"got {got}"
            )
        try:  # first, so that a bad extra (a generator state) leaves the filter as it was
            self._load_extra_state(state_dict.get("extra", {}))
        except (KeyError, TypeError, RuntimeError) as error:
            raise InferenceInputError(
                f"state_dict['extra']: does not fit a {self.name!r} filter ({error})"
            ) from None
        self._state = {key: value.clone().to(self.device) for key, value in state.items()}
        self.ok = ok.clone().to(self.device)
        self._after_commit()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(param_dim={self.param_dim}, "
            f"batch_shape={tuple(self._batch_shape)}, dtype={self.dtype})"
        )

    # ------------------------------------------------------------------ backend hooks
    @abstractmethod
    def _initial_state(self, mean: torch.Tensor, cov: torch.Tensor) -> State:
        """State from the prior: mean `(*batch, d)`, cov `(*batch, d, d)`."""

    @abstractmethod
    def _step(
        self,
        state: State,
        observation: torch.Tensor,
        context: torch.Tensor,
        drift_cov: torch.Tensor | None,
    ) -> tuple[State, torch.Tensor]:
        """One predict-correct step on canonical inputs for every run.

        Returns the new state (same keys as the backend's own state, drift keys excluded)
        and the posterior mean change `(*batch, d)` used by an adaptive drift. A fused step
        may also return the adapted drift keys itself (then :meth:`Drift.adapt` is not
        called) and, as a third element, `(*batch,)` bool: the runs whose returned entries
        pass the commit's test (the sum of a run's entries is finite), which the commit then
        does not repeat.
        """

    @abstractmethod
    def _sample(self, generator: torch.Generator | None, sample_shape: torch.Size,
                temperature: float = 1.0) -> torch.Tensor:
        """`(*sample_shape, *batch, d)` at a checked ``temperature`` (see :meth:`sample`)."""

    def _extra_state(self) -> dict:
        return {}

    def _load_extra_state(self, extra: dict) -> None:  # noqa: B027 - optional hook
        """Restore what :meth:`_extra_state` saved."""

    def _after_commit(self) -> None:  # noqa: B027 - optional hook
        """Hook run after the state changed (e.g. to sync a Pyro param store)."""

    # ------------------------------------------------------------------ helpers
    def _drift_keys(self) -> list[str]:
        return [key for key in self._state if key.startswith("drift_")]

    def _select(self, keep: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
        extra = old.dim() - keep.dim()
        # A tuple, not unpacked sizes: an unbatched filter's keep is 0-d, and view() of no
        # sizes is an error where view(()) is the 0-d view.
        return torch.where(keep.view((*keep.shape, *([1] * extra))), new, old)

    def _check_inputs(self, observation, context, mask):
        """Canonical observation `(*batch, k)`, context `(*batch, c)`, mask `(*batch,)` or None."""
        batch, k, c = self._batch_shape, self.model.obs_dim, self.model.context_dim
        observation = _as_float_tensor(observation, "observation")
        context = _as_float_tensor(context, "context")
        if observation.dim() < 1 or observation.shape[-1] != k or not _broadcasts_to(
            observation.shape[:-1], batch
        ):
            raise InferenceInputError(
                f"observation: expected shape (*batch, k) = {(*batch, k)}, "
                f"got {_shape(observation)}"
            )
        if context.dim() < 1 or (c is not None and context.shape[-1] != c) or not _broadcasts_to(
            context.shape[:-1], batch
        ):
            expected = (*batch, c if c is not None else "c")
            raise InferenceInputError(
                f"context: expected shape (*batch, c) = {expected}, got {_shape(context)}"
            )
        if mask is not None:
            mask = torch.as_tensor(mask, device=self.device)
            if mask.dtype != torch.bool or not _broadcasts_to(mask.shape, batch):
                raise InferenceInputError(
                    f"mask: expected a bool tensor of shape {tuple(batch)}, "
                    f"got {mask.dtype} {_shape(mask)}"
                )
            mask = mask.expand(batch)
        observation = observation.to(device=self.device, dtype=self.dtype).expand(*batch, k)
        context = context.to(device=self.device, dtype=self.dtype).expand(*batch, context.shape[-1])
        # Every entry finite, first by two sums (non-finite iff an entry is, or one overflows),
        # read as Python floats: a third of this check's time as per-entry tests, and 0-d
        # tensor arithmetic costs more than the sums. Only then run by run, for the message.
        if mask is None and math.isfinite(observation.sum().item() + context.sum().item()):
            return observation, context, mask
        for name, value in (("observation", observation), ("context", context)):
            finite = torch.isfinite(value).all(-1)
            bad = ~finite if mask is None else ~finite & mask
            if bool(bad.any()):
                raise InferenceInputError(
                    f"{name}: expected finite values for every unmasked run, got non-finite "
                    f"values in {int(bad.sum())} run(s)"
                )
        if mask is not None and not bool(mask.all()):
            # Masked-out runs may carry NaN/inf; zero them so no kernel ever sees them.
            observation = torch.where(mask[..., None], observation, 0.0)
            context = torch.where(mask[..., None], context, 0.0)
        elif mask is not None:
            mask = None
        return observation, context, mask


class GaussianFilter(Filter):
    """Shared state of the Gaussian backends: ``mean`` `(*batch, d)`, ``cov`` `(*batch, d, d)`."""

    def _initial_state(self, mean, cov):
        return {"mean": mean, "cov": cov}

    @property
    def mean(self) -> torch.Tensor:
        return self._state["mean"]

    @property
    def covariance(self) -> torch.Tensor:
        return self._state["cov"]

    def _sample(self, generator, sample_shape, temperature=1.0):
        # Covariance T * cov, the mean exactly at T = 0 (the same random numbers consumed).
        return temper(self._posterior_draws(generator, sample_shape), self._state["mean"],
                      temperature)

    def _posterior_draws(self, generator, sample_shape):
        mean, cov = self._state["mean"], self._state["cov"]
        noise = torch.randn(
            *sample_shape, *mean.shape, generator=generator, dtype=self.dtype, device=self.device
        )
        if _kalman_kernel.applies(self.kernel, mean, cov, fits=not sample_shape):
            # One draw per run (a controller's step): factor and draw in one compiled pass.
            draw, info = _kalman_kernel.gaussian_draw(mean, cov, noise)
            bad = info != 0
            if bool(bad.any()):  # jitter for those runs alone: the others keep their draws
                tril = robust_cholesky(cov[bad], kernel=self.kernel)
                draw[bad] = mean[bad] + (tril @ noise[bad].unsqueeze(-1)).squeeze(-1)
            return draw
        # Jitter where round-off made a covariance indefinite.
        tril = robust_cholesky(cov, kernel=self.kernel)
        return mean + (tril @ noise.unsqueeze(-1)).squeeze(-1)
