// The safety layer's footprint cost and its gradient in one pass over the
// (B, N, K, T) entries: the same value and gradient as the torch kernel
// torchprobe.fused.FootprintBarrier.forward (its docstring defines the inputs),
// which stays the reference (tests/test_native.py compares the two).
// Rows b are independent (each writes only cost[b] and grad[b]): parallel over B.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "rows.h"

#include <cmath>
#include <limits>
#include <vector>

namespace {

using torchprobe_native::FootConsts;
using torchprobe_native::footprint_row;

template <typename scalar_t>
void footprint_rows(const scalar_t* ego, const scalar_t* middle, const scalar_t* tangent, const scalar_t* screen2,
                    const scalar_t* extra, const scalar_t* guarded, const scalar_t* at, const scalar_t* velocity,
                    const scalar_t* offsets, const std::vector<int64_t>& steps, int64_t B, int64_t N, int64_t K,
                    int64_t T, int64_t C, const std::vector<double>& consts, int64_t first_free, scalar_t* cost,
                    scalar_t* grad) {
  const FootConsts<scalar_t> k(consts, first_free);
  const int64_t NKT = N * K * T, S = static_cast<int64_t>(steps.size());
  const int64_t plane = B * NKT;  // x and y planes of middle / tangent
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      const int64_t o = b * NKT;
      cost[b] = footprint_row<scalar_t>(ego + b * T * 4, middle + o, tangent + o, plane, screen2 + o, extra + o,
                                        guarded + b * N * K, at ? at + b * N * K * S * 2 : nullptr,
                                        velocity ? velocity + b * N * K * S * 2 : nullptr, offsets, steps, N, K, T, C,
                                        k, grad + b * T * 4);
    }
  });
}

std::vector<at::Tensor> footprint_barrier(const at::Tensor& ego, const at::Tensor& middle, const at::Tensor& tangent,
                                          const at::Tensor& screen2, const at::Tensor& extra, const at::Tensor& guarded,
                                          const at::Tensor& at, const at::Tensor& velocity, const at::Tensor& offsets,
                                          at::IntArrayRef steps_ref, at::ArrayRef<double> consts_ref,
                                          int64_t first_free) {
  const std::vector<int64_t> steps(steps_ref.begin(), steps_ref.end());
  const std::vector<double> consts(consts_ref.begin(), consts_ref.end());
  TORCH_CHECK(ego.device().is_cpu(), "footprint_barrier: the native kernel runs on the CPU, got ", ego.device());
  TORCH_CHECK(ego.dim() == 3 && ego.size(2) == 4, "footprint_barrier: ego must be (B, T, 4), got ", ego.sizes());
  TORCH_CHECK(consts.size() == 8, "footprint_barrier: expected 8 constants, got ", consts.size());
  const int64_t B = ego.size(0), T = ego.size(1), N = screen2.size(1), K = screen2.size(2), C = offsets.size(0);
  TORCH_CHECK(screen2.dim() == 4 && screen2.size(0) == B && screen2.size(3) == T,
              "footprint_barrier: screen2 must be (B, N, K, T), got ", screen2.sizes());
  TORCH_CHECK(middle.dim() == 5 && middle.size(0) == 2 && tangent.sizes() == middle.sizes() &&
                  middle.size(1) == B && middle.size(2) == N && middle.size(3) == K && middle.size(4) == T,
              "footprint_barrier: middle and tangent must be (2, B, N, K, T), got ", middle.sizes());
  const int64_t S = static_cast<int64_t>(steps.size());
  if (S) {
    TORCH_CHECK(at.dim() == 5 && at.size(3) >= S && velocity.sizes() == at.sizes(),
                "footprint_barrier: at and velocity must be (B, N, K, S, 2), got ", at.sizes());
  }
  auto dt = ego.scalar_type();
  auto c = [&](const at::Tensor& x) { return x.to(dt).contiguous(); };
  auto e = c(ego), m = c(middle), tg = c(tangent), sc = c(screen2), ex = c(extra), g = c(guarded), o = c(offsets);
  at::Tensor a = S ? c(at.narrow(3, 0, S)) : at, v = S ? c(velocity.narrow(3, 0, S)) : velocity;
  auto cost = at::zeros({B}, e.options());
  auto grad = at::zeros({B, T, 4}, e.options());
  AT_DISPATCH_FLOATING_TYPES(e.scalar_type(), "footprint_barrier", [&] {
    footprint_rows<scalar_t>(e.data_ptr<scalar_t>(), m.data_ptr<scalar_t>(), tg.data_ptr<scalar_t>(),
                             sc.data_ptr<scalar_t>(), ex.data_ptr<scalar_t>(), g.data_ptr<scalar_t>(),
                             S ? a.data_ptr<scalar_t>() : nullptr, S ? v.data_ptr<scalar_t>() : nullptr,
                             o.data_ptr<scalar_t>(), steps, B, N, K, T, C, consts, first_free,
                             cost.data_ptr<scalar_t>(), grad.data_ptr<scalar_t>());
  });
  return {cost, grad};
}

}  // namespace

// torch.ops.torchprobe.footprint_barrier: cost (B,) and gradient (B, T, 4). Registered for the
// CPU only; a CUDA kernel would register under the same schema.
TORCH_LIBRARY_FRAGMENT(torchprobe, m) {
  m.def("footprint_barrier(Tensor ego, Tensor middle, Tensor tangent, Tensor screen2, Tensor extra, "
        "Tensor guarded, Tensor at, Tensor velocity, Tensor offsets, int[] steps, float[] consts, "
        "int first_free) -> Tensor[]");
}

TORCH_LIBRARY_IMPL(torchprobe, CPU, m) {
  m.impl("footprint_barrier", &footprint_barrier);
}
