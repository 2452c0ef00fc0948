// The objective's two costliest terms in one pass each (the torch kernels in
// torchprobe/fused.py define them and stay the reference, tests/test_native.py):
//   soft_barrier: SafetyBarrier's cost (B,), risk (B, N, K, T) and the cost's
//     gradient with respect to the ego's positions (B, T, 2), so that the backward
//     is a scaling by the incoming gradient;
//   particle_kl: ParticleKL's forward, KL (B, N, K) with the softmax pi and the
//     posterior weights q (B, N, K, M) its backward reads.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "rows.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace {

template <typename scalar_t>
void barrier_rows(const scalar_t* ego, const scalar_t* risk_pos, const scalar_t* means, const scalar_t* prec,
                  const scalar_t* bures2, const scalar_t* probs, const bool* mask, int64_t B, int64_t N, int64_t K,
                  int64_t T, scalar_t alpha, scalar_t L, scalar_t beta, scalar_t* cost, scalar_t* risk,
                  scalar_t* grad) {
  const int64_t NKT = N * K * T;
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      cost[b] = torchprobe_native::soft_barrier_row<scalar_t>(
          ego + b * T * 2, 2, risk_pos ? risk_pos + b * T * 2 : nullptr, means + b * NKT * 2, prec + b * NKT * 4,
          bures2 + b * NKT, probs + b * N * K, mask + b * N, N, K, T, alpha, L, beta, risk + b * NKT,
          grad + b * T * 2, 2);
    }
  });
}

std::vector<at::Tensor> soft_barrier(const at::Tensor& ego_pos, const c10::optional<at::Tensor>& risk_pos,
                                     const at::Tensor& means, const at::Tensor& prec, const at::Tensor& bures2,
                                     const at::Tensor& probs, const at::Tensor& mask, double alpha, double L,
                                     double beta) {
  TORCH_CHECK(ego_pos.dim() == 3 && ego_pos.size(2) == 2, "soft_barrier: ego_pos must be (B, T, 2), got ",
              ego_pos.sizes());
  const int64_t B = ego_pos.size(0), T = ego_pos.size(1);
  TORCH_CHECK(means.dim() == 5 && means.size(0) == B && means.size(3) == T && means.size(4) == 2,
              "soft_barrier: means must be (B, N, K, T, 2), got ", means.sizes());
  const int64_t N = means.size(1), K = means.size(2);
  TORCH_CHECK(prec.dim() == 6 && prec.size(4) == 2 && prec.size(5) == 2 && prec.numel() == B * N * K * T * 4,
              "soft_barrier: prec must be (B, N, K, T, 2, 2), got ", prec.sizes());
  TORCH_CHECK(bures2.numel() == B * N * K * T && probs.numel() == B * N * K && mask.numel() == B * N,
              "soft_barrier: bures2 (B, N, K, T), probs (B, N, K), mask (B, N) expected");
  const auto dt = ego_pos.scalar_type();
  auto c = [&](const at::Tensor& x) { return x.to(dt).contiguous(); };
  auto e = c(ego_pos), m = c(means), P = c(prec), w = c(bures2), p = c(probs);
  auto msk = mask.to(at::kBool).contiguous();
  at::Tensor rp;
  const bool has_rp = risk_pos.has_value() && risk_pos->defined();
  if (has_rp) {
    rp = c(*risk_pos);
    TORCH_CHECK(rp.sizes() == e.sizes(), "soft_barrier: risk_pos must be shaped like ego_pos, got ", rp.sizes());
  }
  auto cost = at::zeros({B}, e.options());
  auto risk = at::empty({B, N, K, T}, e.options());
  auto grad = at::zeros({B, T, 2}, e.options());
  AT_DISPATCH_FLOATING_TYPES(dt, "soft_barrier", [&] {
    barrier_rows<scalar_t>(e.data_ptr<scalar_t>(), has_rp ? rp.data_ptr<scalar_t>() : nullptr,
                           m.data_ptr<scalar_t>(), P.data_ptr<scalar_t>(), w.data_ptr<scalar_t>(),
                           p.data_ptr<scalar_t>(), msk.data_ptr<bool>(), B, N, K, T, static_cast<scalar_t>(alpha),
                           static_cast<scalar_t>(L), static_cast<scalar_t>(beta), cost.data_ptr<scalar_t>(),
                           risk.data_ptr<scalar_t>(), grad.data_ptr<scalar_t>());
  });
  return {cost, risk, grad};
}

