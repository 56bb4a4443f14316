// Compiled CPU kernel of bcr_torch.solve_dare: the same algorithm as the torch path in
// bcr_torch/riccati.py (structure-preserving doubling, Newton polish, Newton-Hewer warm start,
// verification), written as a plain scalar loop over the batch.
//
// Hand-written because no maintained library provides a batched DARE: scipy (SLICOT/LAPACK)
// solves one system per Python call, and at n <= 16 a batched torch solve is dominated by
// dispatch (hundreds of ops of a few microseconds each). Here each element lives in
// fixed-size stack arrays, with hand-written LU and Cholesky, so one 4x4 solve costs about a
// microsecond. Elements never touch each other: a failure is a status, never an exception.
//
// Registered as the torch operator bcr_torch::dare (torch.library); built on first use by
// bcr_torch/riccati_kernel.py with torch.utils.cpp_extension.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>

namespace {

// Force inlining so that a compile-time n (below) unrolls the small loops.
#define BCR_INLINE inline __attribute__((always_inline))

constexpr int64_t kMax = 16;  // largest n and m; the Python side routes larger sizes to torch
constexpr int64_t kMax2 = kMax * kMax;
constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kNan = std::numeric_limits<double>::quiet_NaN();
constexpr double kEps = std::numeric_limits<double>::epsilon();

// Status codes, as bcr_torch.riccati.DareStatus.
enum Status : int64_t { OK = 0, NOT_CONVERGED = 1, NON_FINITE = 2, NOT_STABILIZING = 3,
                        LARGE_RESIDUAL = 4 };
// Input-check bits returned per element; the Python side turns them into InputErrors.
enum Invalid : int64_t { A_NONFINITE = 1, B_NONFINITE = 2, Q_NONFINITE = 4, R_NONFINITE = 8,
                         Q_ASYMMETRIC = 16, Q_NOT_PSD = 32, R_ASYMMETRIC = 64, R_NOT_PD = 128,
                         X0_NONFINITE = 256, K0_NONFINITE = 512 };

// ---------------------------------------------------------------- small dense helpers
// All matrices are row-major with their own column count as leading dimension.

// C (r x c) = A (r x k) B (k x c)
BCR_INLINE void mm(double* C, const double* A, const double* B, int64_t r, int64_t k, int64_t c) {
  for (int64_t i = 0; i < r; ++i) {
    for (int64_t j = 0; j < c; ++j) C[i * c + j] = 0.0;
    for (int64_t l = 0; l < k; ++l) {
      const double a = A[i * k + l];
      for (int64_t j = 0; j < c; ++j) C[i * c + j] += a * B[l * c + j];
    }
  }
}

// C (r x c) = A^T B with A (k x r), B (k x c)
BCR_INLINE void mtm(double* C, const double* A, const double* B, int64_t r, int64_t k, int64_t c) {
  for (int64_t i = 0; i < r * c; ++i) C[i] = 0.0;
  for (int64_t l = 0; l < k; ++l)
    for (int64_t i = 0; i < r; ++i) {
      const double a = A[l * r + i];
      for (int64_t j = 0; j < c; ++j) C[i * c + j] += a * B[l * c + j];
    }
}

// C (r x c) = A B^T with A (r x k), B (c x k)
BCR_INLINE void mmt(double* C, const double* A, const double* B, int64_t r, int64_t k, int64_t c) {
  for (int64_t i = 0; i < r; ++i)
    for (int64_t j = 0; j < c; ++j) {
      double s = 0.0;
      for (int64_t l = 0; l < k; ++l) s += A[i * k + l] * B[j * k + l];
      C[i * c + j] = s;
    }
}

BCR_INLINE double sq_norm(const double* A, int64_t size) {
  double s = 0.0;
  for (int64_t i = 0; i < size; ++i) s += A[i] * A[i];
  return s;
}

BCR_INLINE void symmetrize(double* X, int64_t n) {
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = i + 1; j < n; ++j) {
      const double s = 0.5 * X[i * n + j] + 0.5 * X[j * n + i];
      X[i * n + j] = s;
      X[j * n + i] = s;
    }
}

BCR_INLINE bool all_finite(const double* A, int64_t size) {
  double s = 0.0;
  for (int64_t i = 0; i < size; ++i) s += A[i] * 0.0;  // nan for any nan or inf entry
  return s == 0.0;
}

