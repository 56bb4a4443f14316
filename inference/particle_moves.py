"""Rejuvenation moves of the particle filter, as small objects (after nchopin/particles).

A move runs after resampling, on the runs that resampled, and must leave the current
(tempered) posterior invariant, or at least keep its first two moments (Liu-West):

* :class:`ExactGaussianMH`: independence Metropolis-Hastings with a Gaussian proposal fitted to
  the weighted cloud, whose target is a :class:`GaussianTarget`, the exact posterior of a model
  whose log-likelihood is quadratic in theta (a ``LinearObservation``) under a Gaussian drift.
* :class:`LiuWest`: shrink towards the weighted mean and jitter (Liu & West 2001); for any
  model, but in many dimensions the cloud's covariance loses a little at every move.
* :class:`ConditionalRandomWalkMH`: for the linearised proposal under a drift, random-walk MH
  on each particle's new value given its own previous one (any likelihood).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bcr_torch.support.checks import int_at_least, number_in
from bcr_torch.support.registry import Registry

from ._workspace import Workspace
from .errors import InferenceInputError

__all__ = ["ConditionalRandomWalkMH", "ExactGaussianMH", "GaussianTarget", "HistoryMH", "LiuWest",
           "Move", "MOVES"]


@dataclass(frozen=True)
class GaussianTarget:
    """A tempered Gaussian posterior in information form, per run.

    ``log pi(theta) = -theta^T A theta / 2 + b^T theta + const`` with
    ``A = prior_precision + power * lik_precision`` and ``b = prior_linear + power *
    lik_linear``: the prior is the exact predictive ``p(theta_t | y_{1:t-1})`` (the accumulated
    sufficient statistics widened by the drift), the likelihood that of the new observation.

    Attributes:
        prior_precision, lik_precision: `(*b, d, d)`; prior_linear, lik_linear: `(*b, d)`.
    """

    prior_precision: torch.Tensor
    prior_linear: torch.Tensor
    lik_precision: torch.Tensor
    lik_linear: torch.Tensor

    def at(self, power: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(A (*b, d, d), b (*b, d))`` at the tempering power `(*b,)`."""
        p = power.to(self.prior_linear.dtype)[..., None]
        return (self.prior_precision + p.unsqueeze(-1) * self.lik_precision,
                self.prior_linear + p * self.lik_linear)

    def rows(self, index: torch.Tensor, batch_dims: int) -> GaussianTarget:
        """The target of the flattened runs ``index`` (leading ``batch_dims`` dims flattened)."""
        def pick(x):
            return x.reshape(-1, *x.shape[batch_dims:])[index]

        return GaussianTarget(pick(self.prior_precision), pick(self.prior_linear),
                              pick(self.lik_precision), pick(self.lik_linear))


class Move:
    """Interface: ``move(particles, mean, tril, target, power, generator)``.

    Args:
        particles: `(*b, P, d)` the resampled cloud (equal weights).
        mean, tril: `(*b, d)`, `(*b, d, d)` weighted mean and Cholesky factor of the weighted
            covariance of the cloud before resampling.
        target: a :class:`GaussianTarget` or None (moves with ``needs_target`` get one).
        power: `(*b,)` the tempering power reached.
        generator: the filter's random stream.

    Returns the moved particles `(*b, P, d)`. A move whose ``writes_out`` is True also takes
    ``out=``, a tensor like ``particles`` (``particles`` itself, when the filter owns it) to
    write its result into: the filter then allocates no fresh cloud for it. The filter reads
    ``writes_out`` from the class that defines ``__call__``, so a subclass that overrides
    ``__call__`` is passed ``out=`` only if it declares ``writes_out = True`` itself.
    """

    needs_target = False
    writes_out = False
    name = "move"

    def __call__(self, particles, mean, tril, target, power, generator):
        raise NotImplementedError


