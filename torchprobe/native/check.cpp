// The safety layer's final check of finished plans (torchprobe.safety.layer.check_plans,
// which stays the reference: tests/test_native.py) in one pass per plan: exact oriented
// boxes (separating axes) against every guarded mode at every step, a covering disc for
// an agent of unknown heading, a follower past its response time excepted; the RSS
// distance at the given steps; the smallest cover-to-cover margin along the plan. The
// bodies are per scene, `per` consecutive plans to a scene (the solve's rows).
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
struct Box {
  scalar_t cx[4], cy[4], ax[2], ay[2];  // corners (counter-clockwise) and edge normals
  // c, s: the cos and sin of the box's heading
  Box(scalar_t x, scalar_t y, scalar_t c, scalar_t s, scalar_t hl, scalar_t hw) {
    const scalar_t sx[4] = {1, -1, -1, 1}, sy[4] = {1, 1, -1, -1};
    for (int i = 0; i < 4; ++i) {
      const scalar_t lx = sx[i] * hl, ly = sy[i] * hw;
      cx[i] = x + c * lx - s * ly;
      cy[i] = y + s * lx + c * ly;
    }
    ax[0] = c; ay[0] = s; ax[1] = -s; ay[1] = c;
  }
  inline void project(scalar_t nx, scalar_t ny, scalar_t& lo, scalar_t& hi) const {
    lo = hi = cx[0] * nx + cy[0] * ny;
    for (int i = 1; i < 4; ++i) {
      const scalar_t p = cx[i] * nx + cy[i] * ny;
      lo = std::min(lo, p);
      hi = std::max(hi, p);
    }
  }
};

template <typename scalar_t>
inline bool overlap(const Box<scalar_t>& a, const Box<scalar_t>& b) {  // touching counts as overlap
  const Box<scalar_t>* boxes[2] = {&a, &b};
  for (const Box<scalar_t>* owner : boxes) {
    for (int j = 0; j < 2; ++j) {
      scalar_t alo, ahi, blo, bhi;
      a.project(owner->ax[j], owner->ay[j], alo, ahi);
      b.project(owner->ax[j], owner->ay[j], blo, bhi);
      if (ahi < blo || bhi < alo) return false;
    }
  }
  return true;
}