// Solve W Y = Rhs in place (W n x n is destroyed, Rhs n x p becomes Y) by LU with partial
// pivoting. A zero pivot (singular W) fills Y with nan, which the callers read as divergence,
// as torch.linalg.solve_ex's inf/nan on the torch path.
BCR_INLINE void lu_solve(double* W, double* Rhs, int64_t n, int64_t p) {
  for (int64_t k = 0; k < n; ++k) {
    int64_t piv = k;
    double best = std::fabs(W[k * n + k]);
    for (int64_t i = k + 1; i < n; ++i)
      if (std::fabs(W[i * n + k]) > best) { best = std::fabs(W[i * n + k]); piv = i; }
    if (!(best > 0.0)) {
      for (int64_t i = 0; i < n * p; ++i) Rhs[i] = kNan;
      return;
    }
    if (piv != k) {
      for (int64_t j = 0; j < n; ++j) std::swap(W[k * n + j], W[piv * n + j]);
      for (int64_t j = 0; j < p; ++j) std::swap(Rhs[k * p + j], Rhs[piv * p + j]);
    }
    const double inv = 1.0 / W[k * n + k];
    for (int64_t i = k + 1; i < n; ++i) {
      const double f = W[i * n + k] * inv;
      if (f == 0.0) continue;
      for (int64_t j = k + 1; j < n; ++j) W[i * n + j] -= f * W[k * n + j];
      for (int64_t j = 0; j < p; ++j) Rhs[i * p + j] -= f * Rhs[k * p + j];
    }
  }
  for (int64_t k = n - 1; k >= 0; --k) {
    const double inv = 1.0 / W[k * n + k];
    for (int64_t j = 0; j < p; ++j) {
      double s = Rhs[k * p + j];
      for (int64_t l = k + 1; l < n; ++l) s -= W[k * n + l] * Rhs[l * p + j];
      Rhs[k * p + j] = s * inv;
    }
  }
}

// Does M + shift I (symmetric part, n x n) have a Cholesky factor? (positive definite test)
BCR_INLINE bool cholesky_ok(const double* M, int64_t n, double shift) {
  double L[kMax2];
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j <= i; ++j) {
      double s = 0.5 * M[i * n + j] + 0.5 * M[j * n + i] + (i == j ? shift : 0.0);
      for (int64_t l = 0; l < j; ++l) s -= L[i * n + l] * L[j * n + l];
      if (i == j) {
        if (!(s > 0.0)) return false;  // also false for nan
        L[i * n + i] = std::sqrt(s);
      } else {
        L[i * n + j] = s / L[j * n + j];
      }
    }
  return true;
}

// ---------------------------------------------------------------- one DARE element
struct Problem {
  const double *A, *B, *Q, *R;
  int64_t n, m;
};

// Element-level functions are templates on NT, the state dimension when known at compile
// time (1..8, the common sizes; 0 = read it at run time): with a constant n the compiler
// unrolls and vectorises the small loops, about 2-3x faster per solve.
template <int NT>
constexpr int64_t dim(int64_t n) { return NT > 0 ? NT : n; }

// K = (R + B^T X B)^{-1} B^T X A (m x n); BtXA (m x n) for reuse.
template <int NT>
inline void gain(const Problem& p, const double* X, double* K, double* BtXA) {
  const int64_t n = dim<NT>(p.n), m = p.m;
  double BtX[kMax2], S[kMax2];
  mtm(BtX, p.B, X, m, n, n);
  mm(BtXA, BtX, p.A, m, n, n);
  mm(S, BtX, p.B, m, n, m);
  for (int64_t i = 0; i < m * m; ++i) S[i] += p.R[i];
  std::memcpy(K, BtXA, sizeof(double) * m * n);
  lu_solve(S, K, m, n);
}

// Relative residual ||A^T X A - (B^T X A)^T K + Q - X||_F / (||Q|| + ||A^T X A|| + ||X||),
// inf if non-finite; also K (m x n), X A (n x n) and the residual matrix Res (n x n).
template <int NT>
inline double residual(const Problem& p, const double* X, double* K, double* XA, double* Res) {
  const int64_t n = dim<NT>(p.n), m = p.m;
  double BtXA[kMax2], AtXA[kMax2], T[kMax2];
  gain<NT>(p, X, K, BtXA);
  mm(XA, X, p.A, n, n, n);
  mtm(AtXA, p.A, XA, n, n, n);
  mtm(T, BtXA, K, n, m, n);
  for (int64_t i = 0; i < n * n; ++i) Res[i] = AtXA[i] - T[i] + p.Q[i] - X[i];
  const double scale = std::sqrt(sq_norm(p.Q, n * n)) + std::sqrt(sq_norm(AtXA, n * n)) +
                       std::sqrt(sq_norm(X, n * n));
  const double r = std::sqrt(sq_norm(Res, n * n)) /
                   std::max(scale, std::numeric_limits<double>::min());
  return std::isfinite(r) ? r : kInf;
}

// Certificate that rho(P) < 1: some ||P^(2^k)||_F < bound for k < squarings (repeated
// squaring), as _stable_by_squaring in riccati.py.
template <int NT>
inline bool stable_by_squaring(const double* Acl, int64_t n_, int squarings = 64,
                               double bound = 1.0) {
  const int64_t n = dim<NT>(n_);
  double P[kMax2], T[kMax2];
  std::memcpy(P, Acl, sizeof(double) * n * n);
  for (int k = 0; k < squarings; ++k) {
    const double s = sq_norm(P, n * n);
    if (!std::isfinite(s)) return false;
    if (s < bound * bound) return true;
    mm(T, P, P, n, n, n);
    std::memcpy(P, T, sizeof(double) * n * n);
  }
  return false;
}

struct Verdict {
  double residual;
  bool stable;
};

