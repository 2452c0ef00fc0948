// One row's share of the objective's costliest terms, shared by the per-term
// operators (footprint.cpp, objective.cpp) and the whole Adam solve (solve.cpp).
// Each function reads one row's data through pointers already offset to it and
// accumulates that row's gradient; the torch kernels of torchprobe/fused.py define
// the same values and stay the reference (tests/test_native.py).
#pragma once

#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

namespace torchprobe_native {

// the elementary functions below are inlined wherever they are called: a call in a loop
// stops it vectorising, and GCC's inliner gives up on them in the larger kernels
#if defined(__GNUC__)
#define TORCHPROBE_INLINE inline __attribute__((always_inline))
#else
#define TORCHPROBE_INLINE inline
#endif

template <typename scalar_t>
inline scalar_t softplus(scalar_t z) {  // torch.nn.functional.softplus (beta 1, threshold 20)
  return z > scalar_t(20) ? z : std::log1p(std::exp(z));
}

// exp and log as plain arithmetic on the bits, so that loops over particles vectorise
// (the C library's exp and log are calls the compiler cannot). exp: x = n ln2 + r with
// |r| <= ln2 / 2 (Cody-Waite), e^r by its Taylor polynomial (degree 13 for double, 7
// for float: truncation below 0.05 ulp), 2^n built in the exponent field; about an ulp
// from the library's. Below the smallest normal it returns 0, above 709 (88 for float)
// inf; NaN stays NaN. log: x = 2^e m with m in [sqrt(1/2), sqrt(2)), log m = 2 atanh(s),
// s = (m - 1) / (m + 1), by its odd series; for positive normal x (below the smallest
// normal it gives -inf, for a negative x or NaN NaN, for inf inf).
TORCHPROBE_INLINE double fast_exp(double x) {
  const double shift = 6755399441055744.0;  // 1.5 * 2^52: adding it rounds to an integer in the low bits
  const double xc = x < -708.0 ? -708.0 : (x > 709.0 ? 709.0 : x);
  const double t = xc * 1.4426950408889634 + shift, n = t - shift;
  const double r = (xc - n * 6.93147180369123816490e-01) - n * 1.90821492927058770002e-10;
  double p = 1.0 / 6227020800.0;
  p = p * r + 1.0 / 479001600.0;
  p = p * r + 1.0 / 39916800.0;
  p = p * r + 1.0 / 3628800.0;
  p = p * r + 1.0 / 362880.0;
  p = p * r + 1.0 / 40320.0;
  p = p * r + 1.0 / 5040.0;
  p = p * r + 1.0 / 720.0;
  p = p * r + 1.0 / 120.0;
  p = p * r + 1.0 / 24.0;
  p = p * r + 1.0 / 6.0;
  p = p * r + 0.5;
  p = p * r + 1.0;
  p = p * r + 1.0;
  const int64_t ti = std::bit_cast<int64_t>(t), si = std::bit_cast<int64_t>(shift);
  const int64_t bits = (ti - si + 1023) << 52;
  const double scale = std::bit_cast<double>(bits);
  double y = p * scale;
  y = x < -708.0 ? 0.0 : y;
  y = x > 709.0 ? std::numeric_limits<double>::infinity() : y;
  return y;
}

TORCHPROBE_INLINE float fast_exp(float x) {
  const float shift = 12582912.0f;  // 1.5 * 2^23
  const float xc = x < -87.0f ? -87.0f : (x > 88.0f ? 88.0f : x);
  const float t = xc * 1.44269504f + shift, n = t - shift;
  const float r = (xc - n * 0.693359375f) - n * -2.12194440e-4f;
  float p = 1.0f / 5040.0f;
  p = p * r + 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  const int32_t ti = std::bit_cast<int32_t>(t), si = std::bit_cast<int32_t>(shift);
  const int32_t bits = (ti - si + 127) << 23;
  const float scale = std::bit_cast<float>(bits);
  float y = p * scale;
  y = x < -87.0f ? 0.0f : y;
  y = x > 88.0f ? std::numeric_limits<float>::infinity() : y;
  return y;
}

TORCHPROBE_INLINE double fast_log(double x) {
  const int64_t bits = std::bit_cast<int64_t>(x);
  // exponent and mantissa in [1, 2), then the mantissa moved into [sqrt(1/2), sqrt(2))
  int64_t e = ((bits >> 52) & 0x7ff) - 1023;
  int64_t mb = (bits & 0x000fffffffffffffLL) | 0x3ff0000000000000LL;
  double m = std::bit_cast<double>(mb);
  const bool high = m > 1.4142135623730951;
  m = high ? 0.5 * m : m;
  e = high ? e + 1 : e;
  const double s = (m - 1.0) / (m + 1.0), s2 = s * s;
  double p = 2.0 / 23.0;
  p = p * s2 + 2.0 / 21.0;
  p = p * s2 + 2.0 / 19.0;
  p = p * s2 + 2.0 / 17.0;
  p = p * s2 + 2.0 / 15.0;
  p = p * s2 + 2.0 / 13.0;
  p = p * s2 + 2.0 / 11.0;
  p = p * s2 + 2.0 / 9.0;
  p = p * s2 + 2.0 / 7.0;
  p = p * s2 + 2.0 / 5.0;
  p = p * s2 + 2.0 / 3.0;
  p = p * s2 + 2.0;
  const double de = static_cast<double>(e);
  const double y = de * 6.93147180369123816490e-01 + (s * p + de * 1.90821492927058770002e-10);
  double out = x > std::numeric_limits<double>::max() ? x : y;  // inf stays inf
  out = x < std::numeric_limits<double>::min() ? -std::numeric_limits<double>::infinity() : out;
  out = x < 0.0 ? std::numeric_limits<double>::quiet_NaN() : out;
  return x != x ? x : out;  // NaN stays NaN
}

TORCHPROBE_INLINE float fast_log(float x) {
  const int32_t bits = std::bit_cast<int32_t>(x);
  int32_t e = ((bits >> 23) & 0xff) - 127;
  int32_t mb = (bits & 0x007fffff) | 0x3f800000;
  float m = std::bit_cast<float>(mb);
  const bool high = m > 1.41421356f;
  m = high ? 0.5f * m : m;
  e = high ? e + 1 : e;
  const float s = (m - 1.0f) / (m + 1.0f), s2 = s * s;
  float p = 2.0f / 11.0f;
  p = p * s2 + 2.0f / 9.0f;
  p = p * s2 + 2.0f / 7.0f;
  p = p * s2 + 2.0f / 5.0f;
  p = p * s2 + 2.0f / 3.0f;
  p = p * s2 + 2.0f;
  const float de = static_cast<float>(e);
  const float y = de * 0.693359375f + (s * p + de * -2.12194440e-4f);
  float out = x > std::numeric_limits<float>::max() ? x : y;  // inf stays inf
  out = x < std::numeric_limits<float>::min() ? -std::numeric_limits<float>::infinity() : out;
  out = x < 0.0f ? std::numeric_limits<float>::quiet_NaN() : out;
  return x != x ? x : out;  // NaN stays NaN
}

// tanh(x) = -expm1(-2|x|) / (2 + expm1(-2|x|)) with the sign of x, vectorisable like
// fast_exp: expm1 by its Taylor polynomial where |2x| < 0.35 (so that tanh keeps its
// relative precision near 0), by fast_exp - 1 elsewhere; a few ulps from the library's.
template <typename scalar_t>
TORCHPROBE_INLINE scalar_t fast_tanh(scalar_t x) {
  constexpr bool wide = sizeof(scalar_t) == 8;
  const scalar_t ax = x < 0 ? -x : x, y = scalar_t(-2) * ax;
  scalar_t p = wide ? scalar_t(1.0 / 6227020800.0) : scalar_t(1.0 / 40320.0);  // 1/13! or 1/8!
  if constexpr (wide) {
    p = p * y + scalar_t(1.0 / 479001600.0);
    p = p * y + scalar_t(1.0 / 39916800.0);
    p = p * y + scalar_t(1.0 / 3628800.0);
    p = p * y + scalar_t(1.0 / 362880.0);
    p = p * y + scalar_t(1.0 / 40320.0);
  }
  p = p * y + scalar_t(1.0 / 5040.0);
  p = p * y + scalar_t(1.0 / 720.0);
  p = p * y + scalar_t(1.0 / 120.0);
  p = p * y + scalar_t(1.0 / 24.0);
  p = p * y + scalar_t(1.0 / 6.0);
  p = p * y + scalar_t(0.5);
  p = p * y + scalar_t(1);
  const scalar_t em = ax < scalar_t(0.175) ? p * y : fast_exp(y) - scalar_t(1);
  const scalar_t r = -em / (scalar_t(2) + em);
  return x < 0 ? -r : r;
}

template <typename scalar_t>
struct FootBarrier {
  // (c0 / g - 1)^2 on (0.1 c0, c0), its quadratic continuation below 0.1 c0, 0 from c0 on
  scalar_t c0, g0, f0, f1, f2;
  explicit FootBarrier(double clearance = 1.0) {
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

// The footprint term's constants (torchprobe.fused.FootprintBarrier's consts, in order).
template <typename scalar_t>
struct FootConsts {
  scalar_t two_r, lat_lim, length, brake, lead_brake, dt, follower_cos;
  FootBarrier<scalar_t> barrier;
  int64_t first_free;
  FootConsts() : FootConsts(std::vector<double>(8, 1.0), 0) {}
  FootConsts(const std::vector<double>& c, int64_t first_free_step)
      : two_r(c[0]), lat_lim(c[2]), length(c[3]), brake(c[4]), lead_brake(c[5]), dt(c[6]), follower_cos(c[7]),
        barrier(c[1]), first_free(first_free_step) {}
};

// Footprint cost of one plan eb (T, 4) against one scene's modes: middle / tangent are
// the x planes at the scene's (N, K, T) block, their y planes `plane` further on;
// screen2, extra (N, K, T), guarded (N, K), at / velocity (N, K, S, 2) at that scene.
// heading_trig (T, 2): the cos and sin of eb's headings where the caller has them, or null.
// Adds the gradient to gb (T, 4) and returns the cost.
template <typename scalar_t>
scalar_t footprint_row(const scalar_t* eb, const scalar_t* middle, const scalar_t* tangent, int64_t plane,
                       const scalar_t* screen2, const scalar_t* extra, const scalar_t* guarded, const scalar_t* at,
                       const scalar_t* velocity, const scalar_t* offsets, const std::vector<int64_t>& steps,
                       int64_t N, int64_t K, int64_t T, int64_t C, const FootConsts<scalar_t>& k, scalar_t* gb,
                       const scalar_t* heading_trig = nullptr) {
  const int64_t S = static_cast<int64_t>(steps.size());
  // the ego's heading per step (cos, sin; T, 2), once (not once per agent mode), unless given
  thread_local std::vector<scalar_t> own;
  const scalar_t* trig = heading_trig;
  if (trig == nullptr) {
    own.resize(2 * T);
    for (int64_t t = 0; t < T; ++t) {
      own[2 * t] = std::cos(eb[t * 4 + 2]);
      own[2 * t + 1] = std::sin(eb[t * 4 + 2]);
    }
    trig = own.data();
  }
  scalar_t acc = 0;
  for (int64_t nk = 0; nk < N * K; ++nk) {
    const scalar_t w0 = guarded[nk];
    // most modes are nowhere near the plan: one vectorised pass finds whether any step is
    // inside the screen
    int64_t near = 0;
#pragma omp simd reduction(+ : near)
    for (int64_t t = 0; t < T; ++t) {
      const int64_t e = nk * T + t;
      const scalar_t dx = eb[t * 4] - middle[e], dy = eb[t * 4 + 1] - middle[plane + e];
      near += dx * dx + dy * dy < screen2[e] ? 1 : 0;
    }
    if (near == 0) continue;
    for (int64_t t = 0; t < T; ++t) {
      const int64_t e = nk * T + t;
      const scalar_t x = eb[t * 4], y = eb[t * 4 + 1];
      const scalar_t dx = x - middle[e], dy = y - middle[plane + e];
      if (!(dx * dx + dy * dy < screen2[e])) continue;  // too far apart to cost anything, or not guarded
      const scalar_t c = trig[2 * t], s = trig[2 * t + 1];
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
      k.barrier(dist - k.two_r - extra[e], f, fp);
      // a follower past its response time is not guarded (safety/layer.py follower_entries)
      const bool is_free = (dx * c + dy * s) > 0 && (tx * c + ty * s) > k.follower_cos && t >= k.first_free;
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
    const scalar_t x = eb[t * 4], y = eb[t * 4 + 1], v = eb[t * 4 + 3];
    const scalar_t c = trig[2 * t], s = trig[2 * t + 1];
    const scalar_t v_e = std::max(v, scalar_t(0));
    scalar_t g_x = 0, g_y = 0, g_th = 0, g_v = 0;
    for (int64_t nk = 0; nk < N * K; ++nk) {
      if (!(guarded[nk] > 0)) continue;
      const int64_t q = (nk * S + si) * 2;
      const scalar_t ddx = at[q] - x, ddy = at[q + 1] - y;
      const scalar_t lon = c * ddx + s * ddy, lat = -s * ddx + c * ddy;
      if (!(lon > 0 && std::abs(lat) < k.lat_lim)) continue;
      const scalar_t vx = velocity[q], vy = velocity[q + 1];
      const scalar_t vf_raw = c * vx + s * vy, v_f = std::max(vf_raw, scalar_t(0));
      const scalar_t dmin_raw =
          v_e * v_e / (scalar_t(2) * k.brake) + k.dt * v_e - v_f * v_f / (scalar_t(2) * k.lead_brake);
      scalar_t fh, fph;
      k.barrier(lon - k.length - std::max(dmin_raw, scalar_t(0)), fh, fph);
      acc += fh;
      const scalar_t on = dmin_raw > 0 ? scalar_t(1) : scalar_t(0);
      const scalar_t dvf_dth = vf_raw > 0 ? (-s * vx + c * vy) : scalar_t(0);
      g_x -= fph * c;
      g_y -= fph * s;
      g_th += fph * (lat + on * v_f / k.lead_brake * dvf_dth);
      if (v > 0) g_v -= fph * on * (v_e / k.brake + k.dt);
    }
    gb[t * 4] += g_x;
    gb[t * 4 + 1] += g_y;
    gb[t * 4 + 2] += g_th;
    gb[t * 4 + 3] += g_v;
  }
  return acc;
}

// Soft barrier of one plan's positions ego (T, 2) against one scene's modes: means
// (N, K, T, 2), prec (N, K, T, 4), bures2 (N, K, T), probs (N, K), mask (N); risk_pos
// (T, 2) or null (the risk on the plan). Writes risk (N, K, T), adds the cost's
// gradient with respect to ego to grad (T, 2) with `stride` between steps, returns the
// cost. One loop over all N K T entries, so that it vectorises without a remainder per
// mode: the plan's positions, the probabilities and the mask are laid out per entry
// first, and each entry's gradient is summed over the modes after. softplus is
// log(1 + e^z) and its slope e^z / (1 + e^z) from the same e^z (torch's log1p differs by
// at most an ulp of 1 where e^z is that small; above 20 both are torch's threshold's).
template <typename scalar_t>
scalar_t soft_barrier_row(const scalar_t* ego, int64_t ego_stride, const scalar_t* risk_pos, const scalar_t* means,
                          const scalar_t* prec, const scalar_t* bures2, const scalar_t* probs, const bool* mask,
                          int64_t N, int64_t K, int64_t T, scalar_t alpha, scalar_t L, scalar_t beta, scalar_t* risk,
                          scalar_t* grad, int64_t grad_stride) {
  const bool on_plan = risk_pos == nullptr;
  const int64_t NK = N * K, NKT = NK * T;
  thread_local std::vector<scalar_t> buf;
  buf.resize(9 * NKT + 4 * T);
  scalar_t* ex = buf.data();
  scalar_t* ey = ex + NKT;
  scalar_t* pe = ey + NKT;  // p_k per entry
  scalar_t* lv = pe + NKT;  // 1 for a real agent, 0 for padding (its risk only: the cutoff reads it)
  scalar_t* gx = lv + NKT;
  scalar_t* gy = gx + NKT;
  // where the risk is measured from: the plan itself (the default) reads ex, ey, not a copy
  scalar_t* rx = on_plan ? ex : gy + NKT;
  scalar_t* ry = on_plan ? ey : gy + 2 * NKT;
  scalar_t* step = gy + 3 * NKT;  // (4, T): the plan's x, y, then the risk positions' x, y
  scalar_t* zq = step + 4 * T;  // -beta q per entry, between the two passes
  for (int64_t t = 0; t < T; ++t) {
    step[t] = ego[t * ego_stride];
    step[T + t] = ego[t * ego_stride + 1];
    step[2 * T + t] = on_plan ? step[t] : risk_pos[t * 2];
    step[3 * T + t] = on_plan ? step[T + t] : risk_pos[t * 2 + 1];
  }
  for (int64_t nk = 0; nk < NK; ++nk) {
    const scalar_t p = probs[nk], live = mask[nk / K] ? scalar_t(1) : scalar_t(0);
#pragma omp simd
    for (int64_t t = 0; t < T; ++t) {
      const int64_t e = nk * T + t;
      ex[e] = step[t];
      ey[e] = step[T + t];
      pe[e] = p;
      lv[e] = live;
    }
    if (!on_plan) {
#pragma omp simd
      for (int64_t t = 0; t < T; ++t) {
        rx[nk * T + t] = step[2 * T + t];
        ry[nk * T + t] = step[3 * T + t];
      }
    }
  }
  const scalar_t one = 1, zero = 0, half = 0.5, cap = 20;
  const scalar_t la = on_plan ? L * alpha : zero;  // dr/dp = -alpha p e d / W only where the risk is on the plan
  // Two passes, each with a shorter chain of dependent operations than the two together
  // (sqrt, exp, then exp, log): more of the loop's iterations fit in the CPU's window.
  // The first: the risk, q and the gradient's direction d q / d p (into gx, gy).
#pragma omp simd
  for (int64_t e = 0; e < NKT; ++e) {
    const scalar_t mx = means[e * 2], my = means[e * 2 + 1];
    const scalar_t dx = ex[e] - mx, dy = ey[e] - my;
    const scalar_t pxx = prec[e * 4], pxy = half * (prec[e * 4 + 1] + prec[e * 4 + 2]), pyy = prec[e * 4 + 3];
    const scalar_t Pdx = pxx * dx + pxy * dy, Pdy = pxy * dx + pyy * dy;
    const scalar_t m2 = dx * Pdx + dy * Pdy;
    const scalar_t m = std::sqrt(m2 < zero ? zero : m2);  // NaN stays NaN: the row falls back
    const scalar_t qx = rx[e] - mx, qy = ry[e] - my;
    const scalar_t w2 = qx * qx + qy * qy + bures2[e];
    const scalar_t W = std::sqrt(w2 < zero ? zero : w2);
    const scalar_t eW = fast_exp(-alpha * W);
    const scalar_t r = pe[e] * (one + eW);
    risk[e] = r;
    zq[e] = -beta * (m - L * r);
    // d|d|_P/dp = P d / |d|_P (0 at the kink); dr/dp where the risk is on the plan
    const scalar_t inv_m = m > zero ? one / m : zero;
    const scalar_t kk = la * pe[e] * eW * (W > zero ? one / W : zero);
    gx[e] = Pdx * inv_m + kk * dx;
    gy[e] = Pdy * inv_m + kk * dy;
  }
  // The second: softplus(-beta q) and its slope, d softplus(-beta q) / dq = -beta sigmoid(-beta q).
  scalar_t acc = 0;
#pragma omp simd reduction(+ : acc)
  for (int64_t e = 0; e < NKT; ++e) {
    const scalar_t z = zq[e];
    const scalar_t ez = fast_exp(z);
    const bool big = z > cap;
    const scalar_t sp = big ? z : fast_log(one + ez);
    const scalar_t sg = big ? -beta : -beta * ez / (one + ez);
    const bool live = lv[e] > zero;
    acc += live ? sp : zero;
    gx[e] = live ? sg * gx[e] : zero;
    gy[e] = live ? sg * gy[e] : zero;
  }
  scalar_t* sx = step;  // the gradient summed over the modes, per step (reuses the plan's rows)
  scalar_t* sy = step + T;
  for (int64_t t = 0; t < T; ++t) sx[t] = sy[t] = zero;
  for (int64_t nk = 0; nk < NK; ++nk) {
#pragma omp simd
    for (int64_t t = 0; t < T; ++t) {
      sx[t] += gx[nk * T + t];
      sy[t] += gy[nk * T + t];
    }
  }
  for (int64_t t = 0; t < T; ++t) {
    grad[t * grad_stride] += sx[t];
    grad[t * grad_stride + 1] += sy[t];
  }
  return acc;
}

// KL(b || b'_k) of one agent's K modes for logits l_km = s_km + c_m d_k (ParticleKL):
// dist (K), s (K, M), c (M), lw (M) normalised log-weights and w (M) their exp, S (K),
// Cbar. Writes kl (K), the softmax pi (K, M) and the posterior weights q (K, M) that
// the backward reads; scratch holds 3 M. q_km = w_m pi_km / Z_k is formed directly,
// and in the log domain only for a mode whose Z_k would underflow. The loops run
// over the particles, contiguous, so that they vectorise.
template <typename scalar_t>
void kl_agent(const scalar_t* dist, const scalar_t* s, const scalar_t* c, const scalar_t* lw, const scalar_t* w,
              const scalar_t* S, scalar_t Cbar, int64_t K, int64_t M, scalar_t* kl, scalar_t* pi, scalar_t* q,
              scalar_t* scratch) {
  scalar_t* top = scratch;
  scalar_t* inv = scratch + M;
  scalar_t* Lm = scratch + 2 * M;
  const scalar_t neg_inf = -std::numeric_limits<scalar_t>::infinity();
  for (int64_t m = 0; m < M; ++m) top[m] = neg_inf;
  for (int64_t k = 0; k < K; ++k) {  // the logits, into pi for now, and their largest per particle
    const scalar_t dk = dist[k];
    const scalar_t* sk = s + k * M;
    scalar_t* pk = pi + k * M;
#pragma omp simd
    for (int64_t m = 0; m < M; ++m) {
      const scalar_t e = sk[m] + c[m] * dk;
      pk[m] = e;
      top[m] = e > top[m] ? e : top[m];
    }
  }
  for (int64_t m = 0; m < M; ++m) inv[m] = 0;
  for (int64_t k = 0; k < K; ++k) {
    scalar_t* pk = pi + k * M;
#pragma omp simd
    for (int64_t m = 0; m < M; ++m) {
      const scalar_t x = fast_exp(pk[m] - top[m]);
      pk[m] = x;
      inv[m] += x;
    }
  }
  scalar_t wL = 0;  // sum_m w_m L_m
#pragma omp simd reduction(+ : wL)
  for (int64_t m = 0; m < M; ++m) {
    Lm[m] = top[m] + fast_log(inv[m]);
    inv[m] = scalar_t(1) / inv[m];
    wL += w[m] * Lm[m];
  }
  for (int64_t k = 0; k < K; ++k) {
    scalar_t* pk = pi + k * M;
#pragma omp simd
    for (int64_t m = 0; m < M; ++m) pk[m] *= inv[m];
  }
  const scalar_t tiny = std::numeric_limits<scalar_t>::min() * scalar_t(1e8);
  for (int64_t k = 0; k < K; ++k) {
    scalar_t* qk = q + k * M;
    const scalar_t* pk = pi + k * M;
    scalar_t z = 0;
#pragma omp simd reduction(+ : z)
    for (int64_t m = 0; m < M; ++m) z += w[m] * pk[m];
    scalar_t log_z;
    if (z > tiny) {
      const scalar_t iz = scalar_t(1) / z;
#pragma omp simd
      for (int64_t m = 0; m < M; ++m) qk[m] = w[m] * pk[m] * iz;
      log_z = std::log(z);
    } else {  // log-sum-exp of log pi + lw
      const scalar_t dk = dist[k];
      const scalar_t* sk = s + k * M;
      scalar_t hi = neg_inf;
      for (int64_t m = 0; m < M; ++m) {
        qk[m] = sk[m] + c[m] * dk - Lm[m] + lw[m];
        hi = std::max(hi, qk[m]);
      }
      scalar_t zz = 0;
      for (int64_t m = 0; m < M; ++m) {
        qk[m] = std::exp(qk[m] - hi);
        zz += qk[m];
      }
      for (int64_t m = 0; m < M; ++m) qk[m] /= zz;
      log_z = hi + std::log(zz);
    }
    kl[k] = log_z - (S[k] + Cbar * dist[k] - wL);
  }
}

// The gradient of sum_k g_k KL_k with respect to dist (K), from kl_agent's pi and q
// (ParticleKL.backward): g_j (sum_m q_jm c_m - Cbar) - sum_m c_m pi_jm (sum_k g_k q_km - w_m sum_k g_k).
// scratch holds M.
template <typename scalar_t>
void kl_agent_backward(const scalar_t* g, const scalar_t* pi, const scalar_t* q, const scalar_t* c,
                       const scalar_t* w, scalar_t Cbar, int64_t K, int64_t M, scalar_t* grad, scalar_t* scratch) {
  scalar_t gsum = 0;
  for (int64_t k = 0; k < K; ++k) {
    gsum += g[k];
    const scalar_t* qk = q + k * M;
    scalar_t a = 0;
#pragma omp simd reduction(+ : a)
    for (int64_t m = 0; m < M; ++m) a += qk[m] * c[m];
    grad[k] = g[k] * (a - Cbar);
  }
  scalar_t* inner = scratch;  // c_m (sum_k g_k q_km - w_m sum_k g_k)
#pragma omp simd
  for (int64_t m = 0; m < M; ++m) inner[m] = -w[m] * gsum;
  for (int64_t k = 0; k < K; ++k) {
    const scalar_t gk = g[k];
    const scalar_t* qk = q + k * M;
#pragma omp simd
    for (int64_t m = 0; m < M; ++m) inner[m] += gk * qk[m];
  }
#pragma omp simd
  for (int64_t m = 0; m < M; ++m) inner[m] *= c[m];
  for (int64_t k = 0; k < K; ++k) {
    const scalar_t* pk = pi + k * M;
    scalar_t acc = 0;
#pragma omp simd reduction(+ : acc)
    for (int64_t m = 0; m < M; ++m) acc += pk[m] * inner[m];
    grad[k] -= acc;
  }
}

// kl_agent_fused's block of particles; the solve pads M to whole blocks
constexpr int kParticleBlock = 16;

// kl_agent and kl_agent_backward in two passes over the particles for K modes known at
// compile time: the first forms each particle's softmax over the modes, L_m, and the sums
// Z_k and sum_m w_m L_m, keeping pi (K, M); the second the gradient's sums over q_km =
// w_m pi_km / Z_k without storing q. The particles run in blocks of kBlock lanes whose
// accumulators are arrays, so that the blocks vectorise whatever K is. g (K): each KL's
// weight; writes kl (K) and grad (K, with respect to dist). A mode of weight 0 needs no q
// (its pi enters the gradient, its q_k does not): where its Z_k underflows (a mode of
// probability 0: log p_k is log of the smallest normal) its KL, which nothing reads, is 0.
// Returns false, having written nothing but pi, where M is not a whole number of blocks or
// the Z_k of a weighted mode is so small (or not finite) that q must be formed in the log
// domain: the caller then runs the two above.
template <int KK, typename scalar_t>
bool kl_agent_fused(const scalar_t* dist, const scalar_t* s, const scalar_t* c, const scalar_t* w,
                    const scalar_t* S, scalar_t Cbar, const scalar_t* g, int64_t M, scalar_t* kl, scalar_t* grad,
                    scalar_t* pi) {
  constexpr int kBlock = kParticleBlock;
  if (M % kBlock != 0) return false;
  scalar_t d[KK];
  for (int k = 0; k < KK; ++k) d[k] = dist[k];
  scalar_t zb[KK][kBlock] = {}, wb[kBlock] = {};
  for (int64_t m0 = 0; m0 < M; m0 += kBlock) {
#pragma omp simd
    for (int j = 0; j < kBlock; ++j) {
      const int64_t m = m0 + j;
      const scalar_t cm = c[m], wm = w[m];
      scalar_t l[KK];
      scalar_t top = -std::numeric_limits<scalar_t>::infinity();
#pragma GCC unroll 8
      for (int k = 0; k < KK; ++k) {
        l[k] = s[k * M + m] + cm * d[k];
        top = l[k] > top ? l[k] : top;
      }
      scalar_t sum = 0;
#pragma GCC unroll 8
      for (int k = 0; k < KK; ++k) {
        l[k] = fast_exp(l[k] - top);
        sum += l[k];
      }
      const scalar_t inv = scalar_t(1) / sum;
      wb[j] += wm * (top + fast_log(sum));
#pragma GCC unroll 8
      for (int k = 0; k < KK; ++k) {
        const scalar_t p = l[k] * inv;
        pi[k * M + m] = p;
        zb[k][j] += wm * p;
      }
    }
  }
  const scalar_t tiny = std::numeric_limits<scalar_t>::min() * scalar_t(1e8);
  scalar_t z[KK], zi[KK], wL = 0, gsum = 0;
  for (int j = 0; j < kBlock; ++j) wL += wb[j];
  bool skipped[KK];
  for (int k = 0; k < KK; ++k) {
    z[k] = 0;
    for (int j = 0; j < kBlock; ++j) z[k] += zb[k][j];
    skipped[k] = !(z[k] > tiny);
    if (skipped[k] && (g[k] != 0 || !std::isfinite(z[k]))) return false;
    zi[k] = skipped[k] ? scalar_t(0) : scalar_t(1) / z[k];
    gsum += g[k];
  }
  scalar_t gk[KK];
  for (int k = 0; k < KK; ++k) gk[k] = g[k];
  scalar_t ab[KK][kBlock] = {}, bb[KK][kBlock] = {};
  for (int64_t m0 = 0; m0 < M; m0 += kBlock) {
#pragma omp simd
    for (int j = 0; j < kBlock; ++j) {
      const int64_t m = m0 + j;
      const scalar_t cm = c[m], wm = w[m];
      scalar_t inner = -wm * gsum;
#pragma GCC unroll 8
      for (int k = 0; k < KK; ++k) {
        const scalar_t q = wm * pi[k * M + m] * zi[k];
        inner += gk[k] * q;
        ab[k][j] += q * cm;
      }
      inner *= cm;
#pragma GCC unroll 8
      for (int k = 0; k < KK; ++k) bb[k][j] += pi[k * M + m] * inner;
    }
  }
  for (int k = 0; k < KK; ++k) {
    scalar_t a = 0, b = 0;
    for (int j = 0; j < kBlock; ++j) {
      a += ab[k][j];
      b += bb[k][j];
    }
    kl[k] = skipped[k] ? scalar_t(0) : std::log(z[k]) - (S[k] + Cbar * d[k] - wL);
    grad[k] = gk[k] * (a - Cbar) - b;
  }
  return true;
}

// kl_agent_fused for this K where it is instantiated (1 to 6 modes); false otherwise.
template <typename scalar_t>
bool kl_agent_fused_any(int64_t K, const scalar_t* dist, const scalar_t* s, const scalar_t* c, const scalar_t* w,
                        const scalar_t* S, scalar_t Cbar, const scalar_t* g, int64_t M, scalar_t* kl, scalar_t* grad,
                        scalar_t* pi) {
  switch (K) {
    case 1: return kl_agent_fused<1>(dist, s, c, w, S, Cbar, g, M, kl, grad, pi);
    case 2: return kl_agent_fused<2>(dist, s, c, w, S, Cbar, g, M, kl, grad, pi);
    case 3: return kl_agent_fused<3>(dist, s, c, w, S, Cbar, g, M, kl, grad, pi);
    case 4: return kl_agent_fused<4>(dist, s, c, w, S, Cbar, g, M, kl, grad, pi);
    case 5: return kl_agent_fused<5>(dist, s, c, w, S, Cbar, g, M, kl, grad, pi);
    case 6: return kl_agent_fused<6>(dist, s, c, w, S, Cbar, g, M, kl, grad, pi);
    default: return false;
  }
}

}  // namespace torchprobe_native