template <typename scalar_t>
void check_rows(const scalar_t* ego, const scalar_t* middle, const scalar_t* tangent, const scalar_t* heading,
                const bool* known, const scalar_t* extra, const bool* guarded, const scalar_t* at,
                const scalar_t* velocity, const scalar_t* offsets, const std::vector<int64_t>& steps, int64_t P,
                int64_t per, int64_t N, int64_t K, int64_t T, int64_t C, const std::vector<double>& k,
                int64_t first_free, bool* footprint_ok, bool* terminal_ok, scalar_t* min_margin) {
  const scalar_t length = k[0], width = k[1], m = k[2], body_r = k[3], two_r = k[4], lat_lim = k[5],
                 brake = k[6], lead_brake = k[7], dt = k[8], follower_cos = k[9];
  const scalar_t hl = scalar_t(0.5) * (length + 2 * m), hw = scalar_t(0.5) * (width + 2 * m);
  const int64_t B = P / per, NKT = N * K * T, plane = B * NKT, S = static_cast<int64_t>(steps.size());
  const scalar_t inf = std::numeric_limits<scalar_t>::infinity();
  // the trigonometry once: the modes' headings per scene entry, the plan's per step
  std::vector<scalar_t> agent_trig(2 * B * NKT);
  at::parallel_for(0, B * NKT, 1024, [&](int64_t e0, int64_t e1) {
    for (int64_t e = e0; e < e1; ++e) {
      agent_trig[2 * e] = std::cos(heading[e]);
      agent_trig[2 * e + 1] = std::sin(heading[e]);
    }
  });
  at::parallel_for(0, P, 1, [&](int64_t p0, int64_t p1) {
    std::vector<scalar_t> ego_trig(2 * T);
    for (int64_t p = p0; p < p1; ++p) {
      bool fp_ok = true, term_ok = true;
      scalar_t gap_min = inf;
      const scalar_t* ep = ego + p * T * 4;
      const int64_t b = p / per;  // the plan's scene
      for (int64_t t = 0; t < T; ++t) {
        ego_trig[2 * t] = std::cos(ep[t * 4 + 2]);
        ego_trig[2 * t + 1] = std::sin(ep[t * 4 + 2]);
      }
      for (int64_t nk = 0; nk < N * K; ++nk) {
        if (!guarded[b * N * K + nk]) continue;
        for (int64_t t = 0; t < T; ++t) {
          const int64_t e = b * NKT + nk * T + t;
          const scalar_t x = ep[t * 4], y = ep[t * 4 + 1];
          const scalar_t c = ego_trig[2 * t], s = ego_trig[2 * t + 1];
          const scalar_t mx = middle[e], my = middle[plane + e];
          const scalar_t dx = mx - x, dy = my - y;  // the mode relative to the ego
          // disc over the body of an agent of unknown heading: box-to-disc distance
          const scalar_t lon = std::abs(c * dx + s * dy) - hl, lat = std::abs(-s * dx + c * dy) - hw;
          const scalar_t out = std::hypot(std::max(lon, scalar_t(0)), std::max(lat, scalar_t(0)));
          const scalar_t disc = out + std::min(std::max(lon, lat), scalar_t(0)) - body_r;
          const bool kn = known[e];
          bool hit = kn ? overlap(Box<scalar_t>(x, y, c, s, hl, hw),
                                  Box<scalar_t>(mx, my, agent_trig[2 * e], agent_trig[2 * e + 1], hl, hw))
                        : disc <= 0;
          const scalar_t tx = tangent[e], ty = tangent[plane + e];
          const bool follower = (c * dx + s * dy) < 0 && (c * tx + s * ty) > follower_cos && t >= first_free;
          hit = hit && !follower;
          if (hit) fp_ok = false;
          scalar_t gap;
          if (hit) {
            gap = 0;
          } else if (kn) {  // cover-to-cover margin: the closest pair of circles
            scalar_t best = inf;
            for (int64_t i = 0; i < C; ++i) {
              const scalar_t ex = x + offsets[i] * c, ey = y + offsets[i] * s;
              for (int64_t j = 0; j < C; ++j) {
                const scalar_t ddx = ex - (mx + offsets[j] * tx), ddy = ey - (my + offsets[j] * ty);
                best = std::min(best, ddx * ddx + ddy * ddy);
              }
            }
            gap = std::max(std::sqrt(std::max(best, scalar_t(1e-12))) - two_r - extra[e], scalar_t(0));
          } else {
            gap = std::max(disc, scalar_t(0));
          }
          gap_min = std::min(gap_min, gap);
        }
        for (int64_t si = 0; si < S && term_ok; ++si) {  // RSS distance to a guarded mode ahead
          const int64_t t = ((steps[si] % T) + T) % T;
          const scalar_t x = ep[t * 4], y = ep[t * 4 + 1];
          const scalar_t c = ego_trig[2 * t], s = ego_trig[2 * t + 1];
          const int64_t q = ((b * N * K + nk) * S + si) * 2;
          const scalar_t ddx = at[q] - x, ddy = at[q + 1] - y;
          const scalar_t lon = c * ddx + s * ddy, lat = -s * ddx + c * ddy;
          if (!(lon > 0 && std::abs(lat) < lat_lim)) continue;
          const scalar_t v_e = std::max(ep[t * 4 + 3], scalar_t(0));
          const scalar_t v_f = std::max(c * velocity[q] + s * velocity[q + 1], scalar_t(0));
          const scalar_t d_min = std::max(v_e * v_e / (2 * brake) + dt * v_e - v_f * v_f / (2 * lead_brake), scalar_t(0));
          if (lon - length - d_min < 0) term_ok = false;
        }
      }
      footprint_ok[p] = fp_ok;
      terminal_ok[p] = term_ok;
      min_margin[p] = gap_min;
    }
  });
}

