"""The regimes of the suite: small sets of config overrides, each applicable to any system.

A regime is where theory says something about exploration: a known stabilizing controller and
noise that excites every state (``primed``: CE is efficient, Mania et al. 2019), none known
(``unprimed``), noise that excites one state only (``one-state-noise``: identification limits),
only G unknown (``known-F``), a horizon too short for the transient to wash out (``short``),
and a plant whose input matrix changes mid-run (``switch``: what the paper's drift model is
for). The stress regimes change one thing a controller must not depend on, each primed and
unprimed: the prior's scale (std x0.1, x10), the process noise's scale (x0.01, x100), and a
prior mean that is the true plant with the input's sign wrong.
A regime that does not apply to a system (no single F to pin, a plant type without a noise
matrix) says so, and the suite leaves that cell out.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass

import torch

from bcr_torch.errors import InputError

__all__ = ["REGIMES", "Regime", "SystemInfo", "get_regime"]

# Dean et al. 2018's protocol, as in their code: 100 steps under dlqr(A, B, 1e-3 I, I) with
# input noise N(0, I), then x = 0.
PRIMED = ["task.prime_steps=100", "task.prime_cost_scale=1e-3", "task.prime_excitation=1.0",
          "task.prime_reset=true"]
UNPRIMED = ["task.prime_steps=0", "task.prime_reset=false"]
PIN_STD = 1e-6  # known-F: the prior std of F's entries (G's stay at 1)


@dataclass(frozen=True)
class SystemInfo:
    """What a regime may need of a system.

    Attributes:
        state_dim, control_dim: n and m.
        F: `(n, n)` the true F when one plant serves every run (None for random plants).
        noise_matrix: whether ``plant.noise_cov`` sets the plant's noise.
        G: `(n, m)` the true G when one plant serves every run (None otherwise).
        noise_cov: `(n, n)` the plant's noise covariance where ``noise_matrix``.
    """

    state_dim: int
    control_dim: int
    F: torch.Tensor | None
    noise_matrix: bool
    G: torch.Tensor | None = None
    noise_cov: torch.Tensor | None = None


@dataclass(frozen=True)
class Regime:
    """One named regime.

    Attributes:
        name: the key in ``bcr suite --regimes`` and ``bcr list``.
        description: one line: what changes and why it matters.
        overrides: ``overrides(info, steps)`` -> ``key=value`` overrides (as ``--set``) for a
            run of ``steps`` steps, or a string saying why the regime does not apply.
        primed: whether a known stabilising controller primes the learner (the targets of the
            regime-free controller differ: :mod:`bcr_torch.suite.targets`).
    """

    name: str
    description: str
    overrides: Callable[[SystemInfo, int], list[str] | str]
    primed: bool = True


def _toml(value) -> str:
    return json.dumps(value)  # nested lists of numbers: JSON's spelling is TOML's


def _one_state_noise(info: SystemInfo, steps: int) -> list[str] | str:
    if not info.noise_matrix:
        return "its plant type has no plant.noise_cov"
    n = info.state_dim
    noise = [[1.0 if i == j == 0 else 0.0 for j in range(n)] for i in range(n)]
    return [*UNPRIMED, f"plant.noise_cov={_toml(noise)}"]


def _known_f(info: SystemInfo, steps: int) -> list[str] | str:
    if info.F is None:
        return "its runs have different plants (no single F to pin)"
    n, m = info.state_dim, info.control_dim
    mean = [row + [0.0] * m for row in info.F.tolist()]
    std = [[PIN_STD] * n + [1.0] * m for _ in range(n)]
    return [*UNPRIMED, f"posterior.prior_mean={_toml(mean)}", f"posterior.prior_std={_toml(std)}"]


def _switch(info: SystemInfo, steps: int) -> list[str] | str:
    if steps < 2:
        return "a run of one step cannot switch"
    return [*PRIMED, f"task.switch_step={steps // 2}", 'posterior.drift="robbins_monro"']


# The stress regimes' factors: the prior std around the default N(0, I), the noise covariance.
PRIOR_SCALES = {"narrow": 0.1, "broad": 10.0}
NOISE_SCALES = {"low": 0.01, "high": 100.0}
_START = {"primed": PRIMED, "unprimed": UNPRIMED}


def _prior_scale(factor: float, start: list[str]):
    return lambda info, steps: [*start, f"posterior.prior_std={factor!r}"]


def _noise_scale(factor: float, start: list[str]):
    def overrides(info: SystemInfo, steps: int) -> list[str] | str:
        if not info.noise_matrix or info.noise_cov is None:
            return "its plant type has no plant.noise_cov"
        return [*start, f"plant.noise_cov={_toml((factor * info.noise_cov).tolist())}"]
    return overrides


def _wrong_sign(start: list[str]):
    def overrides(info: SystemInfo, steps: int) -> list[str] | str:
        if info.F is None or info.G is None:
            return "its runs have different plants (no single [F G] to start from)"
        mean = torch.cat([info.F, -info.G], dim=1).tolist()
        return [*start, f"posterior.prior_mean={_toml(mean)}"]
    return overrides


def _stress_regimes() -> list[Regime]:
    out = []
    for start, start_overrides in _START.items():
        for name, factor in PRIOR_SCALES.items():
            out.append(Regime(f"prior-{name}-{start}", f"{start}, prior std {factor:g} instead "
                              "of 1: a controller's exploration must not hang on the prior's "
                              "scale", _prior_scale(factor, start_overrides),
                              start == "primed"))
        for name, factor in NOISE_SCALES.items():
            out.append(Regime(f"noise-{name}-{start}", f"{start}, process noise x{factor:g}: "
                              "the same plant in other units of noise",
                              _noise_scale(factor, start_overrides), start == "primed"))
        out.append(Regime(f"wrong-sign-{start}", f"{start}, prior mean [F, -G]: the true "
                          "plant with every input's sign wrong (std 1)",
                          _wrong_sign(start_overrides), start == "primed"))
    return out


REGIMES: dict[str, Regime] = {r.name: r for r in [
    Regime("primed", "Dean et al.'s protocol: 100 steps under a known stabilizing gain with "
           "input noise, then x = 0; noise excites every state",
           lambda info, steps: list(PRIMED)),
    Regime("unprimed", "no stabilizing controller known: learning starts from the prior "
           "(mean 0, std 1)", lambda info, steps: list(UNPRIMED), primed=False),
    Regime("one-state-noise", "unprimed, process noise on the first state only: the data "
           "identify [F G] only as far as the inputs and the coupling move the state",
           _one_state_noise, primed=False),
    Regime("known-F", "unprimed, F known (prior pinned at the truth, std 1e-6), only G "
           "learned: the paper's case of an unknown input matrix", _known_f, primed=False),
    Regime("short", "the primed protocol over 200 steps: the early transient dominates",
           lambda info, steps: [*PRIMED, "steps=200", "window=100"]),
    Regime("switch", "the primed protocol, then the first input's sign flips at mid-run (the "
           "oracle follows, the learners are not told); every learner gets the paper's "
           "Robbins-Monro drift, the model for a plant that changes", _switch),
    *_stress_regimes(),
]}


def get_regime(name: str) -> Regime:
    """The regime ``name``, or an InputError listing the valid names."""
    if name not in REGIMES:
        raise InputError(f"unknown regime {name!r}; valid: {', '.join(REGIMES)}")
    return REGIMES[name]