// Residual and closed-loop stability of X; K (m x n) out. Stability: the Lyapunov certificate
// X > 0 and X - Acl^T X Acl > 0 (with a round-off margin, two Choleskys); where inconclusive
// (singular X, e.g. undetectable systems) repeated squaring decides.
template <int NT>
inline Verdict verify(const Problem& p, const double* X, double* K) {
  const int64_t n = dim<NT>(p.n), m = p.m;
  double XA[kMax2], Res[kMax2], Acl[kMax2], T[kMax2], D[kMax2];
  Verdict v;
  v.residual = residual<NT>(p, X, K, XA, Res);
  v.stable = false;
  if (!std::isfinite(v.residual)) return v;
  mm(T, p.B, K, n, m, n);
  for (int64_t i = 0; i < n * n; ++i) Acl[i] = p.A[i] - T[i];
  double XAcl[kMax2];
  mm(XAcl, X, Acl, n, n, n);
  mtm(D, Acl, XAcl, n, n, n);
  double amax = 0.0;
  for (int64_t i = 0; i < n * n; ++i) {
    D[i] = X[i] - D[i];
    amax = std::max(amax, std::fabs(X[i]));
  }
  const double margin = (100.0 * n * kEps) * amax;
  v.stable = cholesky_ok(X, n, -margin) && cholesky_ok(D, n, -margin);
  if (!v.stable) v.stable = stable_by_squaring<NT>(Acl, n);
  return v;
}

// Smith's doubling for X = F X F^T + C, as bcr_torch.stein.solve_stein; true if converged.
template <int NT>
inline bool stein(const double* F, const double* C, double* X, int64_t n_, double tol,
                  int max_iter = 64) {
  const int64_t n = dim<NT>(n_);
  double Fk[kMax2], T[kMax2], term[kMax2], Xn[kMax2];
  std::memcpy(Fk, F, sizeof(double) * n * n);
  std::memcpy(X, C, sizeof(double) * n * n);
  bool done = false;
  for (int it = 0; it < max_iter; ++it) {
    mm(T, Fk, X, n, n, n);
    mmt(term, T, Fk, n, n, n);
    for (int64_t i = 0; i < n * n; ++i) Xn[i] = X[i] + term[i];
    const double size = sq_norm(Xn, n * n);
    if (!std::isfinite(size)) break;
    std::memcpy(X, Xn, sizeof(double) * n * n);
    if (sq_norm(term, n * n) <= tol * tol * size) { done = true; break; }
    mm(T, Fk, Fk, n, n, n);
    std::memcpy(Fk, T, sizeof(double) * n * n);
  }
  symmetrize(X, n);
  return done;
}

struct Options {
  int64_t max_iter, newton_iter;
  double tol, residual_tol, polish_tol, stein_tol, reg_delta;
};

struct Outcome {
  int64_t iterations;
  bool converged, finite;
};

// G = B R^{-1} B^T `(n, n)`, symmetrised: the input weight of doubling and of the retry.
inline void input_weight(const Problem& p, int64_t n, int64_t m, double* G) {
  double Rc[kMax2], RiBt[kMax2];
  std::memcpy(Rc, p.R, sizeof(double) * m * m);
  for (int64_t i = 0; i < m; ++i)
    for (int64_t j = 0; j < n; ++j) RiBt[i * n + j] = p.B[j * m + i];
  lu_solve(Rc, RiBt, m, n);
  mm(G, p.B, RiBt, n, m, n);
  symmetrize(G, n);
}

// Structure-preserving doubling; see _sda in riccati.py for the convergence judgement.
template <int NT>
inline Outcome sda(const Problem& p, const Options& o, double* X) {
  const int64_t n = dim<NT>(p.n), m = p.m;
  double Ak[kMax2], G[kMax2], W[kMax2], Rhs[kMax * 2 * kMax], T[kMax2], WA[kMax2], WG[kMax2];
  double dH[kMax2], K[kMax2], XA[kMax2], Res[kMax2];
  std::memcpy(Ak, p.A, sizeof(double) * n * n);
  std::memcpy(X, p.Q, sizeof(double) * n * n);  // H_k, in place
  input_weight(p, n, m, G);
  const double tol2 = o.tol * o.tol;
  Outcome out{0, false, true};
  bool live = true;
  for (int64_t it = 0; it < o.max_iter; ++it) {
    // W = I + G H; solve W [WA, WG] = [A_k, G]
    mm(W, G, X, n, n, n);
    for (int64_t i = 0; i < n; ++i) W[i * n + i] += 1.0;
    const int64_t p2 = 2 * n;
    for (int64_t i = 0; i < n; ++i)
      for (int64_t j = 0; j < n; ++j) {
        Rhs[i * p2 + j] = Ak[i * n + j];
        Rhs[i * p2 + n + j] = G[i * n + j];
      }
    lu_solve(W, Rhs, n, p2);
    for (int64_t i = 0; i < n; ++i)
      for (int64_t j = 0; j < n; ++j) {
        WA[i * n + j] = Rhs[i * p2 + j];
        WG[i * n + j] = Rhs[i * p2 + n + j];
      }
    mm(T, X, WA, n, n, n);  // H W^{-1} A
    mtm(dH, Ak, T, n, n, n);
    for (int64_t i = 0; i < n * n; ++i) X[i] += dH[i];
    symmetrize(X, n);
    ++out.iterations;
    mm(T, Ak, WG, n, n, n);  // G += A W^{-1} G A^T
    double T2[kMax2];
    mmt(T2, T, Ak, n, n, n);
    for (int64_t i = 0; i < n * n; ++i) G[i] += T2[i];
    symmetrize(G, n);
    mm(T, Ak, WA, n, n, n);  // A = A W^{-1} A
    std::memcpy(Ak, T, sizeof(double) * n * n);
    const double a2 = sq_norm(Ak, n * n), h2 = sq_norm(X, n * n);
    if (!std::isfinite(h2)) break;  // diverged
    if (a2 <= tol2) { live = false; break; }
    if (sq_norm(dH, n * n) <= tol2 * h2 && a2 * tol2 >= 1.0 &&
        residual<NT>(p, X, K, XA, Res) <= o.residual_tol) {
      live = false;  // stalled on a fixed point that is not stabilizing
      break;
    }
  }
  symmetrize(X, n);
  out.finite = std::isfinite(sq_norm(X, n * n));
  out.converged = !live && out.finite;
  return out;
}

