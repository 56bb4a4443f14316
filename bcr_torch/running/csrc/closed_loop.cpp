// Compiled CPU kernel of one closed-loop step of an indirect controller (bcr, ce) on a linear
// plant with an exact Kalman posterior (bcr_torch/running/compiled_step.py): the posterior
// draw, the Riccati solves of the drawn models, the gain, the input, the plant's step and its
// noise, the stage cost, the Kalman update with the drift, and the step's records (written
// into the simulation's preallocated trace), in one call per step.
//
// Hand-written because nothing maintained fuses a simulation step: in torch the step is about
// 300 small ops of a few microseconds each, which cost twice the arithmetic. The arithmetic
// is that of the library's own kernels, so the numbers are theirs: the draw and the Kalman
// step are the functions of inference/csrc/kalman_core.h, and the Riccati solve is the
// registered operator bcr_torch::dare (called through the dispatcher, once per step for the
// batch). Only the input, the plant step and its noise, the costs and the records are written
// here (a few dot products and sums, whose order may differ from torch's by round-off).
//
// The kernel never decides an unusual step. It reports, and changes nothing, when a run's
// covariance cannot be factored, a drawn model has no stabilising solution, or a run's state
// leaves the divergence bound: the caller then runs that step on the reference path (its
// redraws, its masks). The random numbers come in from the caller, drawn from the
// simulation's own generators in the reference path's order: common random numbers and
// checkpoints stay exact.
//
// Registered as the torch operator bcr_loop::step (torch.library); built on first use with
// torch.utils.cpp_extension.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <optional>
#include <tuple>
#include <vector>

#include "kalman_core.h"