class ExactGaussianMH(Move):
    """``steps`` independence Metropolis-Hastings sweeps with proposal ``N(mean, tril tril^T)``.

    Works in whitened coordinates ``z = L^-1 (theta - mean)``: with ``M = L^T A L`` and
    ``g = L^T (b - A mean)`` the log acceptance ratio needs only ``g^T z - z^T (M - I) z / 2``
    per particle, a d x d quadratic form in float32 on the float32 proposal draws. ``M - I`` is
    O(1) when the proposal fits the target (acceptance ~0.74 per sweep on the d = 24 point
    mass); float32 then perturbs a log ratio by ~1e-6 nats. A particle's new value
    ``mean + L z`` is formed once, after the last sweep, and only where a proposal was
    accepted; particles never accepted keep their exact values.
    """

    needs_target = True
    writes_out = True
    name = "exact-mh"

    def __init__(self, steps: int = 2):
        self.steps = int_at_least(steps, "mh_steps", 1)

    def __repr__(self):
        return f"ExactGaussianMH(steps={self.steps})"

    def __call__(self, particles, mean, tril, target, power, generator, out=None):
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        forms = _quadratic_forms(target, power, mean, tril)

        # The cloud-sized temporaries live in scratch buffers kept between calls (on the CPU):
        # a fresh one costs its page faults, more than its pass (inference/_workspace.py).
        # None of them leaves this call; the result is a fresh tensor, or ``out``.
        cpu = particles.device.type == "cpu"
        scratch = self._workspace() if cpu else None

        def take(tag, shape, dtype):
            return None if scratch is None else scratch.take(tag, shape, dtype)

        def log_ratio(z):  # log pi(mean + L z) - log q(mean + L z) + const, float64 (*b, P)
            product = torch.matmul(z, forms, out=take("product", (*z.shape[:-1], d + 1),
                                                      torch.float32))
            quad = torch.mul(product[..., :d], z, out=take("quad", z.shape, torch.float32))
            return (product[..., d] - 0.5 * quad.sum(-1)).to(torch.float64)

        current, wide = _whitened(particles, mean, tril, take)
        current, moved = self._sweeps(current, log_ratio, generator, take, particles.device)
        if wide is not None:  # the whitened float64 cloud is dead: its buffer takes L z's input
            wide = wide.view(*batch, num, d).copy_(current)
        else:
            wide = current.to(particles.dtype)
        # mean + L z: a kept buffer where the result goes to ``out`` (then it never leaves).
        runs = math.prod(batch)
        proposal = torch.baddbmm(_flat(mean.unsqueeze(-2), batch, 1), _flat(wide, batch, num),
                                 _flat(tril.transpose(-1, -2), batch, d),
                                 out=None if scratch is None or out is None else
                                 take("proposal", (runs, num, d), particles.dtype))
        proposal = proposal.reshape(*batch, num, d)
        return torch.where(moved[..., None], proposal, particles,
                           out=proposal if out is None else out)

    def _sweeps(self, current, log_ratio, generator, take, device):
        """:attr:`steps` independence MH sweeps on the whitened float32 cloud ``current``
        `(*b, P, d)` (written in place), proposals ``z ~ N(0, I)``; ``log_ratio(z)`` `(*b, P)`.
        Returns ``(current, moved (*b, P) bool)``: the particles accepted at least once."""
        batch, (num, d) = current.shape[:-2], current.shape[-2:]
        cpu = device.type == "cpu"
        current_log_ratio = log_ratio(current)
        moved = torch.zeros(*batch, num, dtype=torch.bool, device=device)
        for _ in range(self.steps):
            if cpu:
                noise = torch.randn((*batch, num, d), generator=generator, dtype=torch.float32,
                                    out=take("normals", (*batch, num, d), torch.float32))
            else:
                noise = torch.randn(*batch, num, d, generator=generator, dtype=torch.float32)
                noise = noise.to(device)
            proposal_log_ratio = log_ratio(noise)
            uniform = torch.rand(*batch, num, generator=generator, dtype=torch.float64)
            accept = uniform.to(device).log() < proposal_log_ratio - current_log_ratio
            torch.where(accept[..., None], noise, current, out=current)
            current_log_ratio = torch.where(accept, proposal_log_ratio, current_log_ratio)
            moved = moved | accept
        return current, moved

    def _workspace(self) -> Workspace:
        """This move's scratch buffers (made on first use: a move built by an earlier version
        and unpickled has none)."""
        scratch = getattr(self, "_scratch", None)
        if scratch is None:
            scratch = self._scratch = Workspace()
        return scratch


def _flat(x: torch.Tensor, batch, rows: int) -> torch.Tensor:
    """`(*b, rows, n)` -> `(prod(b), rows, n)`, broadcasting b to ``batch``."""
    return x.expand(*batch, rows, x.shape[-1]).reshape(-1, rows, x.shape[-1])