// Newton-Hewer policy iteration from a gain K0, as _newton_hewer in riccati.py.
template <int NT>
inline Outcome newton_hewer(const Problem& p, const Options& o, const double* K0, double* X) {
  const int64_t n = dim<NT>(p.n), m = p.m;
  double K[kMax2], Acl[kMax2], AclT[kMax2], C[kMax2], T[kMax2], RK[kMax2], Xn[kMax2];
  double BtXA[kMax2];
  std::memcpy(K, K0, sizeof(double) * m * n);
  for (int64_t i = 0; i < n * n; ++i) X[i] = 0.0;
  Outcome out{0, false, true};
  for (int64_t it = 0; it < o.newton_iter; ++it) {
    mm(T, p.B, K, n, m, n);
    for (int64_t i = 0; i < n * n; ++i) Acl[i] = p.A[i] - T[i];
    for (int64_t i = 0; i < n; ++i)
      for (int64_t j = 0; j < n; ++j) AclT[i * n + j] = Acl[j * n + i];
    mm(RK, p.R, K, m, m, n);
    mtm(C, K, RK, n, m, n);
    for (int64_t i = 0; i < n * n; ++i) C[i] += p.Q[i];
    if (!stein<NT>(AclT, C, Xn, n, o.tol)) break;  // closed loop not stable
    double d2 = 0.0;
    for (int64_t i = 0; i < n * n; ++i) d2 += (Xn[i] - X[i]) * (Xn[i] - X[i]);
    const bool small = d2 <= o.tol * o.tol * sq_norm(Xn, n * n);
    std::memcpy(X, Xn, sizeof(double) * n * n);
    gain<NT>(p, X, K, BtXA);
    ++out.iterations;
    if (small) { out.converged = true; break; }
  }
  out.finite = std::isfinite(sq_norm(X, n * n));
  return out;
}

// Newton steps in defect-correction form, as _refine in riccati.py; returns the steps taken.
template <int NT>
inline int64_t refine(const Problem& p, const Options& o, double* X) {
  const int64_t n = dim<NT>(p.n), m = p.m;
  double K[kMax2], XA[kMax2], Res[kMax2], Acl[kMax2], AclT[kMax2], T[kMax2], E[kMax2];
  int64_t steps = 0;
  for (int64_t it = 0; it < o.newton_iter; ++it) {
    residual<NT>(p, X, K, XA, Res);
    symmetrize(Res, n);
    mm(T, p.B, K, n, m, n);
    for (int64_t i = 0; i < n * n; ++i) Acl[i] = p.A[i] - T[i];
    for (int64_t i = 0; i < n; ++i)
      for (int64_t j = 0; j < n; ++j) AclT[i * n + j] = Acl[j * n + i];
    if (!stein<NT>(AclT, Res, E, n, o.stein_tol)) break;
    for (int64_t i = 0; i < n * n; ++i) X[i] += E[i];
    ++steps;
    if (sq_norm(E, n * n) <= o.tol * o.tol * sq_norm(X, n * n)) break;
  }
  return steps;
}

inline bool symmetric_ok(const double* M, int64_t n, double check_eps, double* tol_out) {
  double asym = 0.0;
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j < n; ++j) {
      const double d = M[i * n + j] - M[j * n + i];
      asym += d * d;
    }
  // as validation._round_off_tol: 100 n eps max(1, ||M||_F)
  const double tol = 100.0 * n * check_eps * std::max(1.0, std::sqrt(sq_norm(M, n * n)));
  *tol_out = tol;
  return std::sqrt(asym) <= tol;
}

