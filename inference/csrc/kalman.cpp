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
// The per-run arithmetic is in kalman_core.h (shared with the fused closed-loop step).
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

#include "kalman_core.h"

namespace {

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
      ip[n] = draw_one(m_n, cp + n * d * d, z_n, d, w_n, l, col);
      if (ip[n] != 0)
        for (int64_t i = 0; i < d; ++i) w_n[i] = kNan;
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