def _quadratic_forms(target, power, mean, tril) -> torch.Tensor:
    """``[M - I, g]`` `(*b, d, d + 1)` float32 for :class:`ExactGaussianMH`: ``M = L^T A L``
    and ``g = L^T (b - A mean)``, ``(A, b)`` the target at ``power``, L ``tril``."""
    prec, lin = target.at(power)
    d = mean.shape[-1]
    tril_t = tril.transpose(-1, -2)
    whitened_prec = tril_t @ prec @ tril
    excess = 0.5 * (whitened_prec + whitened_prec.transpose(-1, -2))
    excess = excess - torch.eye(d, dtype=excess.dtype, device=excess.device)
    grad = lin - (prec @ mean.unsqueeze(-1)).squeeze(-1)
    grad = tril_t @ grad.unsqueeze(-1)  # (*b, d, 1)
    return torch.cat([excess, grad], dim=-1).to(torch.float32)  # one matmul for both


def _whitened(particles, mean, tril, take):
    """``(current, wide)``: the cloud whitened, ``L^-1 (theta - mean)`` `(*b, P, d)` in float32,
    and the float64 buffer it was computed in (None off the CPU, where ``take`` gives none)."""
    batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
    # Whiten with an explicit L^-T (one d x d triangular solve per run, then one batched
    # matmul); solving for all P particles at once copies the cloud twice and is ~5x slower.
    eye = torch.eye(d, dtype=tril.dtype, device=tril.device).expand_as(tril)
    inv_tril_t = torch.linalg.solve_triangular(tril, eye, upper=False).transpose(-1, -2)
    # (x - mean) L^-T as x L^-T - mean L^-T: one cloud-sized temporary, not two (each
    # costs a pass plus its page faults, more than the arithmetic).
    runs = math.prod(batch)
    shift = -(mean.unsqueeze(-2) @ inv_tril_t)  # (*b, 1, d)
    wide = take("float64 cloud", (runs, num, d), particles.dtype)
    current = torch.baddbmm(_flat(shift, batch, 1), _flat(particles, batch, num),
                            _flat(inv_tril_t, batch, d), out=wide)
    narrow = take("current", (*batch, num, d), torch.float32)
    current = current.to(torch.float32).reshape(*batch, num, d) if narrow is None else \
        narrow.copy_(current.reshape(*batch, num, d))
    return current, wide


class LiuWest(Move):
    """Shrink each particle towards the weighted mean, ``a x + (1 - a) mean``, and jitter with
    ``N(0, (1 - a^2) C)``, C the weighted covariance before resampling: the cloud keeps its
    mean and covariance and regains distinct values. ``a = (3 delta - 1) / (2 delta)``.

    Args:
        discount: delta in (1/3, 1]; 1 disables the jitter (plain resampling).
    """

    name = "liu-west"

    def __init__(self, discount: float = 0.8):
        self.discount = number_in(discount, "discount", 1.0 / 3.0, 1.0, low_text="1/3")
        self.shrinkage = (3.0 * self.discount - 1.0) / (2.0 * self.discount)

    def __repr__(self):
        return f"LiuWest(discount={self.discount})"

    def __call__(self, particles, mean, tril, target, power, generator):
        if self.discount >= 1.0:
            return particles
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        a = self.shrinkage
        jitter_tril = math.sqrt(1.0 - a * a) * tril
        centre = ((1.0 - a) * mean).unsqueeze(-2)
        noise = torch.randn(*batch, num, d, generator=generator, dtype=torch.float32)
        noise = noise.to(device=particles.device, dtype=particles.dtype)
        return torch.baddbmm(
            (a * particles + centre).reshape(-1, num, d),
            noise.reshape(-1, num, d),
            jitter_tril.transpose(-1, -2).reshape(-1, d, d),
        ).reshape(*batch, num, d)