namespace {

// What the step reports (bcr_torch.running.compiled_step.StepStatus).
enum StepStatus : int64_t { DONE = 0, DRAW_FAILED = 1, SOLVE_FAILED = 2, DIVERGED = 3 };

struct Operand {  // (1 or N, r, c) contiguous float64, or (r, c): batch 1 is shared
  const double* data;
  int64_t step;
  const double* at(int64_t i) const { return data + i * step; }
};

Operand operand(const at::Tensor& t, int64_t N, int64_t r, int64_t c, const char* name) {
  const bool shared = t.dim() == 2;
  TORCH_CHECK(t.scalar_type() == at::kDouble && t.is_contiguous() && (shared || t.dim() == 3) &&
                  t.size(-2) == r && t.size(-1) == c && (shared || t.size(0) == N ||
                                                         t.size(0) == 1),
              "bcr_loop::step: ", name, " must be a contiguous float64 (", r, ", ", c,
              ") or (1 or ", N, ", ", r, ", ", c, ") tensor");
  return Operand{t.data_ptr<double>(), shared || t.size(0) == 1 ? 0 : r * c};
}

const double* rows(const at::Tensor& t, int64_t N, int64_t c, const char* name) {
  TORCH_CHECK(t.scalar_type() == at::kDouble && t.is_contiguous() && t.dim() == 2 &&
                  t.size(0) == N && t.size(1) == c,
              "bcr_loop::step: ", name, " must be a contiguous float64 (", N, ", ", c,
              ") tensor");
  return t.data_ptr<double>();
}

// x' M x for one run, M (n x n), in the order of the torch path's (x' M) x.
double quadratic(const double* M, const double* x, int64_t n) {
  double total = 0.0;
  for (int64_t j = 0; j < n; ++j) {
    double column = 0.0;
    for (int64_t i = 0; i < n; ++i) column += x[i] * M[i * n + j];
    total += column * x[j];
  }
  return total;
}

using Dare = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>(
    const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
    const std::optional<at::Tensor>&, const std::optional<at::Tensor>&, int64_t, int64_t,
    int64_t, double, double, bool, double);

// One step for N runs. mean (N, d), cov (N, d, d), drift (1 or N, d, d) or none, alpha the
// Robbins-Monro step (needs drift) or none, obs_noise (1 or N, n, n): the filter's model of
// y = [F G] [x; u] + xi, d = n (n + m). z (N, d): the draw's standard normals; temperature T:
// w = mean + sqrt(T) (draw - mean), exactly the mean at T = 0 (z unused). Q, R: the cost;
// F, G: the true plants, noise_factor (1 or N, n, n) their noise's factor L (xi = L e) and
// e (N, n) the step's standard normals; optimal (1 or N, m, n): the plants' optimal gains
// (for the gain error); x (N, n) the states; bound: the divergence bound; max_iter: doubling
// steps of the Riccati solves; keep (N, m, n) or none: the gains a run keeps where its model
// has no stabilising solution (ce; without it such a step is handed back: bcr redraws).
// records: the trace's gain_error (T, N), gain_first (T, N), cost (T, N), gain_mean (T, m, n),
// gain_var (T, m, n), states (T, k, n), param_mean (T, N), param_std (T, N) and
// max_state_norm (N,), float64 and contiguous; step t's rows are written (the first eight
// also on a step handed back, which the reference path then writes again; max_state_norm
// only when the step is done).
// -> (status, gain (N, m, n), solved (N,) bool, x_next (N, n), norm (N,), new mean, new cov,
// new drift (N, d, d) or empty, ok (N,) bool: the run's update was finite (where not, the run
// keeps its old mean, cov and drift, as Filter.update)). When status is not DONE the other
// outputs are undefined and the caller's state is untouched.
std::tuple<int64_t, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor,
           at::Tensor, at::Tensor>
step_cpu(const at::Tensor& mean, const at::Tensor& cov, const std::optional<at::Tensor>& drift,
         std::optional<double> alpha, const at::Tensor& obs_noise, const at::Tensor& z,
         double temperature, const at::Tensor& Q, const at::Tensor& R, const at::Tensor& F,
         const at::Tensor& G, const at::Tensor& noise_factor, const at::Tensor& noise_z,
         const at::Tensor& optimal, const at::Tensor& x, double bound, int64_t max_iter,
         const std::optional<at::Tensor>& keep, int64_t t, at::TensorList records) {
  TORCH_CHECK(x.dim() == 2 && G.dim() >= 2 && mean.dim() == 2,
              "bcr_loop::step: x and mean must be (batch, size) tensors");
  const int64_t N = x.size(0), n = x.size(1), m = G.size(-1), c = n + m, d = n * c;
  TORCH_CHECK(N >= 1, "bcr_loop::step: needs at least one run");
  TORCH_CHECK(temperature >= 0.0 && std::isfinite(temperature),
              "bcr_loop::step: temperature must be finite and >= 0");
  const double *mp = rows(mean, N, d, "mean"), *xp = rows(x, N, n, "x"),
               *ep = rows(noise_z, N, n, "noise_z");
  const double* zp = temperature == 0.0 ? nullptr : rows(z, N, d, "z");
  const Operand P = operand(cov, N, d, d, "cov"), on = operand(obs_noise, N, n, n, "obs_noise"),
                q = operand(Q, N, n, n, "Q"), r = operand(R, N, m, m, "R"),
                f = operand(F, N, n, n, "F"), g = operand(G, N, n, m, "G"),
                lf = operand(noise_factor, N, n, n, "noise_factor"),
                opt = operand(optimal, N, m, n, "optimal");
  // The trace's buffers, row t.
  TORCH_CHECK(records.size() == 9, "bcr_loop::step: records must be the 9 trace buffers");
  for (const at::Tensor& r : records)
    TORCH_CHECK(r.scalar_type() == at::kDouble && r.is_contiguous(),
                "bcr_loop::step: records must be contiguous float64");
  const int64_t T = records[0].size(0), kept_states = records[5].size(1);
  TORCH_CHECK(t >= 0 && t < T, "bcr_loop::step: t out of the trace's range");
  for (int r : {0, 1, 2, 6, 7})
    TORCH_CHECK(records[r].dim() == 2 && records[r].size(0) == T && records[r].size(1) == N,
                "bcr_loop::step: per-run records must be (T, N)");
  for (int r : {3, 4})
    TORCH_CHECK(records[r].dim() == 3 && records[r].size(0) == T && records[r].size(1) == m &&
                records[r].size(2) == n, "bcr_loop::step: gain records must be (T, m, n)");
  TORCH_CHECK(records[5].dim() == 3 && records[5].size(0) == T && kept_states <= N &&
              records[5].size(2) == n, "bcr_loop::step: states must be (T, k <= N, n)");
  TORCH_CHECK(records[8].dim() == 1 && records[8].size(0) == N,
              "bcr_loop::step: max_state_norm must be (N,)");
  double *error_row = records[0].data_ptr<double>() + t * N,
         *first_row = records[1].data_ptr<double>() + t * N,
         *cost_row = records[2].data_ptr<double>() + t * N,
         *gain_mean = records[3].data_ptr<double>() + t * m * n,
         *gain_var = records[4].data_ptr<double>() + t * m * n,
         *states_row = records[5].data_ptr<double>() + t * kept_states * n,
         *param_mean = records[6].data_ptr<double>() + t * N,
         *param_std = records[7].data_ptr<double>() + t * N,
         *max_norm = records[8].data_ptr<double>();
  TORCH_CHECK(P.step != 0 || N == 1, "bcr_loop::step: cov needs one per run");
  Operand om{nullptr, 0};
  if (drift) om = operand(*drift, N, d, d, "drift");
  TORCH_CHECK(!alpha || om.data, "bcr_loop::step: alpha needs a drift covariance");
  const auto f64 = mean.options();
  at::Tensor empty = at::empty({0}, f64);
  auto fail = [&](StepStatus s) {
    at::Tensor none = at::empty({0}, f64.dtype(at::kBool));
    return std::make_tuple(static_cast<int64_t>(s), empty, none, empty, empty, empty, empty,
                           empty, none);
  };

  // 1. The drawn models [F G] (N, n, c), split into their F and G for the solver.
  at::Tensor Fw = at::empty({N, n, n}, f64), Gw = at::empty({N, n, m}, f64);
  double *fwp = Fw.data_ptr<double>(), *gwp = Gw.data_ptr<double>();
  std::vector<char> drawn(N, 1);
  const double scale = std::sqrt(temperature);
  at::parallel_for(0, N, 8, [&](int64_t begin, int64_t end) {
    std::vector<double> scratch(d * d + 3 * d);
    double *l = scratch.data(), *col = l + d * d, *draw = col + d, *w = draw + d;
    for (int64_t i = begin; i < end; ++i) {
      const double* m_i = mp + i * d;
      if (zp == nullptr) {  // T = 0: the mean itself (inference.base.temper)
        for (int64_t a = 0; a < d; ++a) w[a] = m_i[a];
      } else {
        if (draw_one(m_i, P.at(i), zp + i * d, d, draw, l, col) != 0) {
          drawn[i] = 0;
          continue;
        }
        if (temperature == 1.0) {
          for (int64_t a = 0; a < d; ++a) w[a] = draw[a];
        } else {  // as temper: mean + sqrt(T) (draw - mean)
          for (int64_t a = 0; a < d; ++a) w[a] = m_i[a] + scale * (draw[a] - m_i[a]);
        }
      }
      for (int64_t a = 0; a < n; ++a) {
        for (int64_t b = 0; b < n; ++b) fwp[i * n * n + a * n + b] = w[a * c + b];
        for (int64_t b = 0; b < m; ++b) gwp[i * n * m + a * m + b] = w[a * c + n + b];
      }
    }
  });
  for (int64_t i = 0; i < N; ++i)
    if (!drawn[i]) return fail(DRAW_FAILED);

  // 2. Their LQR gains: the library's solver, as the controller calls it (solve_dare with
  // validate=False: newton_iter 8, tolerances sqrt(eps)).
  static const auto dare = c10::Dispatcher::singleton()
                               .findSchemaOrThrow("bcr_torch::dare", "")
                               .typed<Dare>();
  const double eps = std::numeric_limits<double>::epsilon();
  const at::Tensor Qs = Q.dim() == 2 ? Q.unsqueeze(0) : Q, Rs = R.dim() == 2 ? R.unsqueeze(0) : R;
  auto solved = dare.call(Fw, Gw, Qs, Rs, std::nullopt, std::nullopt, N, max_iter, 8,
                          std::sqrt(eps), std::sqrt(eps), false, eps);
  at::Tensor gain = std::get<1>(solved);  // our own tensor: kept gains are written into it
  const int64_t* status = std::get<2>(solved).data_ptr<int64_t>();
  at::Tensor solved_ok = at::empty({N}, f64.dtype(at::kBool));
  bool* sp = solved_ok.data_ptr<bool>();
  if (keep)
    TORCH_CHECK(keep->scalar_type() == at::kDouble && keep->is_contiguous() &&
                    keep->dim() == 3 && keep->size(0) == N && keep->size(1) == m &&
                    keep->size(2) == n,
                "bcr_loop::step: keep must be a contiguous float64 (", N, ", ", m, ", ", n,
                ") tensor");
  const double* kept = keep ? keep->data_ptr<double>() : nullptr;
  for (int64_t i = 0; i < N; ++i) {
    sp[i] = status[i] == 0;
    if (sp[i]) continue;
    if (kept == nullptr) return fail(SOLVE_FAILED);
    double* K = gain.data_ptr<double>() + i * m * n;
    for (int64_t b = 0; b < m * n; ++b) K[b] = kept[i * m * n + b];
  }

  // 3. Act, step the plant, price the step, learn from the transition, record.
  at::Tensor x_next = at::empty({N, n}, f64), norm = at::empty({N}, f64),
             mean_out = at::empty({N, d}, f64), cov_out = at::empty({N, d, d}, f64),
             drift_out = at::empty({alpha ? N : 0, d, d}, f64),
             ok = at::empty({N}, f64.dtype(at::kBool));
  const double* kp = gain.data_ptr<double>();
  double *xo = x_next.data_ptr<double>(), *no = norm.data_ptr<double>(),
         *mo = mean_out.data_ptr<double>(), *po = cov_out.data_ptr<double>(),
         *dout = alpha ? drift_out.data_ptr<double>() : nullptr;
  bool* okp = ok.data_ptr<bool>();
  const double a = alpha ? *alpha : 0.0;
  std::vector<char> fine(N, 1);
  at::parallel_for(0, N, 8, [&](int64_t begin, int64_t end) {
    std::vector<double> scratch(n * d + n * n + n + c + d);
    double *HP = scratch.data(), *S = HP + n * d, *nu = S + n * n, *context = nu + n,
           *shift = context + c;
    for (int64_t i = begin; i < end; ++i) {
      const double *K = kp + i * m * n, *x_i = xp + i * n, *F_i = f.at(i), *G_i = g.at(i),
                   *L_i = lf.at(i), *e_i = ep + i * n;
      double* u = context + n;
      for (int64_t k = 0; k < m; ++k) {  // u = -K x
        double s = 0.0;
        for (int64_t j = 0; j < n; ++j) s += K[k * n + j] * x_i[j];
        u[k] = -s;
      }
      for (int64_t j = 0; j < n; ++j) context[j] = x_i[j];
      double* y = xo + i * n;  // x_next = (L e + F x) + G u, as the plant's addmm pair
      double sq = 0.0;
      for (int64_t k = 0; k < n; ++k) {
        double xi = 0.0, fx = 0.0, gu = 0.0;
        for (int64_t j = 0; j < n; ++j) xi += L_i[k * n + j] * e_i[j];
        for (int64_t j = 0; j < n; ++j) fx += F_i[k * n + j] * x_i[j];
        for (int64_t j = 0; j < m; ++j) gu += G_i[k * m + j] * u[j];
        y[k] = (xi + fx) + gu;
        sq += y[k] * y[k];
      }
      no[i] = std::sqrt(sq);
      if (!(no[i] < bound)) {  // NaN too
        fine[i] = 0;
        continue;
      }
      cost_row[i] = quadratic(q.at(i), x_i, n) + quadratic(r.at(i), u, m);
      double err = 0.0;
      const double* K_opt = opt.at(i);
      for (int64_t k = 0; k < m * n; ++k) err += std::fabs(K[k] - K_opt[k]);
      error_row[i] = err / static_cast<double>(m * n);
      first_row[i] = K[0];
      if (i < kept_states)
        for (int64_t j = 0; j < n; ++j) states_row[i * n + j] = x_i[j];
      // The filter's Kalman step (kalman_core.h), committed as Filter.update commits it.
      double *m_i = mo + i * d, *c_i = po + i * d * d;
      const double *m_old = mp + i * d, *c_old = P.at(i);
      bool finite = step_one(m_old, c_old, om.data ? om.at(i) : nullptr, on.at(i), context, y,
                             n, c, m_i, c_i, shift, HP, S, nu);
      if (finite) {
        double total = output_sum(m_i, d) + output_sum(c_i, d * d);
        if (alpha) {
          adapt_drift(om.at(i), shift, a, d, dout + i * d * d);
          total += output_sum(dout + i * d * d, d * d);
        }
        finite = std::isfinite(total);
      }
      okp[i] = finite;
      if (!finite) {  // the run keeps its state
        for (int64_t b = 0; b < d; ++b) m_i[b] = m_old[b];
        for (int64_t b = 0; b < d * d; ++b) c_i[b] = c_old[b];
        if (alpha)
          for (int64_t b = 0; b < d * d; ++b) dout[i * d * d + b] = om.at(i)[b];
      }
      param_mean[i] = m_i[0];  // the first parameter's posterior mean and std
      param_std[i] = std::sqrt(std::max(c_i[0], 0.0));
    }
  });
  for (int64_t i = 0; i < N; ++i)
    if (!fine[i]) return fail(DIVERGED);
  // The gains' mean and (unbiased) variance over the runs, two passes; NaN variance for one run.
  for (int64_t k = 0; k < m * n; ++k) {
    double total = 0.0;
    for (int64_t i = 0; i < N; ++i) total += kp[i * m * n + k];
    const double mean_k = total / static_cast<double>(N);
    double spread = 0.0;
    for (int64_t i = 0; i < N; ++i) {
      const double dev = kp[i * m * n + k] - mean_k;
      spread += dev * dev;
    }
    gain_mean[k] = mean_k;
    gain_var[k] = N > 1 ? spread / static_cast<double>(N - 1) : kNan;
  }
  for (int64_t i = 0; i < N; ++i) max_norm[i] = std::max(max_norm[i], no[i]);
  return std::make_tuple(static_cast<int64_t>(DONE), gain, solved_ok, x_next, norm, mean_out,
                         cov_out, drift_out, ok);
}

}  // namespace

TORCH_LIBRARY(bcr_loop, m) {
  m.def("step(Tensor mean, Tensor cov, Tensor? drift, float? alpha, Tensor obs_noise, "
        "Tensor z, float temperature, Tensor Q, Tensor R, Tensor F, Tensor G, "
        "Tensor noise_factor, Tensor noise_z, Tensor optimal, Tensor x, float bound, "
        "int max_iter, Tensor? keep, int t, Tensor(a!)[] records) -> (int status, "
        "Tensor gain, Tensor solved, Tensor x_next, Tensor norm, Tensor mean, Tensor cov, "
        "Tensor drift, Tensor ok)");
}

TORCH_LIBRARY_IMPL(bcr_loop, CPU, m) { m.impl("step", &step_cpu); }
