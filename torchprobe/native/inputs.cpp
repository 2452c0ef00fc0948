// The planner's input values checked in one pass (torch.ops.torchprobe.plan_inputs_ok):
// true only where every check of torchprobe/planner/inputs.py would pass, so that the
// common case costs one call instead of some sixty small torch ops. It is stricter than
// those checks near their tolerances (half of each, and a margin on the determinant), so
// a borderline input answers false and the Python checks decide, with their messages.
// Shapes, dtypes and devices are the caller's to have checked; this reads values only.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <limits>

namespace {

struct Limits {
  double max_abs, prob_atol, sym_rtol;
};

template <typename scalar_t>
bool within(const scalar_t* x, int64_t n, double bound) {  // finite and |x| <= bound (NaN fails)
  for (int64_t i = 0; i < n; ++i)
    if (!(std::abs(static_cast<double>(x[i])) <= bound)) return false;
  return true;
}

// probability rows of K: finite, non-negative, summing to 1 within half the tolerance
template <typename scalar_t>
bool probability_row(const scalar_t* p, int64_t K, double atol) {
  double sum = 0;
  for (int64_t k = 0; k < K; ++k) {
    const double v = p[k];
    if (!(v >= 0 && v <= 1e30)) return false;
    sum += v;
  }
  return std::abs(sum - 1.0) <= 0.5 * atol;
}

// 2x2 covariances: within max_abs^2, symmetric within half the tolerance, positive definite
// with a margin on det (float32's rounding of a d - b c is below 1e-6 of |a d| + |b c|)
template <typename scalar_t>
bool covariance(const scalar_t* c, const Limits& lim) {
  const double a = c[0], b = c[1], b2 = c[2], d = c[3];
  const double bound = lim.max_abs * lim.max_abs * (1 - 1e-6);
  if (!(std::abs(a) <= bound && std::abs(b) <= bound && std::abs(b2) <= bound && std::abs(d) <= bound)) return false;
  const double scale = std::max(std::max(std::abs(a), std::abs(b)), std::max(std::abs(b2), std::abs(d)));
  if (!(std::abs(b - b2) <= 0.5 * (lim.sym_rtol * std::max(scale, 1e-30) + 1e-12))) return false;
  const double det = a * d - b * b2;
  return a > 0 && det > 1e-5 * (std::abs(a * d) + std::abs(b * b2));
}

template <typename scalar_t>
bool check(const at::Tensor& ego, const at::Tensor& reference, const at::Tensor& means, const at::Tensor& covs,
           const at::Tensor& probs, const bool* mask, const c10::optional<at::Tensor>& particles,
           const c10::optional<at::Tensor>& log_weights, const c10::optional<at::Tensor>& speed,
           const c10::optional<at::Tensor>& path, const c10::optional<at::Tensor>& warm,
           const c10::optional<at::Tensor>& cand_probs, const Limits& lim) {
  const int64_t B = means.size(0), N = means.size(1), K = means.size(2), T = means.size(3);
  const double bound = lim.max_abs * (1 - 1e-6);
  auto ptr = [](const at::Tensor& t) { return t.data_ptr<scalar_t>(); };
  if (!within(ptr(ego), ego.numel(), bound) || !within(ptr(reference), reference.numel(), bound)) return false;
  for (int64_t bn = 0; bn < B * N; ++bn) {  // the real agents' predictions only
    if (!mask[bn]) continue;
    if (!within(ptr(means) + bn * K * T * 2, K * T * 2, bound)) return false;
    if (!probability_row(ptr(probs) + bn * K, K, lim.prob_atol)) return false;
    const scalar_t* c = ptr(covs) + bn * K * T * 4;
    for (int64_t i = 0; i < K * T; ++i)
      if (!covariance(c + i * 4, lim)) return false;
  }
  if (particles.has_value()) {
    const at::Tensor& ph = *particles;
    if (!within(ptr(ph), ph.numel(), std::numeric_limits<double>::max())) return false;
    const at::Tensor& lw = *log_weights;
    const int64_t M = lw.size(-1);
    const scalar_t* w = ptr(lw);
    for (int64_t r = 0; r < lw.numel() / M; ++r) {  // no NaN nor +inf, logsumexp within half the tolerance
      double top = -std::numeric_limits<double>::infinity();
      for (int64_t m = 0; m < M; ++m) {
        const double v = w[r * M + m];
        if (std::isnan(v) || v == std::numeric_limits<double>::infinity()) return false;
        top = std::max(top, v);
      }
      if (!std::isfinite(top)) return false;
      double s = 0;
      for (int64_t m = 0; m < M; ++m) s += std::exp(static_cast<double>(w[r * M + m]) - top);
      if (!(std::abs(top + std::log(s)) <= 0.5 * lim.prob_atol)) return false;
    }
  }
  if (speed.has_value() && !within(ptr(*speed), speed->numel(), bound)) return false;
  if (path.has_value() && !within(ptr(*path), path->numel(), bound)) return false;
  if (warm.has_value() && !within(ptr(*warm), warm->numel(), bound)) return false;
  if (cand_probs.has_value()) {
    const int64_t C = cand_probs->size(1);
    const scalar_t* p = ptr(*cand_probs);
    for (int64_t b = 0; b < B; ++b)
      for (int64_t c = 0; c < C; ++c)
        for (int64_t n = 0; n < N; ++n)
          if (mask[b * N + n] && !probability_row(p + ((b * C + c) * N + n) * K, K, lim.prob_atol)) return false;
  }
  return true;
}

bool plan_inputs_ok(const at::Tensor& ego, const at::Tensor& reference, const at::Tensor& means,
                    const at::Tensor& covs, const at::Tensor& probs, const at::Tensor& mask,
                    const c10::optional<at::Tensor>& particles, const c10::optional<at::Tensor>& log_weights,
                    const c10::optional<at::Tensor>& speed, const c10::optional<at::Tensor>& path,
                    const c10::optional<at::Tensor>& warm, const c10::optional<at::Tensor>& cand_cost,
                    const c10::optional<at::Tensor>& cand_probs, double max_abs, double prob_atol, double sym_rtol) {
  TORCH_CHECK(means.dim() == 5 && covs.numel() == means.numel() * 2 && probs.numel() == means.numel() / means.size(3) / 2 &&
                  mask.numel() == means.size(0) * means.size(1) && mask.scalar_type() == at::kBool,
              "plan_inputs_ok: means (B, N, K, T, 2), covs (.., 2, 2), probs (B, N, K), mask (B, N) bool expected");
  TORCH_CHECK(particles.has_value() == log_weights.has_value(), "plan_inputs_ok: particles and log_weights together");
  if (cand_probs.has_value())
    TORCH_CHECK(cand_probs->dim() == 4 && cand_probs->size(0) == means.size(0) && cand_probs->size(2) == means.size(1) &&
                    cand_probs->size(3) == means.size(2),
                "plan_inputs_ok: candidate_probs (B, C, N, K) expected");
  const auto dt = means.scalar_type();
  if (dt != at::kFloat && dt != at::kDouble) return false;
  auto same = [&](const at::Tensor& t) { return t.scalar_type() == dt && t.is_contiguous() && t.device().is_cpu(); };
  auto opt = [&](const c10::optional<at::Tensor>& t) { return !t.has_value() || same(*t); };
  // anything unusual (another dtype, a view): not the fast path's to judge
  if (!(same(ego) && same(reference) && same(means) && same(covs) && same(probs) && mask.is_contiguous() &&
        opt(particles) && opt(log_weights) && opt(speed) && opt(path) && opt(warm) && opt(cand_probs)))
    return false;
  if (cand_cost.has_value()) {  // any floating dtype: a ranking, converted later
    const at::Tensor cc = cand_cost->to(at::kDouble).contiguous();
    if (!within(cc.data_ptr<double>(), cc.numel(), std::numeric_limits<double>::max())) return false;
  }
  const Limits lim{max_abs, prob_atol, sym_rtol};
  bool ok = false;
  AT_DISPATCH_FLOATING_TYPES(dt, "plan_inputs_ok", [&] {
    ok = check<scalar_t>(ego, reference, means, covs, probs, mask.data_ptr<bool>(), particles, log_weights, speed,
                         path, warm, cand_probs, lim);
  });
  return ok;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(torchprobe, m) {
  m.def("plan_inputs_ok(Tensor ego, Tensor reference, Tensor means, Tensor covs, Tensor probs, Tensor mask, "
        "Tensor? particles, Tensor? log_weights, Tensor? speed, Tensor? path, Tensor? warm, Tensor? cand_cost, "
        "Tensor? cand_probs, float max_abs, float prob_atol, float sym_rtol) -> bool");
}

TORCH_LIBRARY_IMPL(torchprobe, CPU, m) { m.impl("plan_inputs_ok", &plan_inputs_ok); }
