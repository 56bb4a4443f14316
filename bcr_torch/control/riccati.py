"""Batched, differentiable solver of the discrete algebraic Riccati equation (DARE).

    X = A^T X A - A^T X B (R + B^T X B)^{-1} B^T X A + Q,     K = (R + B^T X B)^{-1} B^T X A

so that ``u = -K x`` is the LQR feedback. The forward solve is the structure-preserving doubling
algorithm (SDA; Chu, Fan, Lin & Wang 2004), vectorised over the batch, polished by Newton steps
where its residual is above round-off, optionally replaced by Newton-Hewer refinement from a
warm start. Gradients come from the implicit function theorem
(one Stein solve per backward), never from unrolling the iteration.

Doubling needs (A, Q) detectable: with an unstable mode that Q does not see (A = 2, B = 1,
Q = 0) it stalls at a non-stabilizing solution (X = 0) although a stabilizing one exists
(X = 3, scipy's answer). So every element that fails (any status but OK) gets one retry:
doubling on ``Q + eps_reg I``, ``eps_reg = sqrt(eps) (||Q||_F + 1 / ||B R^-1 B^T||_F)``
(detectable by construction; ``1 / ||G||`` is the scale of X along an unseen unstable mode)
gives a stabilizing gain, and Newton-Hewer steps on the original Q from it converge to the
stabilizing solution where one exists (Hewer 1971), 2-3 steps here. The result replaces the
failure only where it verifies: Hewer converged within ``newton_iter``, relative residual
``<= residual_tol``, and a stability margin ``||(A - BK)^(2^k)||_F < 1/2`` for some k <= 30
(``1 - rho > 6e-10``, which round-off cannot fake). Elsewhere the original status stays:
unstabilizable systems (A = 2, B = 0; the regularised doubling diverges) and systems without
a stabilizing solution (an unobservable mode on the unit circle, A = 1, B = 1, Q = 0: the
Hewer gain tends to the marginal one, halving each step). The retry runs on the failed
elements only, so solved batches pay nothing for it.

Two backends run the same algorithm with the same statuses, tolerances and iteration counts:
a compiled CPU kernel (``bcr_torch::dare``, ``csrc/dare.cpp``, built on first use by
:mod:`bcr_torch.control.riccati_kernel`; its speed is in docs/riccati.md) for n, m <= 16, and the
vectorised torch path below (any size, any device, and the fallback when no compiler is
available). ``kernel="auto" | "cpp" | "torch"`` chooses per call; None takes the process
default (``BCR_RICCATI_BACKEND``, read once; see :mod:`bcr_torch.control.riccati_kernel`).

Hand-written because no maintained library does this: scipy's ``solve_discrete_are`` loops in
Python over a batch and is not differentiable.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import torch

from bcr_torch.control import riccati_kernel
from bcr_torch.control.stein import solve_stein
from bcr_torch.errors import InputError, SolverError
from bcr_torch.validation import (
    as_tensor,
    broadcast_batch,
    check_all_finite,
    check_matrix,
    check_psd,
    int_at_least,
    number_in,
)


class DareStatus(enum.IntEnum):
    """Why an element of a batched solve is (not) ``ok``."""

    OK = 0
    NOT_CONVERGED = 1  # iteration budget spent
    NON_FINITE = 2  # the iteration diverged (unstabilizable, or numerically broken)
    NOT_STABILIZING = 3  # converged, but rho(A - B K) >= 1, and the regularised retry failed
    #                      (e.g. an unobservable mode on the unit circle)
    LARGE_RESIDUAL = 4  # converged, but the relative residual exceeds ``residual_tol``


@dataclass(frozen=True)
class DareSolution:
    """Result of :func:`solve_dare` for a batch.

    Attributes:
        X: `(*batch, n, n)` stabilizing solution (meaningless where ``ok`` is False).
        K: `(*batch, m, n)` LQR gain ``(R + B^T X B)^{-1} B^T X A``; ``u = -K x``.
        ok: `(*batch)` bool, True where X is a verified stabilizing solution.
        status: `(*batch)` int64 :class:`DareStatus` codes.
        residual: `(*batch)` relative residual ``||DARE(X)|| / (||Q|| + ||A^T X A|| + ||X||)``.
        iterations: `(*batch)` int64 doubling plus Newton steps the element took.
    """

    X: torch.Tensor
    K: torch.Tensor
    ok: torch.Tensor
    status: torch.Tensor
    residual: torch.Tensor
    iterations: torch.Tensor

    @property
    def num_failed(self) -> int:
        return int((~self.ok).sum())


def solve_dare(
    A: torch.Tensor,
    B: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    *,
    X0: torch.Tensor | None = None,
    K0: torch.Tensor | None = None,
    max_iter: int = 100,
    newton_iter: int = 8,
    tol: float | None = None,
    residual_tol: float | None = None,
    validate: bool = True,
    throw: bool = False,
    kernel: str | None = None,
) -> DareSolution:
    """Solve a batch of DAREs; failures are flagged per element, never silent.

    Args:
        A: `(*batch, n, n)` state matrix.
        B: `(*batch, n, m)` input matrix.
        Q: `(*batch, n, n)` symmetric positive semi-definite state cost.
        R: `(*batch, m, m)` symmetric positive definite input cost.
            Leading dims of A, B, Q, R broadcast like torch; all share one floating dtype
            (float64 recommended; float32 works for well-conditioned problems).
        X0: optional `(*batch, n, n)` warm start (e.g. the previous step's solution); it is
            turned into a gain ``K0`` and refined by Newton-Hewer steps.
        K0: optional `(*batch, m, n)` warm-start gain; used as is (takes precedence over X0).
            Elements whose warm start is not stabilizing, or whose Newton steps do not
            converge within ``newton_iter``, are re-solved from scratch by doubling.
        max_iter: doubling steps at most (about 31 suffice within 1e-8 of the unit circle).
        newton_iter: Newton steps at most, when warm-started and when polishing.
        tol: convergence tolerance (default ``sqrt(eps)``). Doubling stops an element when
            ``||A_k||_F <= tol``; since ``0 <= X - X_k <= A_k^T X A_k`` its relative error is
            then below ``tol^2`` whatever the scaling of Q (docs/riccati.md: against scipy).
            Newton steps (warm start, polish) stop when the step is below ``tol`` relative
            to X, which by quadratic convergence leaves an error of about ``tol^2``.
        residual_tol: largest accepted relative residual (default ``sqrt(eps)``). Elements
            whose residual exceeds ``min(eps^0.75, residual_tol)`` (round-off; happens for
            ill-conditioned Q or cheap control, R/Q <= 1e-10) or that fail verification get
            up to ``newton_iter`` Newton steps from the doubling result; these replace it
            only where they verify with a smaller residual, and count in ``iterations``.
            Elements that still fail get one regularised retry (module docstring: doubling
            on ``Q + eps_reg I``, then up to ``newton_iter`` Newton-Hewer steps on Q), kept
            where it verifies with a stability margin; its steps count in ``iterations``.
        validate: check shapes, finiteness and (semi-)definiteness of Q and R. Shapes and
            dtypes are always checked; turn the rest off in hot loops with trusted inputs.
        throw: raise :class:`SolverError` if any element is not ``ok``.
        kernel: ``"auto"`` (the compiled kernel for CPU inputs with n, m <= 16, else torch),
            ``"cpp"`` (the same, raising if the kernel cannot be built), ``"torch"`` (never
            the kernel), or None for the process default (``BCR_RICCATI_BACKEND``, read once;
            ``auto`` when unset). Both paths give the same statuses and numbers to round-off.

    Returns:
        :class:`DareSolution` with X `(*batch, n, n)`, K `(*batch, m, n)`, ok `(*batch)`.
        ``X`` and ``K`` are differentiable in A, B, Q, R through the implicit adjoint; the
        gradient contribution of elements that are not ``ok`` is zero.

    Example:
        >>> A = torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=torch.float64)
        >>> B = torch.tensor([[0.0], [0.1]], dtype=torch.float64)
        >>> sol = solve_dare(A, B, torch.eye(2, dtype=A.dtype), torch.eye(1, dtype=A.dtype))
        >>> bool(sol.ok)
        True
    """
    _check_options(max_iter, newton_iter, tol, residual_tol)
    if X0 is None and K0 is None and not throw:
        fast = _fast_path(A, B, Q, R, kernel, max_iter, newton_iter, tol, residual_tol,
                          validate)
        if fast is not None:
            return fast
    A, B, Q, R, X0, K0, batch = _check_inputs(A, B, Q, R, X0, K0)
    n, m = B.shape[-2:]
    args = dict(max_iter=max_iter, newton_iter=newton_iter, tol=tol, residual_tol=residual_tol,
                validate=validate)
    if _kernel_applies(kernel, A, n, m):
        X, K, status, residual, iters = _solve_kernel(A, B, Q, R, X0, K0, batch, **args)
    else:
        X, K, status, residual, iters = _solve_torch(A, B, Q, R, X0, K0, batch, **args)
    ok = status == 0

    if any(t.requires_grad for t in (A, B, Q, R)):
        # One flat batch (N, ., .); Q and R symmetrised so that their gradients are symmetric.
        A, B, Q, R = (t.expand(*batch, *t.shape[-2:]).reshape(-1, *t.shape[-2:])
                      for t in (A, B, Q, R))
        Q, R = 0.5 * (Q + Q.mT), 0.5 * (R + R.mT)
        X = _ImplicitDare.apply(A, B, Q, R, X, ok)
        K = _gain(A, B, R, X)[0]

    def unflat(t, *core):
        return t.reshape((*batch, *core))

    result = DareSolution(X=unflat(X, n, n), K=unflat(K, m, n), ok=unflat(ok),
                          status=unflat(status), residual=unflat(residual),
                          iterations=unflat(iters))
    if throw and not bool(ok.all()):
        counts = {s.name: int((status == s).sum()) for s in DareStatus if s != DareStatus.OK}
        raise SolverError(f"solve_dare failed for {int((~ok).sum())} of {ok.numel()} "
                          f"elements: {', '.join(f'{k}={v}' for k, v in counts.items() if v)}")
    return result


def _solve_torch(A, B, Q, R, X0, K0, batch, *, max_iter, newton_iter, tol, residual_tol,
                 validate):
    """The pure-torch solve, vectorised over the flat batch; returns flat, detached
    ``(X, K, status, residual, iterations)``."""
    if validate:
        check_all_finite({"A": A, "B": B, "Q": Q, "R": R, "X0": X0, "K0": K0})
        check_psd(Q, "Q", strict=False)
        check_psd(R, "R", strict=True)
    n, m = B.shape[-2:]
    eps = torch.finfo(A.dtype).eps
    tol = eps**0.5 if tol is None else tol
    residual_tol = eps**0.5 if residual_tol is None else residual_tol
    polish_tol = min(eps**0.75, residual_tol)
    with torch.no_grad():
        # One flat batch (N, ., .) inside: batched BLAS calls need 3-D operands.
        Ad, Bd, Qd, Rd = (t.detach().expand(*batch, *t.shape[-2:]).reshape(-1, *t.shape[-2:])
                          for t in (A, B, Q, R))
        if K0 is None and X0 is not None:
            K0 = _gain(Ad, Bd, Rd, X0.detach().expand(*batch, n, n).reshape(-1, n, n))[0]
        if K0 is not None:
            K0 = K0.detach().expand(*batch, m, n).reshape(-1, m, n)
            X, iters, converged = _newton_hewer(Ad, Bd, Qd, Rd, K0, newton_iter, tol)
            finite = torch.isfinite(X.square().sum((-2, -1)))
            cold = ~converged
            if bool(cold.any()):
                X_s, it_s, conv_s, fin_s = _sda(Ad[cold], Bd[cold], Qd[cold], Rd[cold],
                                                max_iter, tol, residual_tol)
                X[cold], iters[cold], converged[cold], finite[cold] = X_s, it_s, conv_s, fin_s
        else:
            X, iters, converged, finite = _sda(Ad, Bd, Qd, Rd, max_iter, tol, residual_tol)
        K, residual, stable = _verify(Ad, Bd, Qd, Rd, X)
        _polish(Ad, Bd, Qd, Rd, X, K, residual, stable, converged & finite, iters, newton_iter,
                tol, residual_tol, polish_tol)
        status = _status(converged, finite, stable, residual, residual_tol)
        # Doubling needs detectability (an unstable mode unseen by Q leaves it at a
        # non-stabilizing fixed point); failed elements get one retry that does not.
        failed = (status != 0).nonzero().squeeze(-1)
        if failed.numel():
            X_r, K_r, res_r, it_r, good = _retry_regularised(
                Ad[failed], Bd[failed], Qd[failed], Rd[failed], max_iter, newton_iter, tol,
                residual_tol)
            idx = failed[good]
            X[idx], K[idx], residual[idx], status[idx] = X_r[good], K_r[good], res_r[good], 0
            iters[idx] += it_r[good]
    return X, K, status, residual, iters


def _status(converged, finite, stable, residual, residual_tol):
    """`(N)` int64 DareStatus codes. Later codes win: a non-finite element is reported as
    such, not as "large residual"."""
    status = torch.where(residual > residual_tol, int(DareStatus.LARGE_RESIDUAL), 0)
    status = torch.where(stable, status, int(DareStatus.NOT_STABILIZING))
    status = torch.where(converged, status, int(DareStatus.NOT_CONVERGED))
    return torch.where(finite, status, int(DareStatus.NON_FINITE))


def _polish(A, B, Q, R, X, K, residual, stable, eligible, iters, newton_iter, tol,
            residual_tol, polish_tol):
    """Newton polish of candidate solutions, in place (all flat, `(N, ...)`).

    Where a candidate (``eligible``: converged and finite) fails verification or its residual
    is above round-off (ill-conditioned W = I + G H: large cond(Q), cheap control), Newton
    steps from it polish it; they replace X, K, residual, stable and add to ``iters`` only
    where the result verifies with a smaller residual.
    """
    fix = eligible & ~(stable & (residual <= polish_tol))
    if bool(fix.any()):
        X_f, steps = _refine(A[fix], B[fix], Q[fix], R[fix], X[fix], newton_iter, tol)
        K_f, res_f, stab_f = _verify(A[fix], B[fix], Q[fix], R[fix], X_f)
        good = stab_f & (res_f <= residual_tol) & ~(stable[fix] & (res_f >= residual[fix]))
        idx = fix.nonzero().squeeze(-1)[good]
        X[idx], K[idx], residual[idx], stable[idx] = X_f[good], K_f[good], res_f[good], True
        iters[idx] += steps[good]


def _regularisation(B, Q, R):
    """`(N)` ``eps_reg = sqrt(eps) (||Q||_F + 1 / ||B R^-1 B^T||_F)`` (inf where B R^-1 B^T = 0).

    ``1 / ||G||`` is the scale of X along an unstable mode that Q does not see (scalar:
    X = (a^2 - 1) / g), ``||Q||`` its scale along the others, so ``Q + eps_reg I`` perturbs
    the solution by about ``sqrt(eps)`` relative while making every mode detectable.
    """
    G = B @ torch.linalg.solve(R, B.mT)
    G = 0.5 * (G + G.mT)
    g = torch.linalg.matrix_norm(G)
    scale = torch.linalg.matrix_norm(Q) + 1 / g
    return torch.finfo(Q.dtype).eps ** 0.5 * scale


# The retry's stability margin: ||Acl^(2^k)||_F < 1/2 for some k <= 30, 1 - rho > 6e-10.
_RETRY_MARGIN = (31, 0.5)


def _retry_regularised(A, B, Q, R, max_iter, newton_iter, tol, residual_tol):
    """Second chance for failed elements (flat, `(N, ., .)`), for systems that are
    stabilizable but not detectable through Q.

    Doubling on ``Q + eps_reg I`` (:func:`_regularisation`; detectable by construction) gives
    a stabilizing gain; Newton-Hewer steps on the original Q from it converge to the
    stabilizing solution when one exists (Hewer 1971: from any stabilizing gain, monotonically,
    quadratically near it; here 2-3 steps, the gain being sqrt(eps)-close). Where there is
    none the retry fails by itself: unstabilizable systems make the regularised doubling
    diverge; an unobservable mode on the unit circle (A = 1, B = 1, Q = 0) makes the Hewer
    steps converge only linearly towards a closed loop with rho = 1 (the gain halves every
    step), so they never meet the relative step test within ``newton_iter``; where they do
    (coupled modes can drive that gain to round-off), the stability margin
    (:data:`_RETRY_MARGIN`) rejects the marginal closed loop.

    Returns ``(X, K, residual, iterations, good)``; ``good`` `(N)` bool marks the elements
    whose result verifies (Newton-Hewer converged, residual <= residual_tol, and
    ``||(A - BK)^(2^k)||_F < 1/2`` for some k <= 30).
    """
    Q_reg = Q + _regularisation(B, Q, R)[:, None, None] * torch.eye(
        Q.shape[-1], dtype=Q.dtype, device=Q.device)
    X_reg, it_reg, conv_reg, fin_reg = _sda(A, B, Q_reg, R, max_iter, tol, residual_tol)
    start = conv_reg & fin_reg
    K_reg = _gain(A, B, R, torch.where(start[:, None, None], X_reg, 0.0))[0]
    X, it_nh, conv_nh = _newton_hewer(A, B, Q, R, K_reg, newton_iter, tol)
    iters = it_reg + it_nh
    eligible = start & conv_nh
    X = torch.where(eligible[:, None, None], X, 0.0)  # keep non-finite values out of LAPACK
    K, residual, stable = _verify(A, B, Q, R, X)
    # Always polished (threshold 0): these elements are few, and the Stein solves inside the
    # Hewer steps stop at a relative term of tol, leaving residuals of ~1e-12.
    _polish(A, B, Q, R, X, K, residual, stable, eligible, iters, newton_iter, tol, residual_tol,
            0.0)
    good = eligible & stable & (residual <= residual_tol)
    if bool(good.any()):  # and a stability margin that round-off cannot fake
        good[good.clone()] = _stable_by_squaring(A[good] - B[good] @ K[good], *_RETRY_MARGIN)
    return X, K, residual, iters, good


# --------------------------------------------------------------------------- compiled kernel
_EPS64 = torch.finfo(torch.float64).eps
_SQRT_EPS64 = _EPS64**0.5


def _fast_path(A, B, Q, R, kernel, max_iter, newton_iter, tol, residual_tol, validate):
    """The compiled solve called directly for canonical inputs, or None for the general path.

    Canonical: four plain contiguous float64 CPU tensors without gradients (no subclass, no
    dispatch keys beyond a dense tensor's, such as a negative or conjugate view; an
    ``nn.Parameter`` counts as plain), each `(n, n)`, `(n, m)`, `(n, n)`, `(m, m)` (one
    system) or `(N, ., .)` with Q and R `(N, ., .)` or shared, n, m <= 16, and the kernel
    applies (``riccati_kernel.applies``). One call into the kernel's pybind11 binding
    (``dare_canonical`` in csrc/dare.cpp) tests all that and solves, without the GIL:
    the shape work of :func:`_check_inputs`, the reshapes and the dispatcher's handling of
    the operator's arguments are what a small solve would otherwise spend its time on. The
    value checks (finiteness, symmetry, definiteness) run inside the kernel as on the general
    path; an input that fails them goes the general way, which raises the same error as always.
    """
    module = riccati_kernel.KERNEL.module
    if module is None:  # not loaded in this process: built only for inputs it would take
        if not _kernel_would_take(A, B, Q, R, kernel):
            return None
        module = riccati_kernel.KERNEL.module
    elif not riccati_kernel.applies(kernel):  # the choice: kernel="torch", or a default of it
        return None
    solved = None if module is None else module.dare_canonical(
        A, B, Q, R, max_iter, newton_iter, _SQRT_EPS64 if tol is None else tol,
        _SQRT_EPS64 if residual_tol is None else residual_tol, validate)
    return None if solved is None else DareSolution(*solved)


def _kernel_would_take(A, B, Q, R, kernel) -> bool:
    """The canonical-input test in Python, for a call before the kernel is loaded: only such
    inputs trigger its build (and its warnings, or ``kernel="cpp"``'s error where it fails);
    once loaded, the binding tests them itself."""
    for t in (A, B, Q, R):
        if type(t) is not torch.Tensor or not t.is_contiguous():
            return False
    dims = A.dim()
    if dims not in (2, 3) or B.dim() != dims:
        return False
    N = A.shape[0] if dims == 3 else 1
    if N == 0 or (dims == 3 and B.shape[0] != N) or any(
            not (t.dim() == 2 or (dims == 3 and t.dim() == 3 and t.shape[0] == N))
            for t in (Q, R)):
        return False
    n, m = B.shape[-2], B.shape[-1]
    fits = A.shape[-2:] == (n, n) and Q.shape[-2:] == (n, n) and R.shape[-2:] == (m, m) \
        and 0 < min(n, m) and max(n, m) <= riccati_kernel.MAX_SIZE
    return riccati_kernel.applies(kernel, A, B, Q, R, fits=fits)


def _kernel_applies(kernel, A, n, m) -> bool:
    """The kernel takes CPU inputs of any float dtype (it solves in float64) with n, m <= 16,
    and runs around the implicit adjoint where gradients are needed."""
    return riccati_kernel.applies(kernel, A, fits=max(n, m) <= riccati_kernel.MAX_SIZE,
                                  float64=False, gradients=True)


def _solve_kernel(A, B, Q, R, X0, K0, batch, *, max_iter, newton_iter, tol, residual_tol,
                  validate):
    """The compiled solve (``bcr_torch::dare``), same algorithm and statuses as
    :func:`_solve_torch`; returns flat ``(X, K, status, residual, iterations)``.

    It computes in float64 with float64's default tolerances whatever the input dtype (a
    float32 input is solved in float64 and X, K, residual cast back); the input checks use
    the input dtype's round-off, as on the torch path. They run inside the kernel in the same
    pass (finiteness, symmetry, Cholesky definiteness); only a failure costs Python time.
    """
    N = math.prod(batch)

    def flat(t):  # (N or 1, r, c) contiguous float64 views where possible: no broadcast copy
        core = t.shape[-2:]
        lead = t.shape[:-2]
        if lead != batch and math.prod(lead) != 1:
            t = t.expand(*batch, *core)
        return t.detach().reshape(-1, *core).to(torch.float64).contiguous()

    eps = torch.finfo(torch.float64).eps
    X, K, status, residual, iters, invalid = torch.ops.bcr_torch.dare(
        flat(A), flat(B), flat(Q), flat(R), None if X0 is None else flat(X0),
        None if K0 is None else flat(K0), N, max_iter, newton_iter,
        eps**0.5 if tol is None else tol, eps**0.5 if residual_tol is None else residual_tol,
        validate, torch.finfo(A.dtype).eps)
    if validate and bool(invalid.any()):
        bits = 0
        for value in torch.unique(invalid).tolist():
            bits |= value
        _raise_invalid(bits, A, B, Q, R, X0, K0)
    if A.dtype != torch.float64:
        X, K, residual = X.to(A.dtype), K.to(A.dtype), residual.to(A.dtype)
    return X, K, status, residual, iters


# The kernel's input-check bits (csrc/dare.cpp, enum Invalid).
_NONFINITE_BITS = {"A": 1, "B": 2, "Q": 4, "R": 8, "X0": 256, "K0": 512}
_Q_ASYMMETRIC, _Q_NOT_PSD, _R_ASYMMETRIC, _R_NOT_PD = 16, 32, 64, 128


def _raise_invalid(bits, A, B, Q, R, X0, K0):
    """Raise the InputError of the torch path for the kernel's check bits (same order, and
    the same message, computed on this failure path only)."""
    tensors = {"A": A, "B": B, "Q": Q, "R": R, "X0": X0, "K0": K0}
    for name, bit in _NONFINITE_BITS.items():
        if bits & bit:
            raise InputError(f"{name} has non-finite entries (nan or inf)")
    for name, asym, indef, strict in (("Q", _Q_ASYMMETRIC, _Q_NOT_PSD, False),
                                      ("R", _R_ASYMMETRIC, _R_NOT_PD, True)):
        if bits & (asym | indef):
            check_psd(tensors[name], name, strict=strict)  # raises with the details
            kind = "positive definite" if strict else "symmetric positive semi-definite"
            raise InputError(f"{name} must be {kind} (within round-off)")


def lqr_gain(A, B, Q, R, **kwargs) -> tuple[torch.Tensor, torch.Tensor]:
    """Convenience: ``(K, ok)`` of :func:`solve_dare`; ``u = -K x``. Same arguments."""
    sol = solve_dare(A, B, Q, R, **kwargs)
    return sol.K, sol.ok


def solve_dare_trusted(A: torch.Tensor, B: torch.Tensor, Q: torch.Tensor, R: torch.Tensor, *,
                       max_iter: int = 100, kernel: str | None = None) -> DareSolution:
    """:func:`solve_dare` with ``validate=False`` for a controller's hot loop: the compiled
    op directly (:func:`solve_dare`'s fast path, without its value checks).

    Args:
        A: `(N, n, n)`, B: `(N, n, m)`; Q: `(n, n)` or `(N, n, n)`, R: `(m, m)` or
            `(N, m, m)`; float64, CPU, the caller's checked inputs (values not re-checked).
        max_iter, kernel: as in :func:`solve_dare`.

    Returns:
        The :class:`DareSolution` of ``solve_dare(A, B, Q, R, validate=False,
        max_iter=max_iter)``, the same numbers. Inputs the compiled kernel does not take
        (other dtypes or devices, n or m > 16, gradients) go through :func:`solve_dare`.
    """
    fast = _fast_path(A, B, Q, R, kernel, max_iter, 8, None, None, False)
    if fast is not None:
        return fast
    return solve_dare(A, B, Q, R, validate=False, max_iter=max_iter, kernel=kernel)


# --------------------------------------------------------------------------- input checks
def _check_options(max_iter, newton_iter, tol, residual_tol) -> None:
    """The iteration budgets and tolerances, or an error naming the one that is wrong: a
    budget of 0 or a NaN tolerance would otherwise fail every element (or, for
    ``residual_tol``, pass every one) without saying why."""
    # The defaults pass one cheap test first: this runs before every (fast-path) solve.
    if type(max_iter) is not int or max_iter < 1:
        int_at_least(max_iter, "max_iter", 1)
    if type(newton_iter) is not int or newton_iter < 0:
        int_at_least(newton_iter, "newton_iter", 0)
    if tol is not None:
        number_in(tol, "tol", 0.0, math.inf)
    if residual_tol is not None:
        number_in(residual_tol, "residual_tol", 0.0, math.inf)


def _check_inputs(A, B, Q, R, X0, K0):
    """Check types, shapes and dtypes (no tensor ops: cheap) or raise naming the culprit;
    the value checks (finiteness, definiteness) are the backends' own."""
    A, B, Q, R = (as_tensor(t, name) for name, t in (("A", A), ("B", B), ("Q", Q), ("R", R)))
    check_matrix(A, "A", None, None, ("n", "n"))
    n = A.shape[-1]
    if A.shape[-2] != n:
        raise InputError(f"A must be square, shape (*batch, n, n), got {tuple(A.shape)}")
    check_matrix(B, "B", n, None, ("n", "m"))
    m = B.shape[-1]
    if n == 0 or m == 0:
        raise InputError(f"A, B: expected at least one state and one input (n, m >= 1), got "
                         f"shapes {tuple(A.shape)} and {tuple(B.shape)}")
    check_matrix(Q, "Q", n, n)
    check_matrix(R, "R", m, m)
    tensors = {"A": A, "B": B, "Q": Q, "R": R}
    starts = {"X0": X0, "K0": K0}
    for name, t in starts.items():
        if t is not None:
            t = starts[name] = as_tensor(t, name)
            check_matrix(t, name, *((n, n) if name == "X0" else (m, n)))
            tensors[name] = t
    X0, K0 = starts["X0"], starts["K0"]
    dtypes = {t.dtype for t in tensors.values()}
    if len(dtypes) > 1:
        desc = ", ".join(f"{k} {v.dtype}" for k, v in tensors.items())
        raise InputError(f"A, B, Q, R (and warm starts) must share one dtype, got {desc}")
    batch = broadcast_batch(tensors)
    return A, B, Q, R, X0, K0, batch


# --------------------------------------------------------------------------- algorithms
def _gain(A, B, R, X):
    """``K = (R + B^T X B)^{-1} B^T X A`` `(N, m, n)`, and ``B^T X A`` for reuse."""
    BtX = B.mT @ X
    BtXA = BtX @ A
    return torch.linalg.solve(R + BtX @ B, BtXA), BtXA


def _sda(A, B, Q, R, max_iter, tol, res_tol):
    """Structure-preserving doubling, vectorised; returns ``(X, iterations, converged, finite)``.

    All arguments are flat, `(N, ., .)`. The iteration:
    A_0 = A, G_0 = B R^-1 B^T, H_0 = Q;  W = I + G H;
    A' = A W^-1 A,  G' = G + A W^-1 G A^T,  H' = H + A^T H W^-1 A;  H -> X quadratically.

    Convergence is judged on A_k, not on the change of H: ``0 <= X - H_k <= A_k^T X A_k``, so
    ``||A_k||_F <= tol`` bounds the relative error of H_k by ``tol^2`` whatever the scaling of
    Q. (A relative change of H is blind to the small directions of an ill-conditioned Q: with
    cond(Q) = 1e10 it stopped after one step, far from X.) An element whose H stops moving
    (relative change <= tol) while A_k grows past ``1/tol`` and whose relative residual is
    below ``res_tol`` has found a fixed point that is not stabilizing (e.g. X = 0 for the
    undetectable A = 2, B = 1, Q = 0); it stops there and the verification flags it. (Without
    the residual, a large H that barely moves in relative terms would pass for one.)

    A stopped element is frozen by zeroing its A_k (then H and G stop moving, and A_k cannot
    sink into slow denormals); a diverged one turns non-finite and stays so. Neither touches
    the others, and freezing by a multiply is cheaper than compacting the batch, since at these
    sizes every tensor op costs microseconds of dispatch whatever it computes.
    """
    n = A.shape[-1]
    eye = torch.eye(n, dtype=A.dtype, device=A.device)
    Ak, Hk = A, Q
    Gk = B @ torch.linalg.solve(R, B.mT)
    Gk = 0.5 * (Gk + Gk.mT)
    iters = torch.zeros(A.shape[0], dtype=torch.int64, device=A.device)
    live = torch.ones(A.shape[0], dtype=torch.bool, device=A.device)
    tol2 = tol * tol
    for _ in range(max_iter):
        # W = I + G H is built as its transpose I + H G (G, H symmetric) and the right-hand
        # side [A, G] as [A^T; G]: both then are column-major views, LAPACK's own layout,
        # which saves the transposing copies that dominate LU at these sizes.
        W = torch.baddbmm(eye, Hk, Gk).mT
        rhs = torch.cat([Ak.mT, Gk], dim=-2).mT
        sol, _ = torch.linalg.solve_ex(W, rhs)
        WA, WG = sol[..., :n], sol[..., n:]
        dH = Ak.mT @ (Hk @ WA)
        # H and G are kept exactly symmetric: W is built from them transposed (above), and
        # with cond(W) ~ 1e11 (cond(Q) = 1e10) their round-off asymmetry cost 4-7 digits.
        Hk = Hk + dH
        Hk = 0.5 * (Hk + Hk.mT)
        iters += live
        Gk = torch.baddbmm(Gk, Ak @ WG, Ak.mT)
        Gk = 0.5 * (Gk + Gk.mT)
        Ak = Ak @ WA
        a2 = Ak.square().sum((-2, -1))
        h2 = Hk.square().sum((-2, -1))
        stalled = live & (dH.square().sum((-2, -1)) <= tol2 * h2) & (a2 * tol2 >= 1)
        if bool(stalled.any()):  # rare: only then is the residual worth its cost
            Xs = Hk[stalled]
            stalled[stalled.clone()] = _residual(A[stalled], B[stalled], Q[stalled],
                                                 R[stalled], 0.5 * (Xs + Xs.mT))[0] <= res_tol
        # nan compares False, so a diverged element stops being live here too.
        live = live & (a2 > tol2) & ~stalled & torch.isfinite(h2)
        if not bool(live.any()):
            break
        Ak = Ak * live[:, None, None].to(Ak.dtype)
    X = 0.5 * Hk + 0.5 * Hk.mT
    # An overflowing norm counts as divergence: entries beyond ~1e154 are garbage anyway.
    finite = torch.isfinite(X.square().sum((-2, -1)))
    return X, iters, ~live & finite, finite


def _refine(A, B, Q, R, X, max_iter, tol):
    """Newton steps in defect-correction form from a doubling result (flat, `(N, ., .)`).

    ``X <- X + E`` with ``E = Acl^T E Acl + DARE(X)``, ``Acl = A - B K(X)``: the Newton step
    of the DARE, solved for the small correction so that the result is accurate to the
    residual's round-off. It repairs what doubling loses when W = I + G H is ill-conditioned
    (cheap control, R/Q <= 1e-10: doubling alone stalls at a relative residual of 1e-7).
    Stops an element when ``||E||_F <= tol ||X||_F`` (quadratic convergence: the result is
    then accurate to about ``tol^2``) or when its closed loop is not stable (Stein fails).
    Returns ``(X, steps)`` with steps `(N)` int64.
    """
    steps = torch.zeros(A.shape[0], dtype=torch.int64, device=A.device)
    live = torch.ones(A.shape[0], dtype=torch.bool, device=A.device)
    for _ in range(max_iter):
        K, BtXA = _gain(A, B, R, X)
        res = A.mT @ X @ A - BtXA.mT @ K + Q - X
        E, stein_ok = solve_stein((A - B @ K).mT, 0.5 * (res + res.mT))
        live = live & stein_ok
        X = torch.where(live[:, None, None], X + E, X)
        steps += live
        live = live & (E.square().sum((-2, -1)) > tol * tol * X.square().sum((-2, -1)))
        if not bool(live.any()):
            break
    return X, steps


def _newton_hewer(A, B, Q, R, K, max_iter, tol):
    """Newton-Hewer policy iteration from a gain K: `(X, iterations, converged)`.

    Each step solves the Stein equation ``X = Acl^T X Acl + Q + K^T R K`` for the current
    closed loop and improves K. Converges quadratically from a stabilizing K; an element whose
    closed loop is not stable makes the Stein solve fail and is reported as not converged.
    """
    batch = A.shape[:-2]
    X = torch.zeros_like(Q)
    converged = torch.zeros(batch, dtype=torch.bool, device=A.device)
    failed = torch.zeros_like(converged)
    iters = torch.zeros(batch, dtype=torch.int64, device=A.device)
    for _ in range(max_iter):
        Acl = A - B @ K
        X_new, stein_ok = solve_stein(Acl.mT, Q + K.mT @ R @ K, tol=tol)
        active = ~converged & ~failed
        failed = failed | (active & ~stein_ok)
        active = active & stein_ok
        small = (X_new - X).square().sum((-2, -1)) <= tol * tol * X_new.square().sum((-2, -1))
        X = torch.where(active[..., None, None], X_new, X)
        K = torch.where(active[..., None, None], _gain(A, B, R, X)[0], K)
        iters = iters + active.long()
        converged = converged | (active & small)
        if bool((converged | failed).all()):
            break
    return X, iters, converged


def _verify(A, B, Q, R, X):
    """Gain, relative residual and closed-loop stability of a candidate X (flat, `(N, ., .)`).

    Returns ``(K, residual, stable)``: K `(N, m, n)`; residual `(N)` is
    ``||A^T X A - A^T X B K + Q - X||_F / (||Q|| + ||A^T X A|| + ||X||)`` (inf if non-finite);
    stable `(N)` bool is ``rho(A - B K) < 1``.

    Stability's fast path is a Lyapunov certificate: if ``X > 0`` and ``X - Acl^T X Acl > 0``
    (both with a round-off margin, checked by one batched Cholesky) then ``rho(Acl) < 1``.
    Where it is inconclusive (singular X, as for undetectable systems) repeated squaring of
    Acl decides (:func:`_stable_by_squaring`), on those elements only, with the margin
    :data:`_RETRY_MARGIN` (``1 - rho > ~6e-10``): a closed loop on the unit circle (Q = 0 on
    a rotation leaves X = 0, K = 0) is never reported stable because round-off put its
    computed eigenvalues a hair inside.
    """
    N, n = X.shape[0], X.shape[-1]
    eps = torch.finfo(X.dtype).eps
    residual, K, XA = _residual(A, B, Q, R, X)
    finite = torch.isfinite(residual)

    Acl = A - B @ K
    D = X - Acl.mT @ (XA - X @ B @ K)  # X - Acl^T X Acl
    margin = (100 * n * eps) * X.abs().amax((-2, -1))
    pair = torch.cat([X, 0.5 * (D + D.mT)]) - margin.repeat(2)[:, None, None] * torch.eye(
        n, dtype=X.dtype, device=X.device)
    pair = torch.where(torch.isfinite(pair), pair, 0.0)  # keep LAPACK away from nan
    _, info = torch.linalg.cholesky_ex(pair)
    stable = finite & (info[:N] == 0) & (info[N:] == 0)
    unsure = finite & ~stable
    if bool(unsure.any()):  # with a margin: a loop on the unit circle never passes
        stable[unsure] = _stable_by_squaring(Acl[unsure], *_RETRY_MARGIN)
    return K, residual, stable


def _stable_by_squaring(P, squarings=64, bound=1.0):
    """`(N)` bool: a certificate of ``rho(P) < 1``, some ``||P^(2^k)||_F < bound`` with
    ``k < squarings``.

    Rigorous where True (``rho(P)^(2^k) <= ||P^(2^k)||``); False where the powers overflow or
    64 squarings (``rho^(2^64)``) do not get below 1, i.e. rho within ~1e-17 of 1 or above.
    With ``bound=0.5, squarings=31`` it certifies a margin, ``1 - rho > ln 2 / 2^30 ~ 6e-10``,
    which round-off cannot fake for a closed loop with an eigenvalue on the unit circle.
    Cheaper than eigenvalues, and the compiled kernel does the same.
    """
    stable = torch.zeros(P.shape[0], dtype=torch.bool, device=P.device)
    undecided = torch.ones_like(stable)
    for _ in range(squarings):
        size = P.square().sum((-2, -1))
        stable |= undecided & (size < bound * bound)
        undecided &= torch.isfinite(size) & (size >= bound * bound)
        if not bool(undecided.any()):
            break
        P = P @ P
    return stable


def _residual(A, B, Q, R, X):
    """Relative residual `(N)` (inf where non-finite), and K and X A for reuse (flat)."""
    K, BtXA = _gain(A, B, R, X)
    XA = X @ A
    AtXA = A.mT @ XA
    res = AtXA - BtXA.mT @ K + Q - X
    scale = (Q.square().sum((-2, -1)).sqrt() + AtXA.square().sum((-2, -1)).sqrt()
             + X.square().sum((-2, -1)).sqrt())
    residual = res.square().sum((-2, -1)).sqrt() / scale.clamp_min(torch.finfo(X.dtype).tiny)
    return torch.where(torch.isfinite(residual), residual, torch.inf), K, XA


class _ImplicitDare(torch.autograd.Function):
    """Identity on a solved X whose backward is the implicit adjoint of the DARE.

    With ``Acl = A - B K`` and ``Gbar = sym(dL/dX)``, solve ``S = Acl S Acl^T + Gbar``; then
    ``dA = 2 X Acl S``, ``dB = -2 X Acl S K^T``, ``dQ = S``, ``dR = K S K^T`` (Q and R enter
    symmetrised, so their gradients are symmetric). Elements not ``ok`` get zero gradients.
    """

    @staticmethod
    def forward(ctx, A, B, Q, R, X, ok):
        ctx.save_for_backward(A, B, R, X, ok)
        return X.clone()

    @staticmethod
    def backward(ctx, grad_X):
        A, B, R, X, ok = ctx.saved_tensors
        K = _gain(A, B, R, X)[0]
        Acl = A - B @ K
        mask = ok[..., None, None]
        Acl_safe = torch.where(mask, Acl, torch.zeros_like(Acl))
        S, _ = solve_stein(Acl_safe, 0.5 * (grad_X + grad_X.mT))
        S = torch.where(mask, S, torch.zeros_like(S))
        X = torch.where(mask, X, torch.zeros_like(X))  # a failed X may be nan: 0 * nan = nan
        XAS = X @ Acl_safe @ S
        dA = 2 * XAS
        dB = -2 * XAS @ K.mT
        dR = K @ S @ K.mT
        return dA, dB, S, dR, None, None
