// The safety layer's footprint cost and its gradient in one pass over the
// (B, N, K, T) entries: the same value and gradient as the torch kernel
// torchprobe.fused.FootprintBarrier.forward (its docstring defines the inputs),
// which stays the reference (tests/test_native.py compares the two).
// Rows b are independent (each writes only cost[b] and grad[b]): parallel over B.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <limits>
#include <vector>

namespace {

template <typename scalar_t>
struct Barrier {
  // (c0 / g - 1)^2 on (0.1 c0, c0), its quadratic continuation below 0.1 c0, 0 from c0 on
  scalar_t c0, g0, f0, f1, f2;
  explicit Barrier(double clearance) {
    c0 = static_cast<scalar_t>(clearance);
    g0 = static_cast<scalar_t>(0.1 * clearance);
    const double q0 = clearance / (0.1 * clearance) - 1.0, gg = 0.1 * clearance;
    f0 = static_cast<scalar_t>(q0 * q0);
    f1 = static_cast<scalar_t>(-2.0 * q0 * clearance / (gg * gg));
    f2 = static_cast<scalar_t>(2.0 * clearance * clearance / (gg * gg * gg * gg) + 4.0 * q0 * clearance / (gg * gg * gg));
  }
  inline void operator()(scalar_t g, scalar_t& val, scalar_t& slope) const {
    if (g >= c0) { val = 0; slope = 0; return; }
    if (g < g0) {
      const scalar_t b = g0 - g;
      val = f0 - f1 * b + scalar_t(0.5) * f2 * b * b;
      slope = f1 - f2 * b;
      return;
    }
    const scalar_t q = c0 / g - scalar_t(1);
    val = q * q;
    slope = scalar_t(-2) * q * c0 / (g * g);
  }
};

template <typename scalar_t>
void footprint_rows(const scalar_t* ego, const scalar_t* middle, const scalar_t* tangent, const scalar_t* screen2,
                    const scalar_t* extra, const scalar_t* guarded, const scalar_t* at, const scalar_t* velocity,
                    const scalar_t* offsets, const std::vector<int64_t>& steps, int64_t B, int64_t N, int64_t K,
                    int64_t T, int64_t C, const std::vector<double>& consts, int64_t first_free, scalar_t* cost,
                    scalar_t* grad) {
  const scalar_t two_r = consts[0], lat_lim = consts[2], length = consts[3], brake = consts[4],
                 lead_brake = consts[5], dt = consts[6], follower_cos = consts[7];
  const Barrier<scalar_t> barrier(consts[1]);
  const int64_t NKT = N * K * T, S = static_cast<int64_t>(steps.size());
  const int64_t plane = B * NKT;  // x and y planes of middle / tangent
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      scalar_t acc = 0;
      scalar_t* gb = grad + b * T * 4;
      const scalar_t* eb = ego + b * T * 4;
      for (int64_t nk = 0; nk < N * K; ++nk) {
        const scalar_t w0 = guarded[b * N * K + nk];
        const int64_t base = b * NKT + nk * T;
        for (int64_t t = 0; t < T; ++t) {
          const int64_t e = base + t;
          const scalar_t x = eb[t * 4], y = eb[t * 4 + 1], th = eb[t * 4 + 2];
          const scalar_t dx = x - middle[e], dy = y - middle[plane + e];
          if (!(dx * dx + dy * dy < screen2[e])) continue;  // too far apart to cost anything, or not guarded
          const scalar_t c = std::cos(th), s = std::sin(th);
          const scalar_t tx = tangent[e], ty = tangent[plane + e];
          // the closest pair of cover circles binds (first minimum, as torch's min)
          scalar_t best = std::numeric_limits<scalar_t>::infinity(), bx = 0, by = 0, bo = 0;
          for (int64_t i = 0; i < C; ++i) {
            const scalar_t ex = dx + offsets[i] * c, ey = dy + offsets[i] * s;
            for (int64_t j = 0; j < C; ++j) {
              const scalar_t ddx = ex - offsets[j] * tx, ddy = ey - offsets[j] * ty;
              const scalar_t d2 = ddx * ddx + ddy * ddy;
              if (d2 < best) { best = d2; bx = ddx; by = ddy; bo = offsets[i]; }
            }
          }
          const scalar_t dist = std::sqrt(std::max(best, scalar_t(1e-12)));
          scalar_t f, fp;
          barrier(dist - two_r - extra[e], f, fp);
          // a follower past its response time is not guarded (safety/layer.py follower_entries)
          const bool is_free = (dx * c + dy * s) > 0 && (tx * c + ty * s) > follower_cos && t >= first_free;
          const scalar_t w = is_free ? scalar_t(0) : w0;
          acc += f * w;
          const scalar_t scale = fp * w / dist, sx = scale * bx, sy = scale * by;
          gb[t * 4] += sx;
          gb[t * 4 + 1] += sy;
          gb[t * 4 + 2] += bo * (sy * c - sx * s);
        }
      }
      // RSS margins at the steps: bumper gap along the ego's heading minus the stopping distances
      for (int64_t si = 0; si < S; ++si) {
        const int64_t t = ((steps[si] % T) + T) % T;
        const scalar_t x = eb[t * 4], y = eb[t * 4 + 1], th = eb[t * 4 + 2], v = eb[t * 4 + 3];
        const scalar_t c = std::cos(th), s = std::sin(th);
        const scalar_t v_e = std::max(v, scalar_t(0));
        scalar_t g_x = 0, g_y = 0, g_th = 0, g_v = 0;
        for (int64_t nk = 0; nk < N * K; ++nk) {
          if (!(guarded[b * N * K + nk] > 0)) continue;
          const int64_t q = ((b * N * K + nk) * S + si) * 2;
          const scalar_t ddx = at[q] - x, ddy = at[q + 1] - y;
          const scalar_t lon = c * ddx + s * ddy, lat = -s * ddx + c * ddy;
          if (!(lon > 0 && std::abs(lat) < lat_lim)) continue;
          const scalar_t vx = velocity[q], vy = velocity[q + 1];
          const scalar_t vf_raw = c * vx + s * vy, v_f = std::max(vf_raw, scalar_t(0));
          const scalar_t dmin_raw = v_e * v_e / (scalar_t(2) * brake) + dt * v_e - v_f * v_f / (scalar_t(2) * lead_brake);
          scalar_t fh, fph;
          barrier(lon - length - std::max(dmin_raw, scalar_t(0)), fh, fph);
          acc += fh;
          const scalar_t on = dmin_raw > 0 ? scalar_t(1) : scalar_t(0);
          const scalar_t dvf_dth = vf_raw > 0 ? (-s * vx + c * vy) : scalar_t(0);
          g_x -= fph * c;
          g_y -= fph * s;
          g_th += fph * (lat + on * v_f / lead_brake * dvf_dth);
          if (v > 0) g_v -= fph * on * (v_e / brake + dt);
        }
        gb[t * 4] += g_x;
        gb[t * 4 + 1] += g_y;
        gb[t * 4 + 2] += g_th;
        gb[t * 4 + 3] += g_v;
      }
      cost[b] = acc;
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