int64_t check_inputs(const Problem& p, const double* X0, const double* K0, double check_eps) {
  const int64_t n = p.n, m = p.m;
  int64_t bad = 0;
  if (!all_finite(p.A, n * n)) bad |= A_NONFINITE;
  if (!all_finite(p.B, n * m)) bad |= B_NONFINITE;
  if (!all_finite(p.Q, n * n)) bad |= Q_NONFINITE;
  if (!all_finite(p.R, m * m)) bad |= R_NONFINITE;
  if (X0 && !all_finite(X0, n * n)) bad |= X0_NONFINITE;
  if (K0 && !all_finite(K0, m * n)) bad |= K0_NONFINITE;
  double tol;
  if (!symmetric_ok(p.Q, n, check_eps, &tol)) bad |= Q_ASYMMETRIC;
  else if (!cholesky_ok(p.Q, n, tol)) bad |= Q_NOT_PSD;  // lambda_min(Q) > -tol
  if (!symmetric_ok(p.R, m, check_eps, &tol)) bad |= R_ASYMMETRIC;
  else if (!cholesky_ok(p.R, m, -tol)) bad |= R_NOT_PD;  // lambda_min(R) > tol
  return bad;
}

// Newton polish of a converged, finite candidate X (K and verdict v in and out), as _polish
// in riccati.py: where X fails verification or its residual is above threshold, Newton steps
// from it replace it only where they verify with a smaller residual; returns the steps kept.
template <int NT>
inline int64_t polish(const Problem& p, const Options& o, double* X, double* K, Verdict& v,
                      double threshold) {
  const int64_t n = dim<NT>(p.n), m = p.m;
  if (v.stable && v.residual <= threshold) return 0;
  double Xf[kMax2], Kf[kMax2];
  std::memcpy(Xf, X, sizeof(double) * n * n);
  const int64_t steps = refine<NT>(p, o, Xf);
  const Verdict vf = verify<NT>(p, Xf, Kf);
  if (!(vf.stable && vf.residual <= o.residual_tol && !(v.stable && vf.residual >= v.residual)))
    return 0;
  std::memcpy(X, Xf, sizeof(double) * n * n);
  std::memcpy(K, Kf, sizeof(double) * m * n);
  v = vf;
  return steps;
}

// Second chance for a failed element, as _retry_regularised in riccati.py: doubling on
// Q + eps_reg I, eps_reg = sqrt(eps) (||Q||_F + 1 / ||B R^-1 B^T||_F) (detectable by
// construction), gives a stabilizing gain; Newton-Hewer steps on the original Q from it
// converge to the stabilizing solution where one exists. X, K, v and iterations are replaced
// only where the result verifies (Hewer converged, stable, residual <= residual_tol, and
// ||Acl^(2^k)||_F < 1/2 for some k <= 30).
template <int NT>
inline bool retry_regularised(const Problem& p, const Options& o, double* X, double* K,
                              Verdict& v, int64_t& iterations) {
  const int64_t n = dim<NT>(p.n), m = p.m;
  double G[kMax2], Qr[kMax2], Xr[kMax2], Kr[kMax2], BtXA[kMax2], Xh[kMax2], Kh[kMax2];
  input_weight(p, n, m, G);
  const double eps_reg = o.reg_delta * (std::sqrt(sq_norm(p.Q, n * n)) +
                                        1.0 / std::sqrt(sq_norm(G, n * n)));
  if (!std::isfinite(eps_reg)) return false;  // B R^-1 B^T = 0: nothing to stabilize with
  std::memcpy(Qr, p.Q, sizeof(double) * n * n);
  for (int64_t i = 0; i < n; ++i) Qr[i * n + i] += eps_reg;
  const Problem pr{p.A, p.B, Qr, p.R, p.n, p.m};
  const Outcome reg = sda<NT>(pr, o, Xr);
  if (!(reg.converged && reg.finite)) return false;
  gain<NT>(p, Xr, Kr, BtXA);
  const Outcome nh = newton_hewer<NT>(p, o, Kr, Xh);
  if (!nh.converged) return false;
  Verdict vh = verify<NT>(p, Xh, Kh);
  const int64_t steps = polish<NT>(p, o, Xh, Kh, vh, 0.0);  // always, as on the torch path
  if (!(vh.stable && vh.residual <= o.residual_tol)) return false;
  {  // and a stability margin that round-off cannot fake: 1 - rho > ln 2 / 2^30 ~ 6e-10
    double T[kMax2], Acl[kMax2];
    mm(T, p.B, Kh, n, m, n);
    for (int64_t i = 0; i < n * n; ++i) Acl[i] = p.A[i] - T[i];
    if (!stable_by_squaring<NT>(Acl, n, 31, 0.5)) return false;
  }
  std::memcpy(X, Xh, sizeof(double) * n * n);
  std::memcpy(K, Kh, sizeof(double) * m * n);
  v = vh;
  iterations += reg.iterations + nh.iterations + steps;
  return true;
}

