// Compiled CPU kernel of the Kalman filter's KroneckerObservation step (inference/kalman.py):
// predict P + Omega, H P and S = H P H^T + R from P's rows weighted by z (H = kron(I_k, z^T)
// is never built), the innovation, Cholesky of S, the whitened gain W = L^-1 H P, the mean
// shift W^T L^-1 nu and the symmetric downdate P - W^T W (of P's symmetric part), then
// (optionally) the Robbins-Monro drift adaptation and the commit's finiteness test -- one run
// at a time. Also a
// batched Cholesky factorisation of small matrices (inference._linalg.cholesky_ex) and one
// Gaussian draw per run (GaussianFilter.sample).
//
// Hand-written because no maintained library fuses this: torch runs each of these steps as
// a batched op that makes its own pass over the (B, d, d) covariances (the update is bound by
// those passes, not by flops), and LAPACK/BLAS solve one small problem per call. Here one
// run's P (d = 24: 4.6 kB) stays in L1 from the predict to the symmetrised result. Runs never
// touch each other: a run whose S is not numerically positive definite gets NaN in all its
// outputs (the torch path does the same), so Filter.update rejects it alone and flags ok.
//
// Registered as the torch operators inference_kalman::kron_step, ::cholesky and
// ::gaussian_draw (torch.library); built on first use by inference/_kalman_kernel.py with
// torch.utils.cpp_extension.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

