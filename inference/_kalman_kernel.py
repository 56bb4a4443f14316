"""The compiled CPU kernel of the Kalman filter's Kronecker step: build, cache, load, choose.

``csrc/kalman.cpp`` registers the torch operator ``inference_kalman::kron_step``
(``torch.library``): the whole :class:`~inference.kalman.KalmanFilter` step for a
:class:`~inference.models.KroneckerObservation` (predict with the drift covariance, H P, S and
the innovation from P's rows weighted by z, Cholesky of S, the symmetric downdate,
symmetrise), fused per run. It is compiled on first use and cached by
:mod:`inference._cpp_build` (``torch.utils.cpp_extension``, a C++ compiler and ninja; cache in
``$XDG_CACHE_HOME/bcr-torch`` or ``~/.cache/bcr-torch``, ``BCR_TORCH_CACHE`` overrides).

It applies to float64 CPU filters with a KroneckerObservation; everything else (float32
included) runs the pure-torch step. ``BCR_KALMAN_BACKEND`` chooses: ``auto`` (default: the
kernel where it applies, else torch), ``torch`` (never the kernel), ``cpp`` (the kernel where
it applies, raising if it cannot be built). When the torch path runs because of the variable
or a failed build, one warning says so, once per process.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from inference import _cpp_build
from inference.errors import InferenceInputError

SOURCE = Path(__file__).parent / "csrc" / "kalman.cpp"
NAME = "inference_kalman"
BACKENDS = ("auto", "torch", "cpp")

_state: dict[str, object] = {"loaded": False, "error": None, "warned": set()}


def cache_dir() -> Path:
    """The build folder for this torch, Python and kernel source."""
    return _cpp_build.cache_dir(SOURCE, "kalman")


def load(verbose: bool = False) -> None:
    """Build (first time) and load the kernel into this process; raise if that fails."""
    if _state["loaded"]:
        return
    _cpp_build.build_and_load(NAME, SOURCE, cache_dir(), verbose)
    _state["loaded"] = True


def backend() -> str:
    """The backend asked for by ``BCR_KALMAN_BACKEND`` (``auto`` when unset)."""
    value = os.environ.get("BCR_KALMAN_BACKEND", "auto").strip().lower() or "auto"
    if value not in BACKENDS:
        raise InferenceInputError(f"BCR_KALMAN_BACKEND must be one of {', '.join(BACKENDS)}, "
                                  f"got {value!r}")
    return value


def available() -> bool:
    """Whether the kernel may run: not switched off, and built and loaded (tried once)."""
    choice = backend()
    if choice == "torch":
        _warn_once("env", "inference: BCR_KALMAN_BACKEND=torch, the Kalman filter runs its "
                          "pure-torch step")
        return False
    if not _state["loaded"] and _state["error"] is None:
        try:
            load()
        except Exception as exc:  # no compiler, no ninja, a read-only cache: fall back
            _state["error"] = exc
    if _state["error"] is not None:
        if choice == "cpp":
            raise RuntimeError("BCR_KALMAN_BACKEND=cpp but the Kalman kernel could not be "
                               f"built: {_state['error']}") from _state["error"]
        first = str(_state["error"]).strip().splitlines() or [type(_state["error"]).__name__]
        _warn_once("build", "inference: compiled Kalman kernel unavailable "
                            f"({first[0][:200]}); the Kalman filter runs its pure-torch step")
        return False
    return True


def _batched(t: torch.Tensor, batch: torch.Size, n: int, shape: tuple[int, ...]) -> torch.Tensor:
    """``t`` `(*b, *shape)` or `(*shape)` as a contiguous `(1 or n, *shape)` operand."""
    if t.dim() == len(shape):
        return t.reshape(1, *shape).contiguous()
    return t.expand(*batch, *shape).reshape(n, *shape).contiguous()


def kron_step(
    mean: torch.Tensor,
    cov: torch.Tensor,
    drift_cov: torch.Tensor | None,
    noise_cov: torch.Tensor,
    z: torch.Tensor,
    y: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One fused Kalman step for ``y = Theta z + xi``, ``theta = vec(Theta)`` row-major.

    Args:
        mean: `(*b, d)`; cov: `(*b, d, d)`; drift_cov: `(d, d)`, `(*b, d, d)` or None;
        noise_cov: `(k, k)` or `(*b, k, k)`; z: `(*b, c)`; y: `(*b, k)`, d = k c; float64
        on the CPU.

    Returns:
        ``(new mean (*b, d), new cov (*b, d, d), mean shift (*b, d))``; a run whose S is not
        numerically positive definite is NaN in all three.
    """
    batch, d, k, c = mean.shape[:-1], mean.shape[-1], y.shape[-1], z.shape[-1]
    n = batch.numel()
    args = (
        mean.reshape(n, d).contiguous(),
        cov.expand(*batch, d, d).reshape(n, d, d).contiguous(),
        None if drift_cov is None else _batched(drift_cov, batch, n, (d, d)),
        _batched(noise_cov, batch, n, (k, k)),
        z.expand(*batch, c).reshape(n, c).contiguous(),
        y.expand(*batch, k).reshape(n, k).contiguous(),
    )
    new_mean, new_cov, shift = torch.ops.inference_kalman.kron_step(*args)
    return new_mean.view(*batch, d), new_cov.view(*batch, d, d), shift.view(*batch, d)


def _warn_once(key: str, message: str) -> None:
    _cpp_build.warn_once(_state["warned"], key, message, stacklevel=6)