template <typename scalar_t>
void kl_rows(const scalar_t* dist, const scalar_t* s, const scalar_t* phi, const scalar_t* lw, const scalar_t* S,
             const scalar_t* Cbar, int64_t BN, int64_t K, int64_t M, scalar_t* kl, scalar_t* pi, scalar_t* q) {
  at::parallel_for(0, BN, 1, [&](int64_t r0, int64_t r1) {
    std::vector<scalar_t> scratch(3 * M), w(M);
    for (int64_t r = r0; r < r1; ++r) {
      for (int64_t m = 0; m < M; ++m) w[m] = std::exp(lw[r * M + m]);
      torchprobe_native::kl_agent<scalar_t>(dist + r * K, s + r * K * M, phi + r * M, lw + r * M, w.data(), S + r * K,
                                            Cbar[r], K, M, kl + r * K, pi + r * K * M, q + r * K * M, scratch.data());
    }
  });
}

std::vector<at::Tensor> particle_kl(const at::Tensor& dist, const at::Tensor& static_logits, const at::Tensor& phi,
                                    const at::Tensor& log_weights, const at::Tensor& S, const at::Tensor& Cbar) {
  TORCH_CHECK(static_logits.dim() == 4, "particle_kl: static_logits must be (B, N, K, M), got ",
              static_logits.sizes());
  const int64_t B = static_logits.size(0), N = static_logits.size(1), K = static_logits.size(2),
                M = static_logits.size(3);
  TORCH_CHECK(dist.numel() == B * N * K && S.numel() == B * N * K && Cbar.numel() == B * N &&
                  phi.numel() == B * N * M && log_weights.numel() == B * N * M,
              "particle_kl: dist, S (B, N, K), phi (B, N, 1, M), log_weights (B, N, M), Cbar (B, N, 1) expected");
  const auto dt = static_logits.scalar_type();
  auto c = [&](const at::Tensor& x) { return x.to(dt).contiguous(); };
  auto d = c(dist), s = c(static_logits), ph = c(phi), lw = c(log_weights), Sk = c(S), Cb = c(Cbar);
  auto kl = at::empty({B, N, K}, s.options());
  auto pi = at::empty({B, N, K, M}, s.options());
  auto q = at::empty({B, N, K, M}, s.options());
  AT_DISPATCH_FLOATING_TYPES(dt, "particle_kl", [&] {
    kl_rows<scalar_t>(d.data_ptr<scalar_t>(), s.data_ptr<scalar_t>(), ph.data_ptr<scalar_t>(),
                      lw.data_ptr<scalar_t>(), Sk.data_ptr<scalar_t>(), Cb.data_ptr<scalar_t>(), B * N, K, M,
                      kl.data_ptr<scalar_t>(), pi.data_ptr<scalar_t>(), q.data_ptr<scalar_t>());
  });
  return {kl, pi, q};
}

// rows.h's exp, log and tanh elementwise, for the tests against the library's (tests/test_native.py).
std::vector<at::Tensor> fast_exp_log(const at::Tensor& x) {
  auto in = x.contiguous();
  auto e = at::empty_like(in), l = at::empty_like(in), th = at::empty_like(in);
  AT_DISPATCH_FLOATING_TYPES(in.scalar_type(), "fast_exp_log", [&] {
    const scalar_t* xp = in.data_ptr<scalar_t>();
    scalar_t* ep = e.data_ptr<scalar_t>();
    scalar_t* lp = l.data_ptr<scalar_t>();
    scalar_t* tp = th.data_ptr<scalar_t>();
    for (int64_t i = 0; i < in.numel(); ++i) {
      ep[i] = torchprobe_native::fast_exp(xp[i]);
      lp[i] = torchprobe_native::fast_log(xp[i]);
      tp[i] = torchprobe_native::fast_tanh(xp[i]);
    }
  });
  return {e, l, th};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(torchprobe, m) {
  m.def("fast_exp_log(Tensor x) -> Tensor[]");
  m.def("soft_barrier(Tensor ego_pos, Tensor? risk_pos, Tensor means, Tensor prec, Tensor bures2, Tensor probs, "
        "Tensor mask, float alpha, float L, float beta) -> Tensor[]");
  m.def("particle_kl(Tensor dist, Tensor static_logits, Tensor phi, Tensor log_weights, Tensor S, Tensor Cbar) "
        "-> Tensor[]");
}

TORCH_LIBRARY_IMPL(torchprobe, CPU, m) {
  m.impl("soft_barrier", &soft_barrier);
  m.impl("particle_kl", &particle_kl);
  m.impl("fast_exp_log", &fast_exp_log);
}