// One element: X (n x n), K (m x n) out; returns the status; iterations and residual out.
template <int NT>
int64_t solve_one(const Problem& p, const Options& o, const double* X0, const double* K0,
                  double* X, double* K, double* res_out, int64_t* iters_out) {
  const int64_t n = dim<NT>(p.n), m = p.m;
  Outcome out{0, false, false};
  if (X0 || K0) {
    double Kw[kMax2], BtXA[kMax2];
    if (K0) std::memcpy(Kw, K0, sizeof(double) * m * n);
    else gain<NT>(p, X0, Kw, BtXA);
    out = newton_hewer<NT>(p, o, Kw, X);
  }
  if (!out.converged) out = sda<NT>(p, o, X);  // cold start, or the warm start failed
  Verdict v = verify<NT>(p, X, K);
  if (out.converged && out.finite) out.iterations += polish<NT>(p, o, X, K, v, o.polish_tol);
  // Later codes win, as on the torch path.
  int64_t status = OK;
  if (!out.finite) status = NON_FINITE;
  else if (!out.converged) status = NOT_CONVERGED;
  else if (!v.stable) status = NOT_STABILIZING;
  else if (v.residual > o.residual_tol) status = LARGE_RESIDUAL;
  // Doubling needs detectability; a failed element gets one retry that does not.
  if (status != OK && retry_regularised<NT>(p, o, X, K, v, out.iterations)) status = OK;
  *res_out = v.residual;
  *iters_out = out.iterations;
  return status;
}

// A batch operand: (1 or N, r, c) contiguous float64; batch 1 is shared by every element.
struct Operand {
  const double* data;
  int64_t step;
  const double* at(int64_t i) const { return data + i * step; }
};

Operand operand(const at::Tensor& t, int64_t N, const char* name) {
  TORCH_CHECK(t.scalar_type() == at::kDouble && t.dim() == 3 && t.is_contiguous(),
              "bcr_torch::dare: ", name, " must be a contiguous float64 (batch, r, c) tensor");
  TORCH_CHECK(t.size(0) == N || t.size(0) == 1, "bcr_torch::dare: ", name, " has batch ",
              t.size(0), ", expected 1 or ", N);
  return Operand{t.data_ptr<double>(), t.size(0) == 1 ? 0 : t.size(1) * t.size(2)};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> dare_cpu(
    const at::Tensor& A, const at::Tensor& B, const at::Tensor& Q, const at::Tensor& R,
    const std::optional<at::Tensor>& X0, const std::optional<at::Tensor>& K0, int64_t batch,
    int64_t max_iter, int64_t newton_iter, double tol, double residual_tol, bool validate,
    double check_eps) {
  const int64_t N = batch, n = A.size(-1), m = B.size(-1);
  TORCH_CHECK(n >= 1 && n <= kMax && m >= 1 && m <= kMax, "bcr_torch::dare: n and m must be in "
              "[1, ", kMax, "], got n=", n, ", m=", m);
  const Operand a = operand(A, N, "A"), b = operand(B, N, "B"), q = operand(Q, N, "Q"),
                r = operand(R, N, "R");
  Operand x0{nullptr, 0}, k0{nullptr, 0};
  if (X0) x0 = operand(*X0, N, "X0");
  if (K0) k0 = operand(*K0, N, "K0");
  const auto f64 = A.options();
  const auto i64 = A.options().dtype(at::kLong);
  at::Tensor X = at::empty({N, n, n}, f64), K = at::empty({N, m, n}, f64);
  at::Tensor status = at::empty({N}, i64), res = at::empty({N}, f64),
             iters = at::empty({N}, i64), invalid = at::zeros({N}, i64);
  double *Xp = X.data_ptr<double>(), *Kp = K.data_ptr<double>(), *rp = res.data_ptr<double>();
  int64_t *sp = status.data_ptr<int64_t>(), *ip = iters.data_ptr<int64_t>(),
          *vp = invalid.data_ptr<int64_t>();
  const double eps = kEps;
  const Options o{max_iter, newton_iter, tol, residual_tol, std::min(std::pow(eps, 0.75),
                  residual_tol), std::pow(eps, 0.75), std::sqrt(eps)};
  // Each element is independent; at::parallel_for follows torch.set_num_threads.
  at::parallel_for(0, N, 16, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const Problem p{a.at(i), b.at(i), q.at(i), r.at(i), n, m};
      const double* x0i = x0.data ? x0.at(i) : nullptr;
      const double* k0i = k0.data ? k0.at(i) : nullptr;
      if (validate) vp[i] = check_inputs(p, x0i, k0i, check_eps);
      double* Xi = Xp + i * n * n;
      double* Ki = Kp + i * m * n;
      switch (n) {
#define BCR_CASE(k) \
  case k: sp[i] = solve_one<k>(p, o, x0i, k0i, Xi, Ki, rp + i, ip + i); break;
        BCR_CASE(1) BCR_CASE(2) BCR_CASE(3) BCR_CASE(4) BCR_CASE(5) BCR_CASE(6) BCR_CASE(8)
#undef BCR_CASE
        default: sp[i] = solve_one<0>(p, o, x0i, k0i, Xi, Ki, rp + i, ip + i);
      }
    }
  });
  return {X, K, status, res, iters, invalid};
}

}  // namespace