std::vector<at::Tensor> check_plans(const at::Tensor& ego, const at::Tensor& middle, const at::Tensor& tangent,
                                    const at::Tensor& heading, const at::Tensor& known, const at::Tensor& extra,
                                    const at::Tensor& guarded, const at::Tensor& at, const at::Tensor& velocity,
                                    const at::Tensor& offsets, at::IntArrayRef steps_ref,
                                    at::ArrayRef<double> consts_ref, int64_t first_free, int64_t per) {
  const std::vector<int64_t> steps(steps_ref.begin(), steps_ref.end());
  const std::vector<double> consts(consts_ref.begin(), consts_ref.end());
  TORCH_CHECK(consts.size() == 10, "check_plans: expected 10 constants, got ", consts.size());
  TORCH_CHECK(ego.dim() == 3 && ego.size(2) == 4, "check_plans: ego must be (P, T, 4), got ", ego.sizes());
  TORCH_CHECK(heading.dim() == 4, "check_plans: heading must be (B, N, K, T), got ", heading.sizes());
  const int64_t P = ego.size(0), T = ego.size(1), N = heading.size(1), K = heading.size(2), C = offsets.size(0);
  const int64_t B = heading.size(0);
  TORCH_CHECK(per >= 1 && B * per == P, "check_plans: ", P, " plans are not ", per, " per scene of ", B);
  TORCH_CHECK(heading.size(3) == T && middle.dim() == 5 && middle.size(0) == 2 &&
                  middle.numel() == 2 * B * N * K * T && tangent.sizes() == middle.sizes() &&
                  known.sizes() == heading.sizes() && extra.sizes() == heading.sizes() &&
                  guarded.numel() == B * N * K,
              "check_plans: middle and tangent (2, B, N, K, T), heading, known, extra (B, N, K, T) and "
              "guarded (B, N, K) expected");
  const int64_t S = static_cast<int64_t>(steps.size());
  if (S) {
    TORCH_CHECK(at.dim() == 5 && at.size(0) == B && at.size(3) >= S && velocity.sizes() == at.sizes(),
                "check_plans: at and velocity must be (B, N, K, S, 2), got ", at.sizes());
  }
  const auto dt = ego.scalar_type();
  auto c = [&](const at::Tensor& x) { return x.to(dt).contiguous(); };
  auto e = c(ego), mi = c(middle), tg = c(tangent), hd = c(heading), ex = c(extra), o = c(offsets);
  auto kn = known.to(at::kBool).contiguous(), gd = guarded.to(at::kBool).contiguous();
  at::Tensor a = S ? c(at.narrow(3, 0, S)) : at, v = S ? c(velocity.narrow(3, 0, S)) : velocity;
  auto fp = at::empty({P}, e.options().dtype(at::kBool));
  auto tm = at::empty({P}, e.options().dtype(at::kBool));
  auto mm = at::empty({P}, e.options());
  AT_DISPATCH_FLOATING_TYPES(dt, "check_plans", [&] {
    check_rows<scalar_t>(e.data_ptr<scalar_t>(), mi.data_ptr<scalar_t>(), tg.data_ptr<scalar_t>(),
                         hd.data_ptr<scalar_t>(), kn.data_ptr<bool>(), ex.data_ptr<scalar_t>(), gd.data_ptr<bool>(),
                         S ? a.data_ptr<scalar_t>() : nullptr, S ? v.data_ptr<scalar_t>() : nullptr,
                         o.data_ptr<scalar_t>(), steps, P, per, N, K, T, C, consts, first_free, fp.data_ptr<bool>(),
                         tm.data_ptr<bool>(), mm.data_ptr<scalar_t>());
  });
  return {fp, tm, mm};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(torchprobe, m) {
  m.def("check_plans(Tensor ego, Tensor middle, Tensor tangent, Tensor heading, Tensor known, Tensor extra, "
        "Tensor guarded, Tensor at, Tensor velocity, Tensor offsets, int[] steps, float[] consts, "
        "int first_free, int per=1) -> Tensor[]");
}

TORCH_LIBRARY_IMPL(torchprobe, CPU, m) {
  m.impl("check_plans", &check_plans);
}
