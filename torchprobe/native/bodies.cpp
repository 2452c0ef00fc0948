// The agents' bodies along their mode paths (torchprobe.safety.layer.agent_bodies, whose
// torch code stays the reference: tests/test_native.py) in one pass per agent: at the
// planner's small batches the torch version is some forty operators, each costing more
// than the arithmetic it does.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

// One agent's K mode paths (T steps): tangents, where they are known, and the RSS steps'
// velocities and positions. Same rules as chance.path_headings: a step shorter than
// min_step takes its path's nearest longer step (before it, else after it); a path that
// never moves takes the first moving mode's tangent at the same step; unknown is 0.
template <typename scalar_t>
void agent_paths(const scalar_t* means, int64_t K, int64_t T, int64_t stride_k, scalar_t min_step,
                 const std::vector<int64_t>& steps, scalar_t dt, scalar_t* tx, scalar_t* ty, char* moves,
                 scalar_t* vel, scalar_t* pos) {
  const int64_t S = static_cast<int64_t>(steps.size());
  for (int64_t k = 0; k < K; ++k) {
    const scalar_t* m = means + k * stride_k;
    scalar_t* x = tx + k * T;
    scalar_t* y = ty + k * T;
    int64_t last = -1;  // the last known step so far
    int64_t first = -1;
    for (int64_t t = 0; t < T; ++t) {
      scalar_t dx = 0, dy = 0;
      if (T > 1) {
        const int64_t a = t == 0 ? 1 : t, b = a - 1;
        dx = m[2 * a] - m[2 * b];
        dy = m[2 * a + 1] - m[2 * b + 1];
      }
      const scalar_t n = std::sqrt(dx * dx + dy * dy);
      if (n >= min_step) {
        const scalar_t d = std::max(n, static_cast<scalar_t>(1e-9));
        x[t] = dx / d;
        y[t] = dy / d;
        if (first < 0) {  // the steps before the first known one take it
          for (int64_t u = 0; u < t; ++u) { x[u] = x[t]; y[u] = y[t]; }
          first = t;
        }
        last = t;
      } else if (last >= 0) {
        x[t] = x[last];
        y[t] = y[last];
      } else {
        x[t] = 0;
        y[t] = 0;
      }
      for (int64_t s = 0; s < S; ++s) {
        if (steps[s] == t) {
          vel[(k * S + s) * 2] = dx / dt;
          vel[(k * S + s) * 2 + 1] = dy / dt;
          pos[(k * S + s) * 2] = m[2 * t];
          pos[(k * S + s) * 2 + 1] = m[2 * t + 1];
        }
      }
    }
    moves[k] = first >= 0;
  }
}

std::vector<at::Tensor> agent_bodies(const at::Tensor& means_in, double min_step, double extra_unknown,
                                     at::IntArrayRef steps_ref, double dt) {
  TORCH_CHECK(means_in.dim() == 5 && means_in.size(4) == 2, "agent_bodies: means must be (B, N, K, T, 2), got ",
              means_in.sizes());
  const auto means = means_in.contiguous();
  const int64_t B = means.size(0), N = means.size(1), K = means.size(2), T = means.size(3);
  TORCH_CHECK(T >= 1, "agent_bodies: the paths need at least one step");
  std::vector<int64_t> steps;
  for (int64_t s : steps_ref) steps.push_back(s < 0 ? s + T : s);
  const int64_t S = static_cast<int64_t>(steps.size());
  const auto opt = means.options();
  auto tangent = at::empty({2, B, N, K, T}, opt);
  auto middle = means.movedim(-1, 0).contiguous();
  auto heading = at::empty({B, N, K, T}, opt);
  auto known = at::empty({B, N, K, T}, opt.dtype(at::kBool));
  auto extra = at::empty({B, N, K, T}, opt);
  auto velocity = at::empty({B, N, K, S, 2}, opt);
  auto at_pos = at::empty({B, N, K, S, 2}, opt);
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "agent_bodies", [&] {
    const scalar_t* m = means.data_ptr<scalar_t>();
    scalar_t* tg = tangent.data_ptr<scalar_t>();
    scalar_t* hd = heading.data_ptr<scalar_t>();
    bool* kn = known.data_ptr<bool>();
    scalar_t* ex = extra.data_ptr<scalar_t>();
    scalar_t* ve = velocity.data_ptr<scalar_t>();
    scalar_t* ps = at_pos.data_ptr<scalar_t>();
    const int64_t plane = B * N * K * T;
    at::parallel_for(0, B * N, 1, [&](int64_t lo, int64_t hi) {
      std::vector<scalar_t> tx(K * T), ty(K * T);
      std::vector<char> moves(K);
      for (int64_t bn = lo; bn < hi; ++bn) {
        const int64_t base = bn * K * T;
        agent_paths<scalar_t>(m + 2 * base, K, T, 2 * T, static_cast<scalar_t>(min_step), steps,
                              static_cast<scalar_t>(dt), tx.data(), ty.data(), moves.data(), ve + bn * K * S * 2,
                              ps + bn * K * S * 2);
        int64_t mover = -1;  // the agent's first mode that moves at all
        for (int64_t k = 0; k < K && mover < 0; ++k)
          if (moves[k]) mover = k;
        for (int64_t k = 0; k < K; ++k) {
          const int64_t src = moves[k] ? k : mover;
          for (int64_t t = 0; t < T; ++t) {
            const int64_t i = base + k * T + t;
            const scalar_t x = src >= 0 ? tx[src * T + t] : scalar_t(0);
            const scalar_t y = src >= 0 ? ty[src * T + t] : scalar_t(0);
            tg[i] = x;
            tg[plane + i] = y;
            hd[i] = std::atan2(y, x);
            kn[i] = src >= 0;
            ex[i] = src >= 0 ? scalar_t(0) : static_cast<scalar_t>(extra_unknown);
          }
        }
      }
    });
  });
  return {tangent, middle, heading, known, extra, velocity, at_pos};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(torchprobe, m) {
  m.def("agent_bodies(Tensor means, float min_step, float extra_unknown, int[] steps, float dt) -> Tensor[]");
}

TORCH_LIBRARY_IMPL(torchprobe, CPU, m) {
  m.impl("agent_bodies", &agent_bodies);
}