TORCH_LIBRARY(bcr_torch, m) {
  m.def(
      "dare(Tensor A, Tensor B, Tensor Q, Tensor R, Tensor? X0, Tensor? K0, int batch, "
      "int max_iter, int newton_iter, float tol, float residual_tol, bool validate, "
      "float check_eps) -> (Tensor X, Tensor K, Tensor status, Tensor residual, "
      "Tensor iterations, Tensor invalid)");
}

TORCH_LIBRARY_IMPL(bcr_torch, CPU, m) { m.impl("dare", &dare_cpu); }

// ================================================================ stationary cost J(K)
// The operator bcr_torch::stationary_cost, for bcr_torch.metrics.stationary_cost (the
// per-step J(L_t) of a closed-loop run): per element
//     J = trace((Q + K^T R K) Sigma),   Sigma = Acl Sigma Acl^T + Omega,
// with the closed loop Acl given. The caller decides stability (the eigenvalues of Acl, in
// torch, so that the decision is the torch path's own); an element marked unstable, a
// singular system (a zero pivot) or a non-finite result gives inf, as on the torch path.
// Sigma is symmetric, so the Stein equation is solved for its n(n+1)/2 upper-triangle
// entries: one LU solve of size 10 for n = 4 instead of the torch path's n^2 = 16 Kronecker
// system, with no Python dispatch per operation. Self-contained (its own LU), so that it
// shares no helper with the DARE code above.
//
// An element whose system is ill-conditioned (smallest LU pivot below kIllPivot times the
// largest: a closed loop within round-off of instability, where J ~ 1 / (1 - rho^2) is
// decided by round-off and two correct solvers can disagree in every digit, even in sign)
// is flagged; the caller computes those few on the torch path, so that they keep exactly
// the torch path's numbers.

