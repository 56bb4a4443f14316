// The per-run arithmetic of the compiled Kalman kernels (inference/csrc/kalman.cpp): the
// Kronecker-structured Kalman step, the Robbins-Monro drift update, the finiteness sum, a small
// Cholesky factorisation and one Gaussian draw. A header so that a fused closed-loop step
// (bcr_torch/running/csrc/closed_loop.cpp) runs the same operations in the same order as the
// filter's own kernel, and so gets the same numbers; each compiled library includes it in
// exactly one translation unit (hence the internal linkage).

#pragma once

#include <cmath>
#include <cstdint>
#include <limits>

namespace {

constexpr double kNan = std::numeric_limits<double>::quiet_NaN();

// One run. P (d x d) is the predicted covariance, written in place into cov_out; HP, W
// (k x d) and S (k x k), nu (k) are scratch. Returns false when S's Cholesky fails.
bool step_one(const double* mean, const double* cov, const double* drift, const double* R,
              const double* z, const double* y, int64_t k, int64_t c, double* mean_out,
              double* cov_out, double* shift_out, double* HP, double* S, double* nu) {
  const int64_t d = k * c;
  // Predict: P = cov + Omega (into cov_out, which is then downdated in place).
  double* P = cov_out;
  if (drift) {
    for (int64_t a = 0; a < d * d; ++a) P[a] = cov[a] + drift[a];
  } else {
    for (int64_t a = 0; a < d * d; ++a) P[a] = cov[a];
  }
  // Its symmetric part (the inputs are symmetric up to round-off, e.g. a user's prior): the
  // downdate below then needs only the lower triangle.
  for (int64_t a = 0; a < d; ++a)
    for (int64_t b = 0; b < a; ++b) {
      const double v = 0.5 * (P[a * d + b] + P[b * d + a]);
      P[a * d + b] = v;
      P[b * d + a] = v;
    }
  // H P: row i is sum_j z_j P[i c + j, :].
  for (int64_t i = 0; i < k; ++i) {
    double* row = HP + i * d;
    for (int64_t b = 0; b < d; ++b) row[b] = 0.0;
    for (int64_t j = 0; j < c; ++j) {
      const double w = z[j];
      const double* prow = P + (i * c + j) * d;
      for (int64_t b = 0; b < d; ++b) row[b] += w * prow[b];
    }
  }
  // S = H P H^T + R and the innovation nu = y - Theta z.
  for (int64_t i = 0; i < k; ++i) {
    for (int64_t l = 0; l < k; ++l) {
      double s = 0.0;
      for (int64_t j = 0; j < c; ++j) s += HP[i * d + l * c + j] * z[j];
      S[i * k + l] = s + R[i * k + l];
    }
    double pred = 0.0;
    for (int64_t j = 0; j < c; ++j) pred += mean[i * c + j] * z[j];
    nu[i] = y[i] - pred;
  }
  // Cholesky S = L L^T in place (lower triangle; reads S's lower triangle like LAPACK).
  for (int64_t j = 0; j < k; ++j) {
    double diag = S[j * k + j];
    for (int64_t l = 0; l < j; ++l) diag -= S[j * k + l] * S[j * k + l];
    if (!(diag > 0.0) || !std::isfinite(diag)) return false;
    const double ljj = std::sqrt(diag);
    S[j * k + j] = ljj;
    for (int64_t i = j + 1; i < k; ++i) {
      double s = S[i * k + j];
      for (int64_t l = 0; l < j; ++l) s -= S[i * k + l] * S[j * k + l];
      S[i * k + j] = s / ljj;
    }
  }
  // Forward substitution, in place: W = L^-1 H P, nu <- L^-1 nu.
  for (int64_t i = 0; i < k; ++i) {
    double* row = HP + i * d;
    double v = nu[i];
    for (int64_t l = 0; l < i; ++l) {
      const double s = S[i * k + l];
      const double* prev = HP + l * d;
      for (int64_t b = 0; b < d; ++b) row[b] -= s * prev[b];
      v -= s * nu[l];
    }
    const double inv = S[i * k + i];
    for (int64_t b = 0; b < d; ++b) row[b] /= inv;
    nu[i] = v / inv;
  }
  // Mean: shift = W^T (L^-1 nu).
  for (int64_t b = 0; b < d; ++b) shift_out[b] = 0.0;
  for (int64_t i = 0; i < k; ++i)
    for (int64_t b = 0; b < d; ++b) shift_out[b] += nu[i] * HP[i * d + b];
  for (int64_t b = 0; b < d; ++b) mean_out[b] = mean[b] + shift_out[b];
  // Covariance: P - W^T W on the lower triangle (the inner loop runs along a row, so it
  // vectorises), mirrored to the upper: exactly symmetric, half the work of the full product.
  for (int64_t a = 0; a < d; ++a) {
    double* row = P + a * d;
    for (int64_t i = 0; i < k; ++i) {
      const double w = HP[i * d + a];
      const double* wrow = HP + i * d;
      for (int64_t b = 0; b <= a; ++b) row[b] -= w * wrow[b];
    }
  }
  for (int64_t a = 0; a < d; ++a)
    for (int64_t b = a + 1; b < d; ++b) P[a * d + b] = P[b * d + a];
  return true;
}

// Robbins-Monro adaptation of the drift covariance, as inference.drift.RobbinsMonroDrift:
// Omega_out = (1 - alpha) Omega + alpha s s^T for the run's mean shift s (d). Fused here
// because on the torch side it is one more full pass over the (B, d, d) drift covariances.
void adapt_drift(const double* __restrict drift, const double* __restrict shift, double alpha,
                 int64_t d, double* __restrict out) {
  const double keep = 1.0 - alpha;
  for (int64_t a = 0; a < d; ++a) {  // lower triangle, mirrored: exactly symmetric
    const double sa = alpha * shift[a];
    for (int64_t b = 0; b <= a; ++b) out[a * d + b] = keep * drift[a * d + b] + sa * shift[b];
  }
  for (int64_t a = 0; a < d; ++a)
    for (int64_t b = a + 1; b < d; ++b) out[a * d + b] = out[b * d + a];
}

// Sum of the run's outputs: non-finite iff some entry is (inf - inf is NaN) or it overflows,
// the test Filter.update applies to every backend's new state (one fused pass here). Four
// independent partial sums: one running sum is a chain of dependent adds (latency-bound,
// about 1.5 us per run at d = 24); four lanes vectorise.
double output_sum(const double* a, int64_t size) {
  double s[4] = {0.0, 0.0, 0.0, 0.0};
  int64_t i = 0;
  for (; i + 4 <= size; i += 4)
    for (int lane = 0; lane < 4; ++lane) s[lane] += a[i + lane];
  for (int64_t j = i; j < size; ++j) s[0] += a[j];
  return (s[0] + s[1]) + (s[2] + s[3]);
}

// Lower Cholesky factor l (d x d, zeros above the diagonal) of the symmetric a, reading its
// lower triangle (as LAPACK's potrf); returns 0, or j + 1 for the first pivot j that is not
// positive or NaN (as LAPACK; l is then incomplete). col (d) is scratch. Right-looking
// (outer-product) order with the pivot column copied to a contiguous vector, so the inner
// loop runs along a row with independent entries and vectorises without reassociation; each
// entry receives its subtractions in the order k = 0, 1, ..., as in the left-looking form.
int32_t cholesky_one(const double* __restrict a, double* __restrict l, int64_t d,
                     double* __restrict col) {
  for (int64_t i = 0; i < d; ++i)
    for (int64_t j = 0; j < d; ++j) l[i * d + j] = j <= i ? a[i * d + j] : 0.0;
  for (int64_t k = 0; k < d; ++k) {
    const double pivot = l[k * d + k];
    if (!(pivot > 0.0)) return static_cast<int32_t>(k + 1);  // an inf pivot passes, as LAPACK
    const double lkk = std::sqrt(pivot);
    l[k * d + k] = lkk;
    for (int64_t i = k + 1; i < d; ++i) {
      l[i * d + k] /= lkk;
      col[i] = l[i * d + k];
    }
    // Trailing update of the lower triangle: l[i][j] -= l[i][k] l[j][k], k < j <= i.
    for (int64_t i = k + 1; i < d; ++i) {
      const double lik = col[i];
      double* __restrict row = l + i * d;
      for (int64_t j = k + 1; j <= i; ++j) row[j] -= lik * col[j];
    }
  }
  return 0;
}


// One draw w = m + L z from N(m, cov) for one run: l (d x d) and col (d) are scratch (l holds
// the factor afterwards). Returns the factorisation's info as cholesky_one (w is left unset
// when it is not 0). (L z)_i is summed over j = 0, 1, ..., i with j outermost, so that the d
// running sums are independent (one sum per row would be a chain of dependent adds).
int32_t draw_one(const double* __restrict m, const double* __restrict cov,
                 const double* __restrict z, int64_t d, double* __restrict w,
                 double* __restrict l, double* __restrict col) {
  const int32_t info = cholesky_one(cov, l, d, col);
  if (info != 0) return info;
  double* acc = col;
  for (int64_t i = 0; i < d; ++i) acc[i] = 0.0;
  for (int64_t j = 0; j < d; ++j) {
    const double zj = z[j];
    for (int64_t i = j; i < d; ++i) acc[i] += l[i * d + j] * zj;
  }
  for (int64_t i = 0; i < d; ++i) w[i] = m[i] + acc[i];
  return 0;
}

}  // namespace