class HistoryMH(Move):
    """``steps`` sweeps of exact Metropolis-Hastings on the full-history posterior
    (:class:`~inference.history.HistoryTarget`), each an independence proposal from
    ``N(mean, tril tril^T)`` (the weighted cloud's fit before resampling) and then a random
    walk ``theta + (2.38 / sqrt(d)) L eps`` (Roberts & Rosenthal's scale), in theta itself.

    The prior is a density on the unconstrained theta, so the Cholesky transform's Jacobian
    never enters the ratio (it would, were the moves made in m). Both proposals leave the
    tempered target invariant exactly: the independence step moves the cloud as a whole onto
    the posterior where the fit is good, the random walk keeps mixing where it is not.
    """

    needs_target = True
    name = "history-mh"

    def __init__(self, steps: int = 2):
        self.steps = int_at_least(steps, "mh_steps", 1)

    def __repr__(self):
        return f"HistoryMH(steps={self.steps})"

    def __call__(self, particles, mean, tril, target, power, generator):
        batch, (num, d) = particles.shape[:-2], particles.shape[-2:]
        eye = torch.eye(d, dtype=tril.dtype, device=tril.device).expand_as(tril)
        inv_tril_t = torch.linalg.solve_triangular(tril, eye, upper=False).transpose(-1, -2)
        tril_t, centre = tril.transpose(-1, -2), mean.unsqueeze(-2)
        step = 2.38 / math.sqrt(d)

        def log_q(theta):  # the independence proposal's log density, up to a constant
            return -0.5 * ((theta - centre) @ inv_tril_t).square().sum(-1).to(torch.float64)

        def correlated_normals():  # L eps `(*b, P, d)`, drawn in float32 as the other moves
            noise = torch.randn(*batch, num, d, generator=generator, dtype=torch.float32)
            return noise.to(device=particles.device, dtype=particles.dtype) @ tril_t

        current, current_log_pi = particles, target.log_density(particles, power)

        def metropolis(proposal, log_correction):
            proposal_log_pi = target.log_density(proposal, power)
            log_ratio = torch.nan_to_num(proposal_log_pi - current_log_pi + log_correction,
                                         nan=-math.inf)  # a far-out proposal that overflows
            uniform = torch.rand(*batch, num, generator=generator, dtype=torch.float64)
            accept = uniform.to(log_ratio.device).log() < log_ratio
            return (torch.where(accept[..., None], proposal, current),
                    torch.where(accept, proposal_log_pi, current_log_pi))

        for _ in range(self.steps):
            proposal = centre + correlated_normals()
            current, current_log_pi = metropolis(proposal, log_q(current) - log_q(proposal))
            current, current_log_pi = metropolis(current + step * correlated_normals(), 0.0)
        return current


#: Moves by name, for configs (``move = "liu-west"``).
MOVES: Registry[type[Move]] = Registry("move", InferenceInputError,
                                      {"exact-mh": ExactGaussianMH, "history-mh": HistoryMH,
                                       "liu-west": LiuWest})


class ConditionalRandomWalkMH:
    """Metropolis-Hastings on ``theta_t`` given each particle's own ``theta_{t-1}``.

    After resampling a cloud drawn by a (linearised) proposal, each particle i keeps its
    ancestor's previous value ``prev_i`` and is moved by ``steps`` random-walk sweeps
    ``theta' = theta + scale * L eps`` (L the Cholesky factor of the cloud's covariance)
    targeting ``N(theta; prev_i, Omega) p(y_t | theta)``, the exact conditional posterior of
    the new value: any likelihood, no full history needed. Needs a drift (``Omega > 0``).

    Args:
        steps: sweeps (default 2); scale: random-walk step relative to the cloud's spread
            (default ``2.38 / sqrt(d)``, Roberts & Rosenthal's optimum for a Gaussian target).
    """

    name = "conditional-mh"

    def __init__(self, steps: int = 2, scale: float | None = None):
        int_at_least(steps, "mh_steps", 1)
        if scale is not None:
            scale = number_in(scale, "scale", 0.0, math.inf)
        self.steps, self.scale = steps, scale

    def __repr__(self):
        return f"ConditionalRandomWalkMH(steps={self.steps}, scale={self.scale})"

    def __call__(self, particles, previous, drift_tril, log_likelihood, proposal_tril,
                 generator):
        """particles, previous `(*b, P, d)`; drift_tril, proposal_tril `(*b, d, d)`;
        ``log_likelihood(theta (*b, P, d)) -> (*b, P)``. Returns the moved particles."""
        d = particles.shape[-1]
        scale = self.scale if self.scale is not None else 2.38 / math.sqrt(d)
        eye = torch.eye(d, dtype=drift_tril.dtype, device=drift_tril.device)
        inv_drift_t = torch.linalg.solve_triangular(
            drift_tril, eye.expand_as(drift_tril), upper=False).transpose(-1, -2)
        step_t = (scale * proposal_tril).transpose(-1, -2)

        def log_target(theta):
            white = (theta - previous) @ inv_drift_t
            return log_likelihood(theta) - 0.5 * white.square().sum(-1).to(torch.float64)

        current = log_target(particles)
        for _ in range(self.steps):
            noise = torch.randn(particles.shape, generator=generator, dtype=torch.float32)
            proposal = particles + noise.to(device=particles.device, dtype=particles.dtype) @ step_t
            candidate = log_target(proposal)
            uniform = torch.rand(current.shape, generator=generator, dtype=torch.float64)
            accept = uniform.to(current.device).log() < candidate - current  # the cloud's device
            particles = torch.where(accept[..., None], proposal, particles)
            current = torch.where(accept, candidate, current)
        return particles