namespace {

constexpr double kNan = std::numeric_limits<double>::quiet_NaN();

// A batch operand: (1 or N, ...) contiguous float64; batch 1 is shared by every run.
struct Operand {
  const double* data;
  int64_t step;
  const double* at(int64_t i) const { return data + i * step; }
};

Operand operand(const at::Tensor& t, int64_t N, int64_t rows, int64_t cols, const char* name) {
  TORCH_CHECK(t.scalar_type() == at::kDouble && t.dim() == 3 && t.is_contiguous() &&
                  t.size(1) == rows && t.size(2) == cols,
              "inference_kalman::kron_step: ", name, " must be a contiguous float64 (batch, ",
              rows, ", ", cols, ") tensor");
  TORCH_CHECK(t.size(0) == N || t.size(0) == 1, "inference_kalman::kron_step: ", name,
              " has batch ", t.size(0), ", expected 1 or ", N);
  return Operand{t.data_ptr<double>(), t.size(0) == 1 ? 0 : rows * cols};
}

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

// mean (N, d), cov (N, d, d), drift (1 or N, d, d) or none, R (1 or N, k, k), z (N, c),
// y (N, k), all contiguous float64, alpha: the Robbins-Monro step (none: the drift is not
// adapted) -> (new mean (N, d), new cov (N, d, d), shift (N, d), adapted drift (N, d, d)
// or empty, finite (N,) bool: every output of the run finite).
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> kron_step_cpu(
    const at::Tensor& mean, const at::Tensor& cov, const std::optional<at::Tensor>& drift,
    const at::Tensor& R, const at::Tensor& z, const at::Tensor& y,
    std::optional<double> alpha) {
  TORCH_CHECK(mean.dim() == 2 && z.dim() == 2 && y.dim() == 2,
              "inference_kalman::kron_step: mean, z and y must be (batch, size) tensors");
  const int64_t N = mean.size(0), d = mean.size(1), c = z.size(1), k = y.size(1);
  TORCH_CHECK(k * c == d && z.size(0) == N && y.size(0) == N,
              "inference_kalman::kron_step: expected d = k c and one z, y per run");
  for (const at::Tensor* t : {&mean, &z, &y})
    TORCH_CHECK(t->scalar_type() == at::kDouble && t->is_contiguous(),
                "inference_kalman::kron_step: mean, z and y must be contiguous float64");
  const Operand p = operand(cov, N, d, d, "cov"), r = operand(R, N, k, k, "R");
  TORCH_CHECK(p.step != 0 || N == 1, "inference_kalman::kron_step: cov needs one per run");
  Operand q{nullptr, 0};
  if (drift) q = operand(*drift, N, d, d, "drift");
  TORCH_CHECK(!alpha || q.data, "inference_kalman::kron_step: alpha needs a drift");
  at::Tensor mean_out = at::empty({N, d}, mean.options());
  at::Tensor cov_out = at::empty({N, d, d}, mean.options());
  at::Tensor shift = at::empty({N, d}, mean.options());
  at::Tensor drift_out = at::empty({alpha ? N : 0, d, d}, mean.options());
  at::Tensor finite = at::empty({N}, mean.options().dtype(at::kBool));
  const double *mp = mean.data_ptr<double>(), *zp = z.data_ptr<double>(),
               *yp = y.data_ptr<double>();
  double *mo = mean_out.data_ptr<double>(), *co = cov_out.data_ptr<double>(),
         *so = shift.data_ptr<double>(), *dout = drift_out.data_ptr<double>();
  bool* fo = finite.data_ptr<bool>();
  const double a = alpha ? *alpha : 0.0;
  // Each run is independent; at::parallel_for follows torch.set_num_threads.
  at::parallel_for(0, N, 8, [&](int64_t begin, int64_t end) {
    std::vector<double> scratch(k * d + k * k + k);
    double *HP = scratch.data(), *S = HP + k * d, *nu = S + k * k;
    for (int64_t i = begin; i < end; ++i) {
      double *m_i = mo + i * d, *c_i = co + i * d * d, *s_i = so + i * d;
      if (!step_one(mp + i * d, p.at(i), q.data ? q.at(i) : nullptr, r.at(i), zp + i * c,
                    yp + i * k, k, c, m_i, c_i, s_i, HP, S, nu)) {
        for (int64_t b = 0; b < d; ++b) m_i[b] = s_i[b] = kNan;
        for (int64_t b = 0; b < d * d; ++b) c_i[b] = kNan;
      }
      double total = output_sum(m_i, d) + output_sum(c_i, d * d);
      if (alpha) {
        double* o_i = dout + i * d * d;
        adapt_drift(q.at(i), s_i, a, d, o_i);
        total += output_sum(o_i, d * d);
      }
      fo[i] = std::isfinite(total);
    }
  });
  return {mean_out, cov_out, shift, drift_out, finite};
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

at::Tensor checked_batch(const at::Tensor& A, const char* op) {
  TORCH_CHECK(A.scalar_type() == at::kDouble && A.dim() == 3 && A.is_contiguous() &&
                  A.size(1) == A.size(2),
              "inference_kalman::", op, ": A must be a contiguous float64 (batch, d, d) tensor");
  return A;
}

// Lower Cholesky factors of a batch of symmetric (N, d, d) matrices, info (N,) int32 as
// torch.linalg.cholesky_ex. Hand-written because torch's batched cholesky_ex calls LAPACK
// once per small matrix and adds layout copies and a tril pass (about 2 us per 24 x 24
// matrix, against about 1.1 us here).
std::tuple<at::Tensor, at::Tensor> cholesky_cpu(const at::Tensor& A) {
  checked_batch(A, "cholesky");
  const int64_t N = A.size(0), d = A.size(1);
  at::Tensor L = at::empty({N, d, d}, A.options());
  at::Tensor info = at::empty({N}, A.options().dtype(at::kInt));
  const double* ap = A.data_ptr<double>();
  double* lp = L.data_ptr<double>();
  int32_t* ip = info.data_ptr<int32_t>();
  at::parallel_for(0, N, 8, [&](int64_t begin, int64_t end) {
    std::vector<double> col(d);
    for (int64_t n = begin; n < end; ++n)
      ip[n] = cholesky_one(ap + n * d * d, lp + n * d * d, d, col.data());
  });
  return {L, info};
}

// One draw per run from N(mean, cov): w = mean + L z with L the Cholesky factor of cov (N,
// d, d), z (N, d) standard normals -> (w (N, d), info (N,) int32 of the factorisation; w is
// NaN where info != 0). The factor never leaves the run's scratch (L1): one pass over cov.
std::tuple<at::Tensor, at::Tensor> gaussian_draw_cpu(const at::Tensor& mean,
                                                     const at::Tensor& cov, const at::Tensor& z) {
  checked_batch(cov, "gaussian_draw");
  const int64_t N = cov.size(0), d = cov.size(1);
  for (const at::Tensor* t : {&mean, &z})
    TORCH_CHECK(t->scalar_type() == at::kDouble && t->is_contiguous() && t->dim() == 2 &&
                    t->size(0) == N && t->size(1) == d,
                "inference_kalman::gaussian_draw: mean and z must be contiguous float64 (",
                N, ", ", d, ") tensors");
  at::Tensor w = at::empty({N, d}, mean.options());
  at::Tensor info = at::empty({N}, mean.options().dtype(at::kInt));
  const double *mp = mean.data_ptr<double>(), *cp = cov.data_ptr<double>(),
               *zp = z.data_ptr<double>();
  double* wp = w.data_ptr<double>();
  int32_t* ip = info.data_ptr<int32_t>();
  at::parallel_for(0, N, 8, [&](int64_t begin, int64_t end) {
    std::vector<double> scratch(d * d + d);
    double *l = scratch.data(), *col = l + d * d;
    for (int64_t n = begin; n < end; ++n) {
      const double *m_n = mp + n * d, *z_n = zp + n * d;
      double* w_n = wp + n * d;
      ip[n] = cholesky_one(cp + n * d * d, l, d, col);
      if (ip[n] != 0) {
        for (int64_t i = 0; i < d; ++i) w_n[i] = kNan;
        continue;
      }
      // (L z)_i summed over j = 0, 1, ..., i; j outermost so that the d running sums are
      // independent (one sum per row would be a chain of dependent adds).
      double* acc = col;
      for (int64_t i = 0; i < d; ++i) acc[i] = 0.0;
      for (int64_t j = 0; j < d; ++j) {
        const double zj = z_n[j];
        for (int64_t i = j; i < d; ++i) acc[i] += l[i * d + j] * zj;
      }
      for (int64_t i = 0; i < d; ++i) w_n[i] = m_n[i] + acc[i];
    }
  });
  return {w, info};
}

}  // namespace

TORCH_LIBRARY(inference_kalman, m) {
  m.def("kron_step(Tensor mean, Tensor cov, Tensor? drift, Tensor R, Tensor z, Tensor y, "
        "float? alpha) -> (Tensor mean, Tensor cov, Tensor shift, Tensor drift_out, "
        "Tensor finite)");
  m.def("cholesky(Tensor A) -> (Tensor L, Tensor info)");
  m.def("gaussian_draw(Tensor mean, Tensor cov, Tensor z) -> (Tensor w, Tensor info)");
}

TORCH_LIBRARY_IMPL(inference_kalman, CPU, m) {
  m.impl("kron_step", &kron_step_cpu);
  m.impl("cholesky", &cholesky_cpu);
  m.impl("gaussian_draw", &gaussian_draw_cpu);
}
