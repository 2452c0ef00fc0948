// The plan-independent part of a planning problem in one call
// (torch.ops.torchprobe.prepare_scene): what torchprobe.scene.prepare_scene computes
// with some thirty small torch ops, which is that function's reference
// (tests/test_scene.py): the prediction with its padding agents made harmless, the
// precision matrices, the squared Bures distance to the ego's growing covariance, and
// with a belief the static logits of the information term and their weighted sums.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace {

template <typename scalar_t>
void prepare_rows(const scalar_t* means, const scalar_t* covs, const scalar_t* probs, const bool* mask,
                  const scalar_t* particles, const scalar_t* log_weights, const scalar_t* speed, const scalar_t* path,
                  int64_t B, int64_t N, int64_t K, int64_t T, int64_t M, int64_t D, double dt, double sigma0,
                  double growth, double rationality, scalar_t* means_s, scalar_t* covs_s, scalar_t* probs_s,
                  scalar_t* prec, scalar_t* bures2, scalar_t* logits, scalar_t* Ssum, scalar_t* Cbar,
                  scalar_t* phi_scaled) {
  const bool belief = particles != nullptr;
  const scalar_t lam = static_cast<scalar_t>(rationality);
  const scalar_t tiny = std::numeric_limits<scalar_t>::min();
  // risk.ego_covariance: variance sigma0^2 + (growth t dt)^2, t = 1..T
  std::vector<scalar_t> ego_var(T);
  for (int64_t t = 0; t < T; ++t) {
    const scalar_t tt = static_cast<scalar_t>(t + 1) * static_cast<scalar_t>(dt);
    const scalar_t g = static_cast<scalar_t>(growth) * tt;
    ego_var[t] = static_cast<scalar_t>(sigma0) * static_cast<scalar_t>(sigma0) + g * g;
  }
  at::parallel_for(0, B * N, 1, [&](int64_t r0, int64_t r1) {
    std::vector<scalar_t> feat_speed(K), feat_lane(K), w(belief ? M : 0);
    for (int64_t bn = r0; bn < r1; ++bn) {
      const bool live = mask[bn];
      // GaussianMixture.sanitized: padding agents get zero means, identity covariances, uniform p
      for (int64_t i = 0; i < K * T * 2; ++i) means_s[bn * K * T * 2 + i] = live ? means[bn * K * T * 2 + i] : 0;
      for (int64_t i = 0; i < K * T; ++i) {
        const scalar_t* c = covs + (bn * K * T + i) * 4;
        scalar_t* o = covs_s + (bn * K * T + i) * 4;
        o[0] = live ? c[0] : 1;
        o[1] = live ? c[1] : 0;
        o[2] = live ? c[2] : 0;
        o[3] = live ? c[3] : 1;
      }
      for (int64_t k = 0; k < K; ++k) probs_s[bn * K + k] = live ? probs[bn * K + k] : scalar_t(1) / scalar_t(K);
      for (int64_t i = 0; i < K * T; ++i) {
        const scalar_t* c = covs_s + (bn * K * T + i) * 4;
        const scalar_t a = c[0], b = c[1], cc = c[2], d = c[3];
        // barrier.precision_2x2
        const scalar_t det = a * d - b * cc;
        scalar_t* P = prec + (bn * K * T + i) * 4;
        P[0] = d / det;
        P[1] = -b / det;
        P[2] = -cc / det;
        P[3] = a / det;
        // wasserstein._bures_sq_2x2 against the ego's isotropic covariance v I
        const scalar_t v = ego_var[i % T];
        const scalar_t tr12 = v * a + v * d, det1 = v * v, det2 = a * d - b * cc;
        const scalar_t cross = std::sqrt(tr12 + scalar_t(2) * std::sqrt(det1 * det2));
        bures2[bn * K * T + i] = std::max(v + v + a + d - scalar_t(2) * cross, scalar_t(0));
      }
      if (!belief) continue;
      // behaviour.reward_features without the distance feature, on the sanitized means
      const scalar_t vbar = speed[bn];
      for (int64_t k = 0; k < K; ++k) {
        const scalar_t* mu = means_s + (bn * K + k) * T * 2;
        const scalar_t* ref = path + bn * T * 2;
        scalar_t sp = 0, lane = 0;
        if (T >= 2) {  // behaviour.mode_speeds: the first step repeats the second's difference
          for (int64_t t = 0; t < T; ++t) {
            const int64_t j = t == 0 ? 1 : t;
            const scalar_t dx = mu[j * 2] - mu[(j - 1) * 2], dy = mu[j * 2 + 1] - mu[(j - 1) * 2 + 1];
            sp += std::abs(std::sqrt(dx * dx + dy * dy) / static_cast<scalar_t>(dt) - vbar);
          }
        } else {
          sp = T * std::abs(vbar);
        }
        for (int64_t t = 0; t < T; ++t) {
          const scalar_t dx = mu[t * 2] - ref[t * 2], dy = mu[t * 2 + 1] - ref[t * 2 + 1];
          lane += std::sqrt(dx * dx + dy * dy + scalar_t(1e-12));
        }
        feat_speed[k] = -sp;
        feat_lane[k] = -lane;
      }
      const scalar_t* phi = particles + bn * M * D;
      const scalar_t* lw = log_weights + bn * M;
      for (int64_t m = 0; m < M; ++m) w[m] = std::exp(lw[m]);
      scalar_t cbar = 0;
      for (int64_t m = 0; m < M; ++m) {
        phi_scaled[bn * M + m] = lam * phi[m * D + 1];
        cbar += w[m] * phi_scaled[bn * M + m];
      }
      Cbar[bn] = cbar;
      for (int64_t k = 0; k < K; ++k) {
        const scalar_t log_p = std::log(std::max(probs_s[bn * K + k], tiny));
        scalar_t* lk = logits + (bn * K + k) * M;
        scalar_t s = 0;
        for (int64_t m = 0; m < M; ++m) {
          const scalar_t reward = phi[m * D] * feat_speed[k] + phi[m * D + 2] * feat_lane[k];
          lk[m] = log_p + lam * reward;
          s += w[m] * lk[m];
        }
        Ssum[bn * K + k] = s;
      }
    }
  });
}

