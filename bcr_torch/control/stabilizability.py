"""Whether a fixed linear plant can be stabilised at all: the Popov-Belevitch-Hautus test.

``x' = F x + G u`` is stabilisable iff ``rank [lambda I - F, G] = n`` for every eigenvalue
``lambda`` of F with ``|lambda| >= 1``: a mode on or outside the unit circle that the input
cannot reach grows (or stays) whatever the controller does. Used where a config fixes the
plant, so that such a plant is refused when the config loads instead of running every
controller into tables of NaN.
"""

from __future__ import annotations

import numpy as np

__all__ = ["unstabilisable_modes"]


def unstabilisable_modes(F, G, rtol: float = 1e-9) -> list[complex]:
    """The eigenvalues of ``F`` `(n, n)` with ``|lambda| >= 1`` that ``G`` `(n, m)` cannot
    reach: ``[lambda I - F, G]`` has a singular value below ``rtol`` times its norm (its
    rank is short). Empty for a stabilisable pair."""
    F, G = np.asarray(F, dtype=np.float64), np.asarray(G, dtype=np.float64)
    n = F.shape[0]
    scale = max(np.linalg.norm(F, 2), np.linalg.norm(G, 2) if G.size else 0.0, 1.0)
    bad = []
    for lam in np.linalg.eigvals(F):
        if abs(lam) < 1 - 1e-12:
            continue  # a stable mode decays on its own
        pencil = np.concatenate([lam * np.eye(n) - F, G.astype(complex)], axis=1)
        if np.linalg.svd(pencil, compute_uv=False)[-1] <= rtol * scale:
            bad.append(complex(lam))
    return bad


def _modes_text(modes: list[complex]) -> str:
    return ", ".join(f"{m.real:.6g}" if abs(m.imag) < 1e-12 else f"{m:.6g}" for m in modes)


def unstabilisable_message(name: str, F, G) -> str | None:
    """The one-line refusal of a plant ``name`` that no controller can stabilise (naming its
    unreachable unstable modes), or None for a stabilisable pair."""
    modes = unstabilisable_modes(F, G)
    if not modes:
        return None
    return (f"plant ({name}): the mode(s) lambda = {_modes_text(modes)} of F cannot be "
            "stabilised: |lambda| >= 1 and [lambda I - F, G] loses rank, so no input reaches "
            "them and no controller can keep this plant bounded")


def undetectable_message(F, C) -> str | None:
    """The one-line refusal of an output-feedback plant whose (C, F) is not detectable (an
    unstable mode of F that C does not see; by duality an unstabilisable (F^T, C^T)), or
    None for a detectable pair."""
    modes = unstabilisable_modes(np.asarray(F, dtype=np.float64).T,
                                 np.asarray(C, dtype=np.float64).T)
    if not modes:
        return None
    return (f"C: the mode(s) lambda = {_modes_text(modes)} of F are not detectable: |lambda| "
            ">= 1 and [lambda I - F; C] loses rank, so no output shows them and no filter can "
            "track the state")
