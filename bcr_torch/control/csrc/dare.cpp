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
// Registered as the torch operator bcr_torch::dare (torch.library), and bound once more
// through pybind11 as the fast path of a small canonical solve (dare_canonical, below); built
// on first use by bcr_torch/riccati_kernel.py with torch.utils.cpp_extension.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/extension.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

namespace {

// Force inlining so that a compile-time n (below) unrolls the small loops.
#define BCR_INLINE inline __attribute__((always_inline))
// The rare paths (Newton polish, regularised retry) stay out of line and at a run-time m: one
// copy per n instead of one per (n, m) and caller, which keeps the build time down.
#define BCR_COLD __attribute__((noinline))
// Full unrolling of the outer loop of a triangular nest (LU, Cholesky) whose trip count is a
// compile-time n: GCC leaves such a loop rolled by itself, so the inner loops keep variable
// trip counts and run as scalar code with loop overhead; unrolled, each inner loop has a
// constant length and vectorises. The same operations in the same order, only scheduled
// better: in LU alone this took a fifth off a 4x2 solve. (Clang reads the pragma too.)
#define BCR_UNROLL _Pragma("GCC unroll 16")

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

// C (r x c) = A B^T with A (r x k), B (c x k). Accumulated across a row of C, each entry from
// 0.0 in the order l = 0..k-1: the same sums as dot products, but the loop over j vectorises
// (about 3% of a 4x2 solve, where doubling takes one per step).
BCR_INLINE void mmt(double* C, const double* A, const double* B, int64_t r, int64_t k, int64_t c) {
  for (int64_t i = 0; i < r; ++i) {
    for (int64_t j = 0; j < c; ++j) C[i * c + j] = 0.0;
    for (int64_t l = 0; l < k; ++l) {
      const double a = A[i * k + l];
      for (int64_t j = 0; j < c; ++j) C[i * c + j] += a * B[j * k + l];
    }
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

// Solve W [Y1, Y2] = [R1, R2] in place (W n x n is destroyed, R1 n x p1 becomes Y1, R2
// n x p2 becomes Y2; p2 may be 0) by LU with partial pivoting. A zero pivot (singular W) fills
// Y with nan, which the callers read as divergence, as torch.linalg.solve_ex's inf/nan on the
// torch path. Two blocks so that doubling solves W [WA, WG] = [A_k, G] without packing them
// into one n x 2n array and copying them back out. Every entry sees the same operations in
// the same order as in the textbook loops (the results are bitwise those of a one-block
// solve); the loops are only arranged for the compiler: the pivot search picks with selects
// rather than a data-dependent branch, the back substitution runs across the columns of a row
// (vectorisable) rather than down one column, and the outer loops are unrolled (BCR_UNROLL).
BCR_INLINE void lu_solve2(double* W, double* R1, double* R2, int64_t n, int64_t p1,
                          int64_t p2) {
  BCR_UNROLL for (int64_t k = 0; k < n; ++k) {
    int64_t piv = k;
    double best = std::fabs(W[k * n + k]);
    for (int64_t i = k + 1; i < n; ++i) {
      const double a = std::fabs(W[i * n + k]);
      const bool larger = a > best;  // the first largest, as with a strict comparison
      best = larger ? a : best;
      piv = larger ? i : piv;
    }
    if (!(best > 0.0)) {
      for (int64_t i = 0; i < n * p1; ++i) R1[i] = kNan;
      for (int64_t i = 0; i < n * p2; ++i) R2[i] = kNan;
      return;
    }
    if (piv != k) {
      for (int64_t j = 0; j < n; ++j) std::swap(W[k * n + j], W[piv * n + j]);
      for (int64_t j = 0; j < p1; ++j) std::swap(R1[k * p1 + j], R1[piv * p1 + j]);
      for (int64_t j = 0; j < p2; ++j) std::swap(R2[k * p2 + j], R2[piv * p2 + j]);
    }
    const double inv = 1.0 / W[k * n + k];
    for (int64_t i = k + 1; i < n; ++i) {
      const double f = W[i * n + k] * inv;
      if (f == 0.0) continue;
      for (int64_t j = k + 1; j < n; ++j) W[i * n + j] -= f * W[k * n + j];
      for (int64_t j = 0; j < p1; ++j) R1[i * p1 + j] -= f * R1[k * p1 + j];
      for (int64_t j = 0; j < p2; ++j) R2[i * p2 + j] -= f * R2[k * p2 + j];
    }
  }
  BCR_UNROLL for (int64_t k = n - 1; k >= 0; --k) {
    const double inv = 1.0 / W[k * n + k];
    for (int64_t l = k + 1; l < n; ++l) {
      const double w = W[k * n + l];
      for (int64_t j = 0; j < p1; ++j) R1[k * p1 + j] -= w * R1[l * p1 + j];
      for (int64_t j = 0; j < p2; ++j) R2[k * p2 + j] -= w * R2[l * p2 + j];
    }
    for (int64_t j = 0; j < p1; ++j) R1[k * p1 + j] *= inv;
    for (int64_t j = 0; j < p2; ++j) R2[k * p2 + j] *= inv;
  }
}

// Solve W Y = Rhs in place (W n x n, Rhs n x p), as lu_solve2 with one block.
BCR_INLINE void lu_solve(double* W, double* Rhs, int64_t n, int64_t p) {
  lu_solve2(W, Rhs, nullptr, n, p, 0);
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

// cholesky_ok(M1, n, shift) && cholesky_ok(M2, n, shift), the two factorisations interleaved
// entry by entry (each with the same operations as cholesky_ok): a small Cholesky is a chain
// of dependent square roots and divisions, and two independent chains side by side take
// little longer than one (verify's two tests, ~2% of a 4x2 solve).
BCR_INLINE bool cholesky2_ok(const double* M1, const double* M2, int64_t n, double shift) {
  double L1[kMax2], L2[kMax2];
  bool ok1 = true, ok2 = true;
  BCR_UNROLL for (int64_t i = 0; i < n; ++i) {
    BCR_UNROLL for (int64_t j = 0; j <= i; ++j) {
      double s1 = 0.5 * M1[i * n + j] + 0.5 * M1[j * n + i] + (i == j ? shift : 0.0);
      double s2 = 0.5 * M2[i * n + j] + 0.5 * M2[j * n + i] + (i == j ? shift : 0.0);
      for (int64_t l = 0; l < j; ++l) {
        s1 -= L1[i * n + l] * L1[j * n + l];
        s2 -= L2[i * n + l] * L2[j * n + l];
      }
      if (i == j) {
        ok1 = ok1 && s1 > 0.0;  // also false for nan
        ok2 = ok2 && s2 > 0.0;
        if (!(ok1 && ok2)) return false;
        L1[i * n + i] = std::sqrt(s1);
        L2[i * n + i] = std::sqrt(s2);
      } else {
        L1[i * n + j] = s1 / L1[j * n + j];
        L2[i * n + j] = s2 / L2[j * n + j];
      }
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
// time (1..6 and 8, the common sizes; 0 = read it at run time), and MT, the input dimension
// likewise (1..n for n <= 4; see solve_m): with constant sizes the compiler unrolls and
// vectorises the small loops, about 2-3x faster per solve for n and another ~10% for m.
template <int NT>
constexpr int64_t dim(int64_t n) { return NT > 0 ? NT : n; }

// K = (R + B^T X B)^{-1} B^T X A (m x n); BtXA (m x n) for reuse.
template <int NT, int MT>
inline void gain(const Problem& p, const double* X, double* K, double* BtXA) {
  const int64_t n = dim<NT>(p.n), m = dim<MT>(p.m);
  double BtX[kMax2], S[kMax2];
  mtm(BtX, p.B, X, m, n, n);
  mm(BtXA, BtX, p.A, m, n, n);
  mm(S, BtX, p.B, m, n, m);
  for (int64_t i = 0; i < m * m; ++i) S[i] += p.R[i];
  std::memcpy(K, BtXA, sizeof(double) * m * n);
  lu_solve(S, K, m, n);
}

// Relative residual ||A^T X A - (B^T X A)^T K + Q - X||_F / (||Q|| + ||A^T X A|| + ||X||),
// inf if non-finite; also K (m x n), X A (n x n) and the residual matrix Res (n x n). Where the
// caller already has the gain of this X (Newton-Hewer ends with it), it passes its B^T X A as
// known_BtXA and K as in-out, and the gain is not computed again.
template <int NT, int MT>
inline double residual(const Problem& p, const double* X, double* K, double* XA, double* Res,
                       const double* known_BtXA = nullptr) {
  const int64_t n = dim<NT>(p.n), m = dim<MT>(p.m);
  double BtXA_own[kMax2], AtXA[kMax2], T[kMax2];
  const double* BtXA = known_BtXA;
  if (!BtXA) {
    gain<NT, MT>(p, X, K, BtXA_own);
    BtXA = BtXA_own;
  }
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
// (singular X, e.g. undetectable systems) repeated squaring decides. known_BtXA: as residual.
template <int NT, int MT>
inline Verdict verify(const Problem& p, const double* X, double* K,
                      const double* known_BtXA = nullptr) {
  const int64_t n = dim<NT>(p.n), m = dim<MT>(p.m);
  double XA[kMax2], Res[kMax2], Acl[kMax2], T[kMax2], D[kMax2];
  Verdict v;
  v.residual = residual<NT, MT>(p, X, K, XA, Res, known_BtXA);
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
  v.stable = cholesky2_ok(X, D, n, -margin);
  // With a margin (1 - rho > ~6e-10): a loop on the unit circle whose computed eigenvalues
  // round-off put just inside it must not pass (64 plain squarings would let it).
  if (!v.stable) v.stable = stable_by_squaring<NT>(Acl, n, 31, 0.5);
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
template <int NT, int MT>
inline void input_weight(const Problem& p, double* G) {
  const int64_t n = dim<NT>(p.n), m = dim<MT>(p.m);
  double Rc[kMax2], RiBt[kMax2];
  std::memcpy(Rc, p.R, sizeof(double) * m * m);
  for (int64_t i = 0; i < m; ++i)
    for (int64_t j = 0; j < n; ++j) RiBt[i * n + j] = p.B[j * m + i];
  lu_solve(Rc, RiBt, m, n);
  mm(G, p.B, RiBt, n, m, n);
  symmetrize(G, n);
}

// Structure-preserving doubling; see _sda in riccati.py for the convergence judgement.
template <int NT, int MT>
inline Outcome sda(const Problem& p, const Options& o, double* X) {
  const int64_t n = dim<NT>(p.n), m = dim<MT>(p.m);
  double Ak[kMax2], G[kMax2], W[kMax2], T[kMax2], WA[kMax2], WG[kMax2];
  double dH[kMax2], K[kMax2], XA[kMax2], Res[kMax2];
  std::memcpy(Ak, p.A, sizeof(double) * n * n);
  std::memcpy(X, p.Q, sizeof(double) * n * n);  // H_k, in place
  input_weight<NT, MT>(p, G);
  const double tol2 = o.tol * o.tol;
  Outcome out{0, false, true};
  bool live = true;
  for (int64_t it = 0; it < o.max_iter; ++it) {
    // W = I + G H; solve W [WA, WG] = [A_k, G]
    mm(W, G, X, n, n, n);
    for (int64_t i = 0; i < n; ++i) W[i * n + i] += 1.0;
    std::memcpy(WA, Ak, sizeof(double) * n * n);
    std::memcpy(WG, G, sizeof(double) * n * n);
    lu_solve2(W, WA, WG, n, n, n);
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
    // (the cheap test first: ||dH|| is needed only when A_k has grown past 1 / tol)
    if (a2 * tol2 >= 1.0 && sq_norm(dH, n * n) <= tol2 * h2 &&
        residual<NT, MT>(p, X, K, XA, Res) <= o.residual_tol) {
      live = false;  // stalled on a fixed point that is not stabilizing
      break;
    }
  }
  symmetrize(X, n);
  out.finite = std::isfinite(sq_norm(X, n * n));
  out.converged = !live && out.finite;
  return out;
}

// Newton-Hewer policy iteration from a gain K0, as _newton_hewer in riccati.py. Where it
// converges, K (m x n) and BtXA (m x n) are out the gain of X and its B^T X A, for verify.
template <int NT, int MT>
inline Outcome newton_hewer(const Problem& p, const Options& o, const double* K0, double* X,
                            double* K, double* BtXA) {
  const int64_t n = dim<NT>(p.n), m = dim<MT>(p.m);
  double Acl[kMax2], AclT[kMax2], C[kMax2], T[kMax2], RK[kMax2], Xn[kMax2];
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
    gain<NT, MT>(p, X, K, BtXA);
    ++out.iterations;
    if (small) { out.converged = true; break; }
  }
  out.finite = std::isfinite(sq_norm(X, n * n));
  return out;
}

// Newton steps in defect-correction form, as _refine in riccati.py; returns the steps taken.
template <int NT, int MT>
inline int64_t refine(const Problem& p, const Options& o, double* X) {
  const int64_t n = dim<NT>(p.n), m = dim<MT>(p.m);
  double K[kMax2], XA[kMax2], Res[kMax2], Acl[kMax2], AclT[kMax2], T[kMax2], E[kMax2];
  int64_t steps = 0;
  for (int64_t it = 0; it < o.newton_iter; ++it) {
    residual<NT, MT>(p, X, K, XA, Res);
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

// Operand masks of check_inputs: which operands to check.
enum Operands : unsigned { OP_A = 1, OP_B = 2, OP_Q = 4, OP_R = 8, OP_X0 = 16, OP_K0 = 32,
                           OP_ALL = 63 };

// The input-check bits of the operands in `which` (each operand's bits depend on it alone, so
// an operand shared by the whole batch is checked once: see dare_cpu).
int64_t check_inputs(const Problem& p, const double* X0, const double* K0, double check_eps,
                     unsigned which = OP_ALL) {
  const int64_t n = p.n, m = p.m;
  int64_t bad = 0;
  if ((which & OP_A) && !all_finite(p.A, n * n)) bad |= A_NONFINITE;
  if ((which & OP_B) && !all_finite(p.B, n * m)) bad |= B_NONFINITE;
  if ((which & OP_Q) && !all_finite(p.Q, n * n)) bad |= Q_NONFINITE;
  if ((which & OP_R) && !all_finite(p.R, m * m)) bad |= R_NONFINITE;
  if ((which & OP_X0) && X0 && !all_finite(X0, n * n)) bad |= X0_NONFINITE;
  if ((which & OP_K0) && K0 && !all_finite(K0, m * n)) bad |= K0_NONFINITE;
  double tol;
  if (which & OP_Q) {
    if (!symmetric_ok(p.Q, n, check_eps, &tol)) bad |= Q_ASYMMETRIC;
    else if (!cholesky_ok(p.Q, n, tol)) bad |= Q_NOT_PSD;  // lambda_min(Q) > -tol
  }
  if (which & OP_R) {
    if (!symmetric_ok(p.R, m, check_eps, &tol)) bad |= R_ASYMMETRIC;
    else if (!cholesky_ok(p.R, m, -tol)) bad |= R_NOT_PD;  // lambda_min(R) > tol
  }
  return bad;
}

// Newton polish of a converged, finite candidate X (K and verdict v in and out), as _polish
// in riccati.py: where X fails verification or its residual is above threshold, Newton steps
// from it replace it only where they verify with a smaller residual; returns the steps kept.
template <int NT, int MT>
BCR_COLD int64_t polish(const Problem& p, const Options& o, double* X, double* K, Verdict& v,
                      double threshold) {
  const int64_t n = dim<NT>(p.n), m = dim<MT>(p.m);
  if (v.stable && v.residual <= threshold) return 0;
  double Xf[kMax2], Kf[kMax2];
  std::memcpy(Xf, X, sizeof(double) * n * n);
  const int64_t steps = refine<NT, MT>(p, o, Xf);
  const Verdict vf = verify<NT, MT>(p, Xf, Kf);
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
template <int NT, int MT>
BCR_COLD bool retry_regularised(const Problem& p, const Options& o, double* X, double* K,
                              Verdict& v, int64_t& iterations) {
  const int64_t n = dim<NT>(p.n), m = dim<MT>(p.m);
  double G[kMax2], Qr[kMax2], Xr[kMax2], Kr[kMax2], BtXA[kMax2], Xh[kMax2], Kh[kMax2];
  double BtXAh[kMax2];
  input_weight<NT, MT>(p, G);
  const double eps_reg = o.reg_delta * (std::sqrt(sq_norm(p.Q, n * n)) +
                                        1.0 / std::sqrt(sq_norm(G, n * n)));
  if (!std::isfinite(eps_reg)) return false;  // B R^-1 B^T = 0: nothing to stabilize with
  std::memcpy(Qr, p.Q, sizeof(double) * n * n);
  for (int64_t i = 0; i < n; ++i) Qr[i * n + i] += eps_reg;
  const Problem pr{p.A, p.B, Qr, p.R, p.n, p.m};
  const Outcome reg = sda<NT, MT>(pr, o, Xr);
  if (!(reg.converged && reg.finite)) return false;
  gain<NT, MT>(p, Xr, Kr, BtXA);
  const Outcome nh = newton_hewer<NT, MT>(p, o, Kr, Xh, Kh, BtXAh);
  if (!nh.converged) return false;
  Verdict vh = verify<NT, MT>(p, Xh, Kh, BtXAh);
  const int64_t steps = polish<NT, MT>(p, o, Xh, Kh, vh, 0.0);  // always, as on the torch path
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
template <int NT, int MT>
int64_t solve_one(const Problem& p, const Options& o, const double* X0, const double* K0,
                  double* X, double* K, double* res_out, int64_t* iters_out) {
  const int64_t n = dim<NT>(p.n), m = dim<MT>(p.m);
  Outcome out{0, false, false};
  double BtXA[kMax2];
  bool warm = false;  // X from Newton-Hewer, K and BtXA its gain
  if (X0 || K0) {
    double Kw[kMax2];
    if (K0) std::memcpy(Kw, K0, sizeof(double) * m * n);
    else gain<NT, MT>(p, X0, Kw, BtXA);
    out = newton_hewer<NT, MT>(p, o, Kw, X, K, BtXA);
    warm = out.converged;
  }
  if (!out.converged) out = sda<NT, MT>(p, o, X);  // cold start, or the warm start failed
  Verdict v = verify<NT, MT>(p, X, K, warm ? BtXA : nullptr);
  if (out.converged && out.finite) out.iterations += polish<NT, 0>(p, o, X, K, v, o.polish_tol);
  // Later codes win, as on the torch path.
  int64_t status = OK;
  if (!out.finite) status = NON_FINITE;
  else if (!out.converged) status = NOT_CONVERGED;
  else if (!v.stable) status = NOT_STABILIZING;
  else if (v.residual > o.residual_tol) status = LARGE_RESIDUAL;
  // Doubling needs detectability; a failed element gets one retry that does not.
  if (status != OK && retry_regularised<NT, 0>(p, o, X, K, v, out.iterations)) status = OK;
  *res_out = v.residual;
  *iters_out = out.iterations;
  return status;
}

// One element at compile-time sizes: n in 1..6 and 8 (NT), and for n <= 4 also m <= n (MT,
// counted down from NT to 0 = run time): a constant m took ~10% off a 4x2 solve. Larger n
// keep a run-time m (their n^3 work dominates), which, with m > n at run time too, keeps the
// build (about a second per instantiation) near half a minute.
template <int NT, int MT>
int64_t solve_m(const Problem& p, const Options& o, const double* X0, const double* K0,
                double* X, double* K, double* res_out, int64_t* iters_out) {
  if constexpr (MT == 0) {
    return solve_one<NT, 0>(p, o, X0, K0, X, K, res_out, iters_out);
  } else {
    if (p.m == MT) return solve_one<NT, MT>(p, o, X0, K0, X, K, res_out, iters_out);
    return solve_m<NT, MT - 1>(p, o, X0, K0, X, K, res_out, iters_out);
  }
}

int64_t solve_element(const Problem& p, const Options& o, const double* X0, const double* K0,
                      double* X, double* K, double* res_out, int64_t* iters_out) {
  switch (p.n) {
#define BCR_CASE(k) \
  case k: return solve_m<k, (k <= 4 ? k : 0)>(p, o, X0, K0, X, K, res_out, iters_out);
    BCR_CASE(1) BCR_CASE(2) BCR_CASE(3) BCR_CASE(4) BCR_CASE(5) BCR_CASE(6) BCR_CASE(8)
#undef BCR_CASE
    default: return solve_one<0, 0>(p, o, X0, K0, X, K, res_out, iters_out);
  }
}

// A batch operand: (1 or N, r, c) contiguous float64; batch 1 is shared by every element. A
// (r, c) operand is one shared matrix too (a single system's call needs no reshapes).
struct Operand {
  const double* data;
  int64_t step;
  const double* at(int64_t i) const { return data + i * step; }
};

Operand operand(const at::Tensor& t, int64_t N, const char* name) {
  TORCH_CHECK(t.scalar_type() == at::kDouble && (t.dim() == 3 || t.dim() == 2) &&
              t.is_contiguous(), "bcr_torch::dare: ", name,
              " must be a contiguous float64 (batch, r, c) or (r, c) tensor");
  if (t.dim() == 2) return Operand{t.data_ptr<double>(), 0};
  TORCH_CHECK(t.size(0) == N || t.size(0) == 1, "bcr_torch::dare: ", name, " has batch ",
              t.size(0), ", expected 1 or ", N);
  return Operand{t.data_ptr<double>(), t.size(0) == 1 ? 0 : t.size(1) * t.size(2)};
}

// The batch's outputs, preallocated by the caller: X (N, n, n), K (N, m, n), status,
// residual, iterations and (with validate) the input-check bits, each (N).
struct Outputs {
  double *X, *K, *residual;
  int64_t *status, *iterations, *invalid;
};

// Solves the N elements into out; every operand is checked or solved element by element.
void dare_into(const Operand& a, const Operand& b, const Operand& q, const Operand& r,
               const Operand& x0, const Operand& k0, int64_t N, int64_t n, int64_t m,
               int64_t max_iter, int64_t newton_iter, double tol, double residual_tol,
               bool validate, double check_eps, const Outputs& out) {
  const double eps = kEps;
  const Options o{max_iter, newton_iter, tol, residual_tol, std::min(std::pow(eps, 0.75),
                  residual_tol), std::pow(eps, 0.75), std::sqrt(eps)};
  // Operands shared by the whole batch (step 0, e.g. one Q and R for all models) are checked
  // once here, not once per element (their symmetry and Cholesky tests took ~7% of a 4x2
  // solve). Each operand's check bits depend on that operand alone, so this is exact.
  const unsigned shared = (a.step ? 0 : OP_A) | (b.step ? 0 : OP_B) | (q.step ? 0 : OP_Q) |
                          (r.step ? 0 : OP_R) | (x0.step ? 0 : OP_X0) | (k0.step ? 0 : OP_K0);
  const int64_t shared_bad = validate && N > 0 ?
      check_inputs(Problem{a.at(0), b.at(0), q.at(0), r.at(0), n, m}, x0.data, k0.data,
                   check_eps, shared) : 0;
  auto solve_range = [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const Problem p{a.at(i), b.at(i), q.at(i), r.at(i), n, m};
      const double* x0i = x0.data ? x0.at(i) : nullptr;
      const double* k0i = k0.data ? k0.at(i) : nullptr;
      if (validate)
        out.invalid[i] = shared_bad | check_inputs(p, x0i, k0i, check_eps, OP_ALL & ~shared);
      out.status[i] = solve_element(p, o, x0i, k0i, out.X + i * n * n, out.K + i * m * n,
                                    out.residual + i, out.iterations + i);
    }
  };
  if (N == 1) {
    solve_range(0, 1);  // a single system: no parallel region to enter
  } else {
    // Each element is independent; at::parallel_for follows torch.set_num_threads.
    at::parallel_for(0, N, 16, solve_range);
  }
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
  // A single system given as (n, n) A (batch 1) gets unbatched results: X (n, n), status ().
  const bool single = A.dim() == 2 && N == 1;
  const std::vector<int64_t> lead = single ? std::vector<int64_t>{} : std::vector<int64_t>{N};
  auto shape = [&](std::initializer_list<int64_t> core) {
    std::vector<int64_t> out = lead;
    out.insert(out.end(), core);
    return out;
  };
  at::Tensor X = at::empty(shape({n, n}), f64), K = at::empty(shape({m, n}), f64);
  at::Tensor status = at::empty(lead, i64), res = at::empty(lead, f64),
             iters = at::empty(lead, i64), invalid = at::zeros(lead, i64);
  dare_into(a, b, q, r, x0, k0, N, n, m, max_iter, newton_iter, tol, residual_tol, validate,
            check_eps, Outputs{X.data_ptr<double>(), K.data_ptr<double>(),
                               res.data_ptr<double>(), status.data_ptr<int64_t>(),
                               iters.data_ptr<int64_t>(), invalid.data_ptr<int64_t>()});
  return {X, K, status, res, iters, invalid};
}

// The dispatch keys of a plain dense CPU tensor, with autograd's and without (an inference
// tensor). Any other key (Negative, Conjugate, ZeroTensor, Functionalize, a functorch wrapper,
// Python) means the dispatcher has work to do before the memory holds the tensor's values:
// such an operand goes the general way, whose operator call the dispatcher handles.
const c10::DispatchKeySet kPlainKeys =
    c10::DispatchKeySet(c10::DispatchKey::CPU) | c10::DispatchKeySet(c10::DispatchKey::AutocastCPU);
const c10::DispatchKeySet kPlainAutogradKeys =
    kPlainKeys | c10::DispatchKeySet(c10::DispatchKey::ADInplaceOrView) |
    c10::DispatchKeySet(c10::DispatchKey::AutogradCPU);

// Whether t is a plain dense contiguous float64 CPU tensor that needs no gradient here.
bool canonical_operand(const at::Tensor& t, bool grad_mode) {
  if (!t.defined()) return false;
  const c10::DispatchKeySet keys = t.key_set();
  return (keys == kPlainKeys || keys == kPlainAutogradKeys) && t.layout() == at::kStrided &&
         t.scalar_type() == at::kDouble && t.is_contiguous() && !(grad_mode && t.requires_grad());
}

// The fast path of solve_dare (bcr_torch/control/riccati.py, _fast_path): the canonical-input
// test and the solve in one call, bound through pybind11 because the dispatcher's argument
// handling of a 13-argument operator cost more than a 4x2 solve itself. Canonical: plain
// torch.Tensor operands (no subclass, which keeps its own dispatch; an nn.Parameter counts as
// plain, as in torch's own fast paths) with no dispatch keys beyond a dense CPU tensor's
// (kPlainKeys), contiguous float64 without gradients, A (n, n), B (n, m), Q (n, n), R (m, m) for one system, or
// A (N, n, n), B (N, n, m) with Q and R each (N, ., .) or shared (., .); N >= 1,
// 1 <= n, m <= kMax. Returns (X, K, ok, status, residual, iterations) as bcr_torch::dare gives
// them, or None where the inputs are not canonical or (with validate) fail a value check, so
// that the general path handles them and raises its usual error.
pybind11::object dare_canonical(pybind11::handle A_, pybind11::handle B_, pybind11::handle Q_,
                                pybind11::handle R_, int64_t max_iter, int64_t newton_iter,
                                double tol, double residual_tol, bool validate) {
  for (pybind11::handle t : {A_, B_, Q_, R_})
    if (!THPVariable_CheckExact(t.ptr())) return pybind11::none();
  const at::Tensor &A = THPVariable_Unpack(A_.ptr()), &B = THPVariable_Unpack(B_.ptr()),
                   &Q = THPVariable_Unpack(Q_.ptr()), &R = THPVariable_Unpack(R_.ptr());
  const bool grad_mode = at::GradMode::is_enabled();
  for (const at::Tensor* t : {&A, &B, &Q, &R})
    if (!canonical_operand(*t, grad_mode)) return pybind11::none();
  const int64_t dims = A.dim();
  if ((dims != 2 && dims != 3) || B.dim() != dims) return pybind11::none();
  const int64_t N = dims == 3 ? A.size(0) : 1;
  if (N < 1 || (dims == 3 && B.size(0) != N)) return pybind11::none();
  for (const at::Tensor* t : {&Q, &R})
    if (!(t->dim() == 2 || (dims == 3 && t->dim() == 3 && t->size(0) == N)))
      return pybind11::none();
  const int64_t n = B.size(-2), m = B.size(-1);
  if (n < 1 || m < 1 || n > kMax || m > kMax || A.size(-2) != n || A.size(-1) != n ||
      Q.size(-2) != n || Q.size(-1) != n || R.size(-2) != m || R.size(-1) != m)
    return pybind11::none();
  const int64_t qstep = Q.dim() == 3 ? n * n : 0, rstep = R.dim() == 3 ? m * m : 0;
  const auto f64 = A.options();
  const auto i64 = f64.dtype(at::kLong);
  const at::IntArrayRef lead = A.sizes().slice(0, dims - 2);  // () or (N)
  auto shape = [&](int64_t rows, int64_t cols) {
    std::vector<int64_t> out(lead.begin(), lead.end());
    out.push_back(rows);
    out.push_back(cols);
    return out;
  };
  at::Tensor X = at::empty(shape(n, n), f64), K = at::empty(shape(m, n), f64);
  at::Tensor status = at::empty(lead, i64), res = at::empty(lead, f64),
             iters = at::empty(lead, i64), ok = at::empty(lead, f64.dtype(at::kBool));
  std::vector<int64_t> invalid(validate ? N : 0, 0);
  int64_t* sp = status.data_ptr<int64_t>();
  bool any_invalid = false;
  {
    // The solve needs no Python: other threads run meanwhile (a large batch takes a while).
    // The GIL is back before any Python object is made below.
    pybind11::gil_scoped_release no_gil;
    dare_into(Operand{A.data_ptr<double>(), dims == 3 ? n * n : 0},
              Operand{B.data_ptr<double>(), dims == 3 ? n * m : 0},
              Operand{Q.data_ptr<double>(), qstep}, Operand{R.data_ptr<double>(), rstep},
              Operand{nullptr, 0}, Operand{nullptr, 0}, N, n, m, max_iter, newton_iter, tol,
              residual_tol, validate, kEps,
              Outputs{X.data_ptr<double>(), K.data_ptr<double>(), res.data_ptr<double>(), sp,
                      iters.data_ptr<int64_t>(), invalid.data()});
    for (int64_t bad : invalid) any_invalid = any_invalid || bad != 0;
    bool* okp = ok.data_ptr<bool>();
    for (int64_t i = 0; i < N; ++i) okp[i] = sp[i] == 0;
  }
  if (any_invalid) return pybind11::none();
  return pybind11::make_tuple(X, K, ok, status, res, iters);
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, module) {
  module.def("dare_canonical", &dare_canonical,
             "solve_dare's fast path: None unless the inputs are canonical and valid");
}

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
// with the closed loop Acl given; inf where Acl is not Schur stable or not finite.
// Sigma is symmetric, so the Stein equation is solved for its n(n+1)/2 upper-triangle
// entries: one LU solve of size 10 for n = 4 instead of the torch path's n^2 = 16 Kronecker
// system, with no Python dispatch per operation. Self-contained (its own LU), so that it
// shares no helper with the DARE code above.
//
// Stability is decided from the same LU, by the Lyapunov inertia theorem: with
// P = Acl P Acl^T + I (a second right-hand side), Acl is Schur stable iff P > 0, and then
// P >= I (P = sum_k Acl^k Acl^Tk); an unstable Acl (no eigenvalue pair with
// lambda_i lambda_j = 1, which makes the system singular) gives a P with a negative
// eigenvalue. So: P - I/2 > 0 (a Cholesky) is stable, P not > 0 is unstable, and anything
// between, impossible in exact arithmetic, is round-off and flagged as below.
//
// An element whose system is ill-conditioned (smallest LU pivot below kIllPivot times the
// largest, or an entry of P above kIllLyapunov: a closed loop within round-off of
// instability, where J ~ 1 / (1 - rho^2) is decided by round-off and two correct solvers
// can disagree in every digit, even in sign) is flagged; the caller computes those few on the torch path (stability from torch's
// eigenvalues), so that they keep exactly the torch path's numbers and verdict.

namespace {
namespace stationary {

constexpr int64_t kMaxN = 8;                        // n above this: the torch path
constexpr int64_t kMaxM = 16;
constexpr int64_t kMaxP = kMaxN * (kMaxN + 1) / 2;  // unknowns of the symmetric system
constexpr double kIllPivot = 1e-6;  // smallest / largest LU pivot below this: ill-conditioned
// |P_ij| above this: the stability test's P = Acl P Acl^T + I is ~1 / (1 - rho^2) and a lower
// bound on ||M^-1||, so a loop within ~1e-6 of the unit circle (or one so non-normal that
// round-off decides) is ill-conditioned even where the pivots do not show it (an M whose
// columns differ in scale by 1e4 hid a unit eigenvalue from them).
constexpr double kIllLyapunov = 1e6;
constexpr double kTrustUnstable = 1e4;  // |P_ij| up to this: an indefinite P means unstable

// Solve M y = s and M z = t in place (M p x p destroyed, s becomes y, t becomes z) by LU
// with partial pivoting; false on a zero (or nan) pivot, as torch.linalg.solve_ex's info != 0.
// ratio: the smallest over the largest pivot magnitude.
BCR_INLINE bool lu_solve_two(double* M, double* s, double* t, int64_t p, double* ratio) {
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
      std::swap(t[k], t[piv]);
    }
    const double inv = 1.0 / M[k * p + k];
    for (int64_t i = k + 1; i < p; ++i) {
      const double f = M[i * p + k] * inv;
      if (f == 0.0) continue;
      for (int64_t j = k + 1; j < p; ++j) M[i * p + j] -= f * M[k * p + j];
      s[i] -= f * s[k];
      t[i] -= f * t[k];
    }
  }
  for (int64_t k = p - 1; k >= 0; --k) {
    double v = s[k], w = t[k];
    for (int64_t j = k + 1; j < p; ++j) {
      v -= M[k * p + j] * s[j];
      w -= M[k * p + j] * t[j];
    }
    s[k] = v / M[k * p + k];
    t[k] = w / M[k * p + k];
  }
  *ratio = low / high;
  return true;
}

// Whether the symmetric n x n matrix S - shift I (upper triangle given as the packed
// unknowns z, z[r] = S[row[r], col[r]]) is positive definite: an unpivoted Cholesky.
BCR_INLINE bool positive_definite(const double* z, const int64_t* index, double shift,
                                  int64_t n) {
  double L[kMaxN * kMaxN];
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j <= i; ++j) {
      double v = z[index[j * n + i]] - (i == j ? shift : 0.0);
      for (int64_t l = 0; l < j; ++l) v -= L[i * n + l] * L[j * n + l];
      if (i == j) {
        if (!(v > 0.0)) return false;
        L[i * n + i] = std::sqrt(v);
      } else {
        L[i * n + j] = v / L[j * n + j];
      }
    }
  return true;
}

// J of one element: Acl, Q, W (n x n), R (m x m), K (m x n), all row-major; inf where Acl
// is not finite or not stable; *ill set when the system is ill-conditioned or the stability
// test inconclusive (see above).
template <int NT>
double cost_one(const double* Acl, const double* Q, const double* R, const double* K,
                const double* W, int64_t n_, int64_t m, bool* ill) {
  const int64_t n = NT > 0 ? NT : n_;
  const int64_t p = n * (n + 1) / 2;
  for (int64_t i = 0; i < n * n; ++i)
    if (!std::isfinite(Acl[i])) return kInf;  // as the torch path: not finite is not stable
  int64_t row[kMaxP], col[kMaxP];  // unknown r is Sigma[row[r], col[r]], row <= col
  int64_t index[kMaxN * kMaxN];    // index[a * n + b] = index[b * n + a]: the unknown of (a, b)
  for (int64_t a = 0, r = 0; a < n; ++a)
    for (int64_t b = a; b < n; ++b, ++r) {
      row[r] = a;
      col[r] = b;
      index[a * n + b] = index[b * n + a] = r;
    }
  // Equation (i, j), i <= j: Sigma_ij - sum_ab Acl_ia Acl_jb Sigma_ab = Omega_ij, the
  // unknowns Sigma_ab and Sigma_ba merged (the symmetric part of Omega on the right); the
  // second right-hand side is the identity's, for the stability test.
  double M[kMaxP * kMaxP], s[kMaxP], unit[kMaxP];
  for (int64_t r = 0; r < p; ++r) {
    const double* Ai = Acl + row[r] * n;
    const double* Aj = Acl + col[r] * n;
    s[r] = 0.5 * W[row[r] * n + col[r]] + 0.5 * W[col[r] * n + row[r]];
    unit[r] = row[r] == col[r] ? 1.0 : 0.0;
    for (int64_t c = 0; c < p; ++c) {
      const int64_t a = row[c], b = col[c];
      double coef = Ai[a] * Aj[b];
      if (a != b) coef += Ai[b] * Aj[a];
      M[r * p + c] = (r == c ? 1.0 : 0.0) - coef;
    }
  }
  double ratio = 0.0;
  double largest = 0.0;
  const bool solved = lu_solve_two(M, s, unit, p, &ratio);
  for (int64_t r = 0; solved && r < p; ++r) largest = std::max(largest, std::fabs(unit[r]));
  if (!solved || !(ratio >= kIllPivot) || !(largest <= kIllLyapunov)) {
    *ill = true;  // singular or nearly so: the torch path decides
    return kInf;
  }
  if (!positive_definite(unit, index, 0.5, n)) {  // not P >= I/2
    // 0 < P but not >= I/2 is round-off; and "not P > 0" is trusted only for a P of modest
    // size, where the solve's forward error (~cond * eps * |P|) cannot hide P >= I.
    *ill = positive_definite(unit, index, 0.0, n) || largest > kTrustUnstable;
    return kInf;
  }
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
    const at::Tensor& noise, int64_t batch) {
  const int64_t N = batch, n = closed.size(-1), m = K.size(-2);
  TORCH_CHECK(n >= 1 && n <= kMaxN && m >= 1 && m <= kMaxM, "bcr_torch::stationary_cost: n "
              "must be in [1, ", kMaxN, "] and m in [1, ", kMaxM, "], got n=", n, ", m=", m);
  const Batch a = batch_operand(closed, N, n, n, "closed"), q = batch_operand(Q, N, n, n, "Q"),
              r = batch_operand(R, N, m, m, "R"), k = batch_operand(K, N, m, n, "K"),
              w = batch_operand(noise, N, n, n, "noise");
  at::Tensor out = at::empty({N}, closed.options());
  at::Tensor ill = at::zeros({N}, closed.options().dtype(at::kBool));
  double* op = out.data_ptr<double>();
  bool* ip = ill.data_ptr<bool>();
  at::parallel_for(0, N, 64, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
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
        "int batch) -> (Tensor cost, Tensor ill_conditioned)");
}

TORCH_LIBRARY_IMPL(bcr_torch, CPU, m) {
  m.impl("stationary_cost", &stationary::stationary_cost_cpu);
}