std::vector<at::Tensor> prepare_scene(const at::Tensor& means, const at::Tensor& covs, const at::Tensor& probs,
                                      const at::Tensor& mask, const c10::optional<at::Tensor>& particles,
                                      const c10::optional<at::Tensor>& log_weights,
                                      const c10::optional<at::Tensor>& speed, const c10::optional<at::Tensor>& path,
                                      double dt, double sigma0, double growth, double rationality) {
  TORCH_CHECK(means.dim() == 5 && means.size(4) == 2, "prepare_scene: means (B, N, K, T, 2) expected");
  const int64_t B = means.size(0), N = means.size(1), K = means.size(2), T = means.size(3);
  TORCH_CHECK(covs.sizes() == at::IntArrayRef({B, N, K, T, 2, 2}) && probs.sizes() == at::IntArrayRef({B, N, K}) &&
                  mask.sizes() == at::IntArrayRef({B, N}) && mask.scalar_type() == at::kBool,
              "prepare_scene: covs (B, N, K, T, 2, 2), probs (B, N, K), mask (B, N) bool expected");
  const bool belief = particles.has_value();
  TORCH_CHECK(belief == log_weights.has_value() && belief == speed.has_value() && belief == path.has_value(),
              "prepare_scene: particles, log_weights, speed and path together");
  const auto dt_ = means.scalar_type();
  auto c = [&](const at::Tensor& t) { return t.to(dt_).contiguous(); };
  const at::Tensor mu = c(means), cv = c(covs), pr = c(probs), msk = mask.contiguous();
  at::Tensor ph, lw, sp, pa;
  int64_t M = 0, D = 0;
  if (belief) {
    ph = c(*particles);
    lw = c(*log_weights);
    sp = c(*speed);
    pa = c(*path);
    TORCH_CHECK(ph.dim() == 4 && ph.size(0) == B && ph.size(1) == N && ph.size(3) == 3 &&
                    lw.sizes() == at::IntArrayRef({B, N, ph.size(2)}) && sp.sizes() == at::IntArrayRef({B, N}) &&
                    pa.sizes() == at::IntArrayRef({B, N, T, 2}),
                "prepare_scene: particles (B, N, M, 3), log_weights (B, N, M), speed (B, N), path (B, N, T, 2)");
    M = ph.size(2);
    D = ph.size(3);
  }
  const auto o = mu.options();
  auto means_s = at::empty_like(mu), covs_s = at::empty_like(cv), probs_s = at::empty_like(pr);
  auto prec = at::empty_like(cv), bures2 = at::empty({B, N, K, T}, o);
  at::Tensor logits, Ssum, Cbar, phi_scaled;
  if (belief) {
    logits = at::empty({B, N, K, M}, o);
    Ssum = at::empty({B, N, K}, o);
    Cbar = at::empty({B, N, 1}, o);
    phi_scaled = at::empty({B, N, 1, M}, o);
  }
  AT_DISPATCH_FLOATING_TYPES(dt_, "prepare_scene", [&] {
    auto p = [&](const at::Tensor& t) { return t.defined() ? t.data_ptr<scalar_t>() : nullptr; };
    prepare_rows<scalar_t>(p(mu), p(cv), p(pr), msk.data_ptr<bool>(), p(ph), p(lw), p(sp), p(pa), B, N, K, T, M, D,
                           dt, sigma0, growth, rationality, p(means_s), p(covs_s), p(probs_s), p(prec), p(bures2),
                           p(logits), p(Ssum), p(Cbar), p(phi_scaled));
  });
  if (!belief) return {means_s, covs_s, probs_s, prec, bures2};
  return {means_s, covs_s, probs_s, prec, bures2, logits, Ssum, Cbar, phi_scaled};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(torchprobe, m) {
  m.def("prepare_scene(Tensor means, Tensor covs, Tensor probs, Tensor mask, Tensor? particles, "
        "Tensor? log_weights, Tensor? speed, Tensor? path, float dt, float sigma0, float growth, "
        "float rationality) -> Tensor[]");
}

TORCH_LIBRARY_IMPL(torchprobe, CPU, m) { m.impl("prepare_scene", &prepare_scene); }