namespace {
namespace stationary {

constexpr int64_t kMaxN = 8;                        // n above this: the torch path
constexpr int64_t kMaxM = 16;
constexpr int64_t kMaxP = kMaxN * (kMaxN + 1) / 2;  // unknowns of the symmetric system
constexpr double kIllPivot = 1e-6;  // smallest / largest LU pivot below this: ill-conditioned

// Solve M y = s in place (M p x p destroyed, s becomes y) by LU with partial pivoting;
// false on a zero (or nan) pivot, as torch.linalg.solve_ex's info != 0. ratio: the smallest
// over the largest pivot magnitude.
BCR_INLINE bool lu_solve_vector(double* M, double* s, int64_t p, double* ratio) {
  double low = kInf, high = 0.0;
  for (int64_t k = 0; k < p; ++k) {
    int64_t piv = k;
    double best = std::fabs(M[k * p + k]);
    for (int64_t i = k + 1; i < p; ++i)
      if (std::fabs(M[i * p + k]) > best) { best = std::fabs(M[i * p + k]); piv = i; }
    if (!(best > 0.0)) return false;
    low = std::min(low, best);
    high = std::max(high, best);
    if (piv != k) {
      for (int64_t j = k; j < p; ++j) std::swap(M[k * p + j], M[piv * p + j]);
      std::swap(s[k], s[piv]);
    }
    const double inv = 1.0 / M[k * p + k];
    for (int64_t i = k + 1; i < p; ++i) {
      const double f = M[i * p + k] * inv;
      if (f == 0.0) continue;
      for (int64_t j = k + 1; j < p; ++j) M[i * p + j] -= f * M[k * p + j];
      s[i] -= f * s[k];
    }
  }
  for (int64_t k = p - 1; k >= 0; --k) {
    double v = s[k];
    for (int64_t j = k + 1; j < p; ++j) v -= M[k * p + j] * s[j];
    s[k] = v / M[k * p + k];
  }
  *ratio = low / high;
  return true;
}

// J of one element: Acl, Q, W (n x n), R (m x m), K (m x n), all row-major; *ill set when
// the system is ill-conditioned (see above).
template <int NT>
double cost_one(const double* Acl, const double* Q, const double* R, const double* K,
                const double* W, int64_t n_, int64_t m, bool* ill) {
  const int64_t n = NT > 0 ? NT : n_;
  const int64_t p = n * (n + 1) / 2;
  int64_t row[kMaxP], col[kMaxP];  // unknown r is Sigma[row[r], col[r]], row <= col
  for (int64_t a = 0, r = 0; a < n; ++a)
    for (int64_t b = a; b < n; ++b, ++r) { row[r] = a; col[r] = b; }
  // Equation (i, j), i <= j: Sigma_ij - sum_ab Acl_ia Acl_jb Sigma_ab = Omega_ij, the
  // unknowns Sigma_ab and Sigma_ba merged (the symmetric part of Omega on the right).
  double M[kMaxP * kMaxP], s[kMaxP];
  for (int64_t r = 0; r < p; ++r) {
    const double* Ai = Acl + row[r] * n;
    const double* Aj = Acl + col[r] * n;
    s[r] = 0.5 * W[row[r] * n + col[r]] + 0.5 * W[col[r] * n + row[r]];
    for (int64_t c = 0; c < p; ++c) {
      const int64_t a = row[c], b = col[c];
      double coef = Ai[a] * Aj[b];
      if (a != b) coef += Ai[b] * Aj[a];
      M[r * p + c] = (r == c ? 1.0 : 0.0) - coef;
    }
  }
  double ratio = 0.0;
  if (!lu_solve_vector(M, s, p, &ratio)) {
    *ill = true;  // singular in this LU: the torch path's own LU decides
    return kInf;
  }
  *ill = !(ratio >= kIllPivot);
  // trace(S Sigma) = sum_ij S_ij Sigma_ij with S = Q + K^T R K (symmetric Sigma).
  double RK[kMaxM * kMaxN];
  for (int64_t i = 0; i < m; ++i)
    for (int64_t j = 0; j < n; ++j) {
      double v = 0.0;
      for (int64_t l = 0; l < m; ++l) v += R[i * m + l] * K[l * n + j];
      RK[i * n + j] = v;
    }
  double value = 0.0;
  for (int64_t r = 0; r < p; ++r) {
    const int64_t i = row[r], j = col[r];
    double sij = Q[i * n + j], sji = Q[j * n + i];
    for (int64_t l = 0; l < m; ++l) {
      sij += K[l * n + i] * RK[l * n + j];
      sji += K[l * n + j] * RK[l * n + i];
    }
    value += (i == j ? sij : sij + sji) * s[r];
  }
  return std::isfinite(value) ? value : kInf;
}

struct Batch {  // a (1 or N, r, c) contiguous float64 operand; batch 1 is shared
  const double* data;
  int64_t step;
  const double* at(int64_t i) const { return data + i * step; }
};

Batch batch_operand(const at::Tensor& t, int64_t N, int64_t r, int64_t c, const char* name) {
  TORCH_CHECK(t.scalar_type() == at::kDouble && t.dim() == 3 && t.is_contiguous() &&
                  t.size(1) == r && t.size(2) == c && (t.size(0) == N || t.size(0) == 1),
              "bcr_torch::stationary_cost: ", name, " must be a contiguous float64 (1 or ", N,
              ", ", r, ", ", c, ") tensor, got ", t.sizes());
  return Batch{t.data_ptr<double>(), t.size(0) == 1 ? 0 : r * c};
}

std::tuple<at::Tensor, at::Tensor> stationary_cost_cpu(
    const at::Tensor& closed, const at::Tensor& Q, const at::Tensor& R, const at::Tensor& K,
    const at::Tensor& noise, const at::Tensor& stable, int64_t batch) {
  const int64_t N = batch, n = closed.size(-1), m = K.size(-2);
  TORCH_CHECK(n >= 1 && n <= kMaxN && m >= 1 && m <= kMaxM, "bcr_torch::stationary_cost: n "
              "must be in [1, ", kMaxN, "] and m in [1, ", kMaxM, "], got n=", n, ", m=", m);
  const Batch a = batch_operand(closed, N, n, n, "closed"), q = batch_operand(Q, N, n, n, "Q"),
              r = batch_operand(R, N, m, m, "R"), k = batch_operand(K, N, m, n, "K"),
              w = batch_operand(noise, N, n, n, "noise");
  TORCH_CHECK(stable.scalar_type() == at::kBool && stable.dim() == 1 && stable.size(0) == N &&
                  stable.is_contiguous(),
              "bcr_torch::stationary_cost: stable must be a contiguous bool (", N, ",) tensor");
  at::Tensor out = at::empty({N}, closed.options());
  at::Tensor ill = at::zeros({N}, stable.options());
  double* op = out.data_ptr<double>();
  bool* ip = ill.data_ptr<bool>();
  const bool* sp = stable.data_ptr<bool>();
  at::parallel_for(0, N, 64, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      if (!sp[i]) { op[i] = kInf; continue; }
      const double *Ai = a.at(i), *Qi = q.at(i), *Ri = r.at(i), *Ki = k.at(i), *Wi = w.at(i);
      switch (n) {
#define BCR_COST_CASE(d) \
  case d: op[i] = cost_one<d>(Ai, Qi, Ri, Ki, Wi, n, m, ip + i); break;
        BCR_COST_CASE(1) BCR_COST_CASE(2) BCR_COST_CASE(3) BCR_COST_CASE(4)
#undef BCR_COST_CASE
        default: op[i] = cost_one<0>(Ai, Qi, Ri, Ki, Wi, n, m, ip + i);
      }
    }
  });
  return {out, ill};
}

}  // namespace stationary
}  // namespace

TORCH_LIBRARY_FRAGMENT(bcr_torch, m) {
  m.def("stationary_cost(Tensor closed, Tensor Q, Tensor R, Tensor K, Tensor noise, "
        "Tensor stable, int batch) -> (Tensor cost, Tensor ill_conditioned)");
}

TORCH_LIBRARY_IMPL(bcr_torch, CPU, m) {
  m.impl("stationary_cost", &stationary::stationary_cost_cpu);
}
