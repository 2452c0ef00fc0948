// The planner's whole Adam solve in one call (torch.ops.torchprobe.adam_solve):
// every iteration of every row (scene x candidate reference x guess), each row
// with its own forward and hand-derived backward of the objective
//   a1 utility + a2 soft barrier - a3 sum_i Info^i + w footprint (+ CC-MPC's chance term),
// the rollout's adjoint, the Adam step on z (u = c + h tanh z), and the stall test
// and best iterate of Planner._solve. Rows run in parallel (at::parallel_for); a
// scene's rows read its predictions and belief once, from scene-level tensors.
// The autograd path (torchprobe/planner/adam.py, the terms in torchprobe/costs)
// is the reference: tests/test_native_solve.py compares the two.
// CC-MPC's chance constraints (costs/chance.py) are an augmented Lagrangian whose
// multipliers each row updates every few iterations, as Planner._solve does.
// Not covered: the "expected" information variant; the planner keeps the torch solve for it.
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

using torchprobe_native::FootConsts;

constexpr double kEps = 1e-8;  // adam.py's _EPS

template <typename scalar_t>
struct Problem {
  // sizes
  int64_t R, S, per, N, K, T, M, C, iterations, patience;
  // rows
  const scalar_t *state0, *z0, *u0, *reference;
  scalar_t centre[2], half[2], q[4], r[2];
  bool reference_frame, risk_on_reference, per_mode;
  // scene level
  const scalar_t *means, *prec, *bures2, *probs;
  const bool* mask;
  const scalar_t *logits, *phi, *log_weights, *weights, *Ssum, *Cbar;  // null without the information term
  const scalar_t *middle, *tangent, *screen2, *extra, *guarded, *at, *velocity, *offsets;  // null without footprint
  // CC-MPC (null without): the agents' circle centres (S, N, K, Cc, 2, T), the pair distance
  // added where a heading is unknown (S, N, K, T), the covariance entries c00, c01, c11
  // (3, S, N, K, T), the ego's circle offsets (Cc)
  const scalar_t *c_centres, *c_extra, *c_cov, *c_offsets;
  int64_t c_circles, c_every;
  scalar_t c_z, c_r_safe, c_rho;
  std::vector<int64_t> steps;
  int64_t plane;
  FootConsts<scalar_t> foot;
  // constants
  scalar_t dt, a1, a2, a3, risk_alpha, L, beta, d_max, tau, lr, tol, w_foot;
  scalar_t beta1, beta2, keep1, keep2;  // Adam's decay rates and 1 - each (rounded once, as in adam.py)
  scalar_t turn_speed;  // [m/s] the yaw authority's (dynamics.yaw_authority); 0: none
};

// Per-thread scratch for one row's evaluation.
template <typename scalar_t>
struct Work {
  // tz: tanh z (T, 2); trig: cos and sin of each state's heading (T+1, 2); for the row
  // ref_row, whose reference stays the same over its iterations (row_setup): ref_trig the
  // reference headings' cos and sin (T, 2), riskpos its positions (T, 2)
  // lam, g: the chance term's multipliers and margins (N, K, T), the row's own; c_scratch its per-step work
  // ddx, ddy: the information term's distance derivatives (K, T each, x and y), th_k the
  // tanh of each distance (K, T); plan_xy, ginfo its positions and gradient (2, T), kxy the
  // positions repeated per mode (2, K, T)
  // u: the commanded controls (T, 2); yaw: the yaw rates applied (T), auth and dauth the
  // yaw authority s(v_t) and its derivative in v_t (T each)
  std::vector<scalar_t> u, yaw, auth, dauth, tz, x, trig, ref_trig, G, Gu, gpos, gfoot, risk, riskpos, dist, kl,
      pi, qq, scratch, gk, gd, ddx, ddy, th_k, kxy, plan_xy, ginfo, lam, g, c_scratch;
  std::vector<char> clamp;
  // the latest evaluation's unweighted terms (utility, safety, information, footprint, chance),
  // largest chance-constraint violation and Info^i per agent (N): what the planner reports
  scalar_t terms[5], violation;
  std::vector<scalar_t> info;
  int64_t ref_row = -1;
  Work(const Problem<scalar_t>& p)
      : u(p.T * 2), yaw(p.T), auth(p.T), dauth(p.T), tz(p.T * 2), x((p.T + 1) * 4), trig((p.T + 1) * 2),
        ref_trig(p.T * 2), G(p.T * 4), Gu(p.T * 2), gpos(p.T * 2), gfoot(p.T * 4), risk(p.N * p.K * p.T),
        riskpos(p.T * 2), dist(p.K), kl(p.K), pi(p.K * p.M), qq(p.K * p.M), scratch(3 * p.M), gk(p.K), gd(p.K),
        ddx(p.K * p.T), ddy(p.K * p.T), th_k(p.K * p.T), kxy(2 * p.K * p.T), plan_xy(2 * p.T), ginfo(2 * p.T),
        lam(p.c_centres ? p.N * p.K * p.T : 0), g(p.c_centres ? p.N * p.K * p.T : 0),
        c_scratch(p.c_centres ? (2 * p.c_circles + 5) * p.T : 0), clamp(p.T),
        terms{0, 0, 0, 0, 0}, violation(0), info(p.N) {}
};

// a - 2 pi round(a / 2 pi): the heading error in [-pi, pi], as atan2(sin a, cos a) (tracking.wrap_angle)
template <typename scalar_t>
inline scalar_t wrap_angle(scalar_t a) {
  const scalar_t two_pi = scalar_t(6.283185307179586476925286766559);
  return a - two_pi * std::floor(a / two_pi + scalar_t(0.5));
}

// What `row`'s evaluations read of its reference, once per row: ref_trig and riskpos.
template <typename scalar_t>
void row_setup(const Problem<scalar_t>& p, int64_t row, Work<scalar_t>& w) {
  if (w.ref_row == row) return;
  const scalar_t* ref = p.reference + row * (p.T + 1) * 4;
  for (int64_t t = 0; t < p.T; ++t) {
    const scalar_t* rt = ref + (t + 1) * 4;
    w.ref_trig[t * 2] = std::cos(rt[2]);
    w.ref_trig[t * 2 + 1] = std::sin(rt[2]);
    w.riskpos[t * 2] = rt[0];
    w.riskpos[t * 2 + 1] = rt[1];
  }
  w.ref_row = row;
}

// The soft barrier of `row`'s plan xs (its states 1..T, (T, 4)) against its scene: writes
// risk (N, K, T), the gradient with respect to the positions into w.gpos; returns the cost.
template <typename scalar_t>
scalar_t row_soft_barrier(const Problem<scalar_t>& p, int64_t row, const scalar_t* xs, Work<scalar_t>& w,
                          scalar_t* risk) {
  const int64_t N = p.N, K = p.K, T = p.T, NKT = N * K * T, s = row / p.per;
  std::fill(w.gpos.begin(), w.gpos.end(), scalar_t(0));
  return torchprobe_native::soft_barrier_row<scalar_t>(
      xs, 4, p.risk_on_reference ? w.riskpos.data() : nullptr, p.means + s * NKT * 2, p.prec + s * NKT * 4,
      p.bures2 + s * NKT, p.probs + s * N * K, p.mask + s * N, N, K, T, p.risk_alpha, p.L, p.beta, risk,
      w.gpos.data(), 2);
}

// CC-MPC's chance term of the plan x (T+1, 4), trig its headings' cos and sin, against scene
// s (chance.chance_margins, costs/chance.py): per agent mode and step the margin g, the
// smallest over pairs of circles of |ego circle - agent circle| - z |C^1/2 a| (a their
// unit vector, the spread held constant as in chance._margin; the first of equal pairs),
// less r_safe and the extra pair distance; the value sum (relu(lam - rho g)^2 - lam^2) /
// (2 rho) over the modes with p_k > 0 of real agents. Writes w.g and w.violation, adds the
// gradient to w.G; returns the value. The loops run over the steps, so that they vectorise.
template <typename scalar_t>
scalar_t chance_term(const Problem<scalar_t>& p, int64_t s, const scalar_t* x, const scalar_t* cs,
                     Work<scalar_t>& w) {
  const int64_t N = p.N, K = p.K, T = p.T, Cc = p.c_circles, NKT = N * K * T, plane = p.S * NKT;
  const scalar_t inactive = scalar_t(1e6);  // chance.INACTIVE
  const scalar_t inf = std::numeric_limits<scalar_t>::infinity(), eps = scalar_t(1e-12), z = p.c_z;
  // the ego's circles (Cc, T) and the per-step scratch of the binding pair
  scalar_t* ex = w.c_scratch.data();
  scalar_t* ey = ex + Cc * T;
  scalar_t* best = ey + Cc * T;
  scalar_t* bx = best + T;
  scalar_t* by = bx + T;
  scalar_t* bd = by + T;
  scalar_t* bo = bd + T;
  for (int64_t i = 0; i < Cc; ++i)
    for (int64_t t = 0; t < T; ++t) {
      ex[i * T + t] = x[(t + 1) * 4] + p.c_offsets[i] * cs[(t + 1) * 2];
      ey[i * T + t] = x[(t + 1) * 4 + 1] + p.c_offsets[i] * cs[(t + 1) * 2 + 1];
    }
  scalar_t acc = 0, worst = 0;
  for (int64_t nk = 0; nk < N * K; ++nk) {
    scalar_t* gt = w.g.data() + nk * T;
    const bool live = p.mask[s * N + nk / K] && p.probs[s * N * K + nk] > 0;
    if (!live) {
      for (int64_t t = 0; t < T; ++t) gt[t] = inactive;
      continue;
    }
    const int64_t e0 = s * NKT + nk * T;
    const scalar_t* c00 = p.c_cov + e0;
    const scalar_t* c01 = p.c_cov + plane + e0;
    const scalar_t* c11 = p.c_cov + 2 * plane + e0;
    const scalar_t* ext = p.c_extra + e0;
    for (int64_t t = 0; t < T; ++t) best[t] = inf;
    for (int64_t i = 0; i < Cc; ++i) {
      const scalar_t* exi = ex + i * T;
      const scalar_t* eyi = ey + i * T;
      const scalar_t oi = p.c_offsets[i];
      for (int64_t j = 0; j < Cc; ++j) {
        // the agent circles planar: (S, N, K, Cc, 2, T)
        const scalar_t* ax = p.c_centres + ((s * N * K + nk) * Cc + j) * 2 * T;
        const scalar_t* ay = ax + T;
#pragma omp simd
        for (int64_t t = 0; t < T; ++t) {
          const scalar_t dx = exi[t] - ax[t], dy = eyi[t] - ay[t];
          const scalar_t d2 = dx * dx + dy * dy;
          const scalar_t d = std::sqrt(d2 > eps ? d2 : eps);
          const scalar_t a0 = dx / d, a1 = dy / d;
          const scalar_t quad = a0 * a0 * c00[t] + scalar_t(2) * a0 * a1 * c01[t] + a1 * a1 * c11[t];
          const scalar_t m = d - z * std::sqrt(quad > 0 ? quad : scalar_t(0));
          const bool take = m < best[t];
          best[t] = take ? m : best[t];
          bx[t] = take ? dx : bx[t];
          by[t] = take ? dy : by[t];
          bd[t] = take ? d : bd[t];
          bo[t] = take ? oi : bo[t];
        }
      }
    }
    const scalar_t* lam = w.lam.data() + nk * T;
    scalar_t part = 0, low = 0;
#pragma omp simd reduction(+ : part) reduction(max : low)
    for (int64_t t = 0; t < T; ++t) {
      const scalar_t gv = best[t] - p.c_r_safe - ext[t];
      gt[t] = gv;
      low = std::max(low, -gv);
      const scalar_t l = lam[t], hinge = std::max(l - p.c_rho * gv, scalar_t(0));
      part += (hinge * hinge - l * l) / (scalar_t(2) * p.c_rho);
      // d value / d g = -hinge; d g / d ego circle = a; the circle moves with the heading
      const scalar_t gx = -hinge * bx[t] / bd[t], gy = -hinge * by[t] / bd[t];
      const scalar_t c = cs[(t + 1) * 2], sn = cs[(t + 1) * 2 + 1];
      w.G[t * 4] += gx;
      w.G[t * 4 + 1] += gy;
      w.G[t * 4 + 2] += bo[t] * (gy * c - gx * sn);
    }
    acc += part;
    worst = std::max(worst, low);
  }
  w.violation = worst;
  return acc;
}

// f(z) of row `row` and its gradient with respect to z (T, 2) into gz; returns f.
template <typename scalar_t>
scalar_t evaluate(const Problem<scalar_t>& p, int64_t row, const scalar_t* z, scalar_t* gz, Work<scalar_t>& w) {
  const int64_t T = p.T, N = p.N, K = p.K, M = p.M, s = row / p.per;
  const scalar_t dt = p.dt;
  row_setup(p, row, w);
#pragma omp simd
  for (int64_t i = 0; i < T * 2; ++i) w.tz[i] = torchprobe_native::fast_tanh(z[i]);
  for (int64_t t = 0; t < T; ++t)
    for (int j = 0; j < 2; ++j) w.u[t * 2 + j] = p.centre[j] + p.half[j] * w.tz[t * 2 + j];
  // rollout (dynamics.py): explicit Euler, the speed held at >= 0 step by step, the yaw rate
  // times the yaw authority; each heading's cos and sin once, for the rollout, its adjoint
  // and the footprint term
  scalar_t* x = w.x.data();
  scalar_t* cs = w.trig.data();
  for (int j = 0; j < 4; ++j) x[j] = p.state0[row * 4 + j];
  cs[0] = std::cos(x[2]);
  cs[1] = std::sin(x[2]);
  for (int64_t t = 0; t < T; ++t) {
    const scalar_t* a = x + t * 4;
    scalar_t* b = x + (t + 1) * 4;
    b[0] = a[0] + dt * a[3] * cs[t * 2];
    b[1] = a[1] + dt * a[3] * cs[t * 2 + 1];
    // s(v) = min(max(v, 0) / turn_speed, 1); its derivative where torch's two clamps pass it
    scalar_t s_v = 1, ds_v = 0;
    if (p.turn_speed > 0) {
      const scalar_t r = std::max(a[3], scalar_t(0)) / p.turn_speed;
      s_v = std::min(r, scalar_t(1));
      ds_v = (a[3] >= 0 && r <= 1) ? scalar_t(1) / p.turn_speed : scalar_t(0);
    }
    w.auth[t] = s_v;
    w.dauth[t] = ds_v;
    w.yaw[t] = w.u[t * 2 + 1] * s_v;
    b[2] = a[2] + dt * w.yaw[t];
    const scalar_t nv = a[3] + dt * w.u[t * 2];
    w.clamp[t] = nv < 0;
    b[3] = nv < 0 ? scalar_t(0) : nv;
    cs[(t + 1) * 2] = std::cos(b[2]);
    cs[(t + 1) * 2 + 1] = std::sin(b[2]);
  }
  std::fill(w.G.begin(), w.G.end(), scalar_t(0));
  std::fill(w.Gu.begin(), w.Gu.end(), scalar_t(0));
  const scalar_t* ref = p.reference + row * (T + 1) * 4;
  scalar_t f = 0;
  for (scalar_t& v : w.terms) v = 0;
  w.violation = 0;
  std::fill(w.info.begin(), w.info.end(), scalar_t(0));
  if (p.a1 != 0) {  // utility (tracking.py)
    scalar_t acc = 0;
    for (int64_t t = 1; t <= T; ++t) {
      const scalar_t* st = x + t * 4;
      const scalar_t* rt = ref + t * 4;
      const scalar_t ex = st[0] - rt[0], ey = st[1] - rt[1];
      scalar_t e0 = ex, e1 = ey, c = 1, sn = 0;
      if (p.reference_frame) {
        c = w.ref_trig[(t - 1) * 2];
        sn = w.ref_trig[(t - 1) * 2 + 1];
        e0 = c * ex + sn * ey;
        e1 = -sn * ex + c * ey;
      }
      const scalar_t dth = st[2] - rt[2], eth = wrap_angle(dth), ev = st[3] - rt[3];
      acc += e0 * e0 * p.q[0] + e1 * e1 * p.q[1] + eth * eth * p.q[2] + ev * ev * p.q[3];
      scalar_t* g = w.G.data() + (t - 1) * 4;
      const scalar_t g0 = 2 * p.q[0] * e0, g1 = 2 * p.q[1] * e1;
      g[0] += p.a1 * (p.reference_frame ? g0 * c - g1 * sn : g0);
      g[1] += p.a1 * (p.reference_frame ? g0 * sn + g1 * c : g1);
      g[2] += p.a1 * 2 * p.q[2] * eth;
      g[3] += p.a1 * 2 * p.q[3] * ev;
    }
    for (int64_t t = 0; t < T; ++t) {
      const scalar_t a = w.u[t * 2], om = w.yaw[t];  // the control cost is on the yaw rate applied
      acc += a * a * p.r[0] + om * om * p.r[1];
      w.Gu[t * 2] += p.a1 * 2 * p.r[0] * a;
      w.Gu[t * 2 + 1] += p.a1 * 2 * p.r[1] * om;
    }
    f += p.a1 * acc;
    w.terms[0] = acc;
  }
  const int64_t NKT = N * K * T;
  if (p.a2 != 0 || p.a3 != 0) {  // the soft barrier, and the risk the information term's cutoff reads
    const scalar_t cost = row_soft_barrier(p, row, x + 4, w, w.risk.data());
    w.terms[1] = cost;
    if (p.a2 != 0) {
      f += p.a2 * cost;
      for (int64_t t = 0; t < T; ++t) {
        w.G[t * 4] += p.a2 * w.gpos[t * 2];
        w.G[t * 4 + 1] += p.a2 * w.gpos[t * 2 + 1];
      }
    }
  }
  if (p.a3 != 0 && p.logits != nullptr) {  // -a3 sum_i Info^i (costs/information.py, variant "kl")
    // the plan's positions and the term's gradient with respect to them, planar (T each)
    scalar_t* px = w.plan_xy.data();
    scalar_t* py = px + T;
    scalar_t* gx = w.ginfo.data();
    scalar_t* gy = gx + T;
    for (int64_t t = 0; t < T; ++t) {
      px[t] = x[(t + 1) * 4];
      py[t] = x[(t + 1) * 4 + 1];
      gx[t] = gy[t] = 0;
    }
    scalar_t* kx = w.kxy.data();
    scalar_t* ky = kx + K * T;
    for (int64_t k = 0; k < K; ++k)
      for (int64_t t = 0; t < T; ++t) {
        kx[k * T + t] = px[t];
        ky[k * T + t] = py[t];
      }
    for (int64_t n = 0; n < N; ++n) {
      if (!p.mask[s * N + n]) continue;
      const int64_t sn = s * N + n;
      bool any = false;
      for (int64_t k = 0; k < K; ++k) {  // risk cutoff (information.risk_cutoff_mask), and p_k > 0
        const scalar_t pk = p.probs[sn * K + k];
        scalar_t peak = -std::numeric_limits<scalar_t>::infinity();
        const scalar_t* rk = w.risk.data() + (n * K + k) * T;
#pragma omp simd reduction(max : peak)
        for (int64_t t = 0; t < T; ++t) peak = rk[t] > peak ? rk[t] : peak;
        if (p.per_mode) peak = peak / std::max(pk, scalar_t(1e-12));
        const bool allowed = peak <= p.tau && pk > 0;
        w.gk[k] = allowed ? -p.a3 / scalar_t(K) : scalar_t(0);
        any = any || allowed;
      }
      if (!any) continue;  // every mode cut off: Info^i = 0, whatever the KL
      const scalar_t* mu = p.means + sn * K * T * 2;
      // behaviour.distance_feature; its derivative (1 - tanh^2(d / d_max)) (ego - mu) / d kept
      // per mode and step (planar x, y) for the gradient; one loop over the K T entries (the
      // plan's positions repeated per mode in kx, ky), so that it vectorises without a
      // remainder per mode
      const scalar_t inv_cap = scalar_t(1) / p.d_max;
      scalar_t* fx = w.ddx.data();
      scalar_t* fy = w.ddy.data();
      scalar_t* th_k = w.th_k.data();
#pragma omp simd
      for (int64_t e = 0; e < K * T; ++e) {
        const scalar_t dx = kx[e] - mu[e * 2], dy = ky[e] - mu[e * 2 + 1];
        const scalar_t d = std::sqrt(dx * dx + dy * dy + scalar_t(1e-12)), th = torchprobe_native::fast_tanh(d * inv_cap);
        th_k[e] = th;
        const scalar_t c = (scalar_t(1) - th * th) / d;
        fx[e] = c * dx;
        fy[e] = c * dy;
      }
      for (int64_t k = 0; k < K; ++k) {
        scalar_t acc = 0;
        for (int64_t t = 0; t < T; ++t) acc += th_k[k * T + t];
        w.dist[k] = p.d_max * acc;
      }
      // the KL and its gradient together where K allows, else the two steps (log-domain q)
      const bool fused = torchprobe_native::kl_agent_fused_any<scalar_t>(
          K, w.dist.data(), p.logits + sn * K * M, p.phi + sn * M, p.weights + sn * M, p.Ssum + sn * K, p.Cbar[sn],
          w.gk.data(), M, w.kl.data(), w.gd.data(), w.pi.data());
      if (!fused) {
        torchprobe_native::kl_agent<scalar_t>(w.dist.data(), p.logits + sn * K * M, p.phi + sn * M,
                                              p.log_weights + sn * M, p.weights + sn * M, p.Ssum + sn * K, p.Cbar[sn],
                                              K, M, w.kl.data(), w.pi.data(), w.qq.data(), w.scratch.data());
        torchprobe_native::kl_agent_backward<scalar_t>(w.gk.data(), w.pi.data(), w.qq.data(), p.phi + sn * M,
                                                       p.weights + sn * M, p.Cbar[sn], K, M, w.gd.data(),
                                                       w.scratch.data());
      }
      for (int64_t k = 0; k < K; ++k) {
        f += w.gk[k] * w.kl[k];
        w.info[n] += w.gk[k] != 0 ? w.kl[k] / scalar_t(K) : scalar_t(0);
      }
      w.terms[2] -= w.info[n];
      for (int64_t k = 0; k < K; ++k) {
        const scalar_t gdk = w.gd[k];
        if (gdk == 0) continue;
        const scalar_t* fx = w.ddx.data() + k * T;
        const scalar_t* fy = w.ddy.data() + k * T;
#pragma omp simd
        for (int64_t t = 0; t < T; ++t) {
          gx[t] += gdk * fx[t];
          gy[t] += gdk * fy[t];
        }
      }
    }
    for (int64_t t = 0; t < T; ++t) {
      w.G[t * 4] += gx[t];
      w.G[t * 4 + 1] += gy[t];
    }
  }
  if (p.middle != nullptr) {  // the safety layer's footprint term (costs/footprint.py)
    std::fill(w.gfoot.begin(), w.gfoot.end(), scalar_t(0));
    const int64_t St = static_cast<int64_t>(p.steps.size());
    const FootConsts<scalar_t>& k = p.foot;
    const scalar_t cost = torchprobe_native::footprint_row<scalar_t>(
        x + 4, p.middle + s * NKT, p.tangent + s * NKT, p.plane, p.screen2 + s * NKT, p.extra + s * NKT,
        p.guarded + s * N * K, St ? p.at + s * N * K * St * 2 : nullptr,
        St ? p.velocity + s * N * K * St * 2 : nullptr, p.offsets, p.steps, N, K, T, p.C, k, w.gfoot.data(), cs + 2);
    f += p.w_foot * cost;
    w.terms[3] = cost;
    for (int64_t i = 0; i < T * 4; ++i) w.G[i] += p.w_foot * w.gfoot[i];
  }
  if (p.c_centres != nullptr) w.terms[4] = chance_term(p, s, x, cs, w);
  f += w.terms[4];
  // the rollout's adjoint: lam = dF/d state_t, from t = T down to 1; the controls' gradient on the way
  scalar_t lx = 0, ly = 0, lth = 0, lv = 0;
  for (int64_t t = T - 1; t >= 0; --t) {
    // lam holds dF/d state_{t+1}; add state_{t+1}'s own gradient
    lx += w.G[t * 4];
    ly += w.G[t * 4 + 1];
    lth += w.G[t * 4 + 2];
    lv += w.G[t * 4 + 3];
    const scalar_t* a = x + t * 4;
    // gw: dF/d (the yaw rate applied at t)
    const scalar_t ga = w.clamp[t] ? scalar_t(0) : dt * lv, gw = dt * lth + w.Gu[t * 2 + 1];
    const scalar_t c = cs[t * 2], sn = cs[t * 2 + 1];
    // dF/d state_t through state_{t+1} = step(state_t, u_t), the yaw authority's s(v_t) included
    const scalar_t nth = lth + lx * (-dt * a[3] * sn) + ly * (dt * a[3] * c);
    const scalar_t nv =
        (w.clamp[t] ? scalar_t(0) : lv) + lx * dt * c + ly * dt * sn + gw * w.u[t * 2 + 1] * w.dauth[t];
    lth = nth;
    lv = nv;
    const scalar_t tz0 = w.tz[t * 2], tz1 = w.tz[t * 2 + 1];
    gz[t * 2] = (ga + w.Gu[t * 2]) * p.half[0] * (scalar_t(1) - tz0 * tz0);
    gz[t * 2 + 1] = gw * w.auth[t] * p.half[1] * (scalar_t(1) - tz1 * tz1);
  }
  return f;
}

// What the planner reads of each row's best iterate besides its controls and objective:
// states (R, T+1, 4), the unweighted terms (R, 5), risk (R, N, K, T), Info^i (R, N), the
// largest chance-constraint violation (R,).
template <typename scalar_t>
struct BestValues {
  scalar_t *states, *terms, *risk, *info, *violation;
  // NaN until the row has a finite evaluation
  void clear(const Problem<scalar_t>& p, int64_t row) const {
    const scalar_t nan = std::numeric_limits<scalar_t>::quiet_NaN();
    std::fill(states + row * (p.T + 1) * 4, states + (row + 1) * (p.T + 1) * 4, nan);
    std::fill(terms + row * 5, terms + (row + 1) * 5, nan);
    std::fill(risk + row * p.N * p.K * p.T, risk + (row + 1) * p.N * p.K * p.T, nan);
    std::fill(info + row * p.N, info + (row + 1) * p.N, nan);
    violation[row] = nan;
  }
  void keep(const Problem<scalar_t>& p, int64_t row, const Work<scalar_t>& w) const {
    std::copy(w.x.begin(), w.x.end(), states + row * (p.T + 1) * 4);
    std::copy(w.terms, w.terms + 5, terms + row * 5);
    std::copy(w.risk.begin(), w.risk.end(), risk + row * p.N * p.K * p.T);
    std::copy(w.info.begin(), w.info.end(), info + row * p.N);
    violation[row] = w.violation;
  }
  // without the soft barrier and the information term the evaluations skip the risk:
  // the kept plan's, once (mode_risk along it, or along the reference)
  void risk_of_kept(const Problem<scalar_t>& p, int64_t row, Work<scalar_t>& w) const {
    if (p.a2 != 0 || p.a3 != 0) return;
    const scalar_t* xs = states + row * (p.T + 1) * 4;
    if (!std::isfinite(xs[4])) return;  // no finite evaluation: stays NaN
    row_setup(p, row, w);
    row_soft_barrier(p, row, xs + 4, w, risk + row * p.N * p.K * p.T);
  }
};

template <typename scalar_t>
void solve_rows(const Problem<scalar_t>& p, scalar_t* best_u, scalar_t* best_f, int64_t* iters, bool* converged,
                scalar_t* history, const BestValues<scalar_t>& kept) {
  const int64_t T = p.T, I = p.iterations, n = T * 2;
  at::parallel_for(0, p.R, 1, [&](int64_t r0, int64_t r1) {
    Work<scalar_t> w(p);
    std::vector<scalar_t> z(n), m(n), v(n), g(n);
    for (int64_t row = r0; row < r1; ++row) {
      std::copy(p.z0 + row * n, p.z0 + (row + 1) * n, z.begin());
      std::fill(m.begin(), m.end(), scalar_t(0));
      std::fill(v.begin(), v.end(), scalar_t(0));
      scalar_t* bu = best_u + row * n;
      std::copy(p.u0 + row * n, p.u0 + (row + 1) * n, bu);
      kept.clear(p, row);
      std::fill(w.lam.begin(), w.lam.end(), scalar_t(0));
      scalar_t best = std::numeric_limits<scalar_t>::infinity(), prev = best;
      int64_t stall = 0, count = 0;
      bool active = true, finite = true;
      for (int64_t it = 0; it < I; ++it) {
        if (active) {
          const scalar_t f = evaluate(p, row, z.data(), g.data(), w);
          finite = std::isfinite(f);
          for (int64_t i = 0; i < n && finite; ++i) finite = std::isfinite(g[i]);
          if (finite && f < best) {
            best = f;
            for (int64_t i = 0; i < n; ++i) bu[i] = w.u[i];
            kept.keep(p, row, w);
          }
          const scalar_t rel = (prev - f) / std::max(std::abs(prev), scalar_t(1));
          stall = std::abs(rel) < p.tol ? stall + 1 : 0;  // NaN (the first iteration) is no stall
          prev = f;
          ++count;
          active = stall < p.patience && finite;
          if (active) {  // Adam with bias correction (adam.py _adam_update)
            const scalar_t step = static_cast<scalar_t>(it + 1);
            const scalar_t c1 = scalar_t(1) - std::pow(p.beta1, step);
            const scalar_t c2 = scalar_t(1) - std::pow(p.beta2, step);
            for (int64_t i = 0; i < n; ++i) {
              m[i] = p.beta1 * m[i] + p.keep1 * g[i];
              v[i] = p.beta2 * v[i] + p.keep2 * g[i] * g[i];
              z[i] -= p.lr * (m[i] / c1) / (std::sqrt(v[i] / c2) + scalar_t(kEps));
            }
          }
        }
        history[it * p.R + row] = best;
        if (active && p.c_centres != nullptr && (it + 1) % p.c_every == 0) {
          // lam <- max(0, lam - rho g) at this iteration's plan; the objective changed, so the
          // best iterate and the stall test start over under it
          for (size_t i = 0; i < w.lam.size(); ++i) w.lam[i] = std::max(w.lam[i] - p.c_rho * w.g[i], scalar_t(0));
          best = std::numeric_limits<scalar_t>::infinity();
          prev = best;
          stall = 0;
        }
      }
      // the last update was never scored; nor, where its gradient was not finite, the last iterate
      if (active || !finite) {
        const scalar_t f = evaluate(p, row, z.data(), g.data(), w);
        if (std::isfinite(f) && f < best) {
          best = f;
          for (int64_t i = 0; i < n; ++i) bu[i] = w.u[i];
          kept.keep(p, row, w);
        }
      }
      kept.risk_of_kept(p, row, w);
      best_f[row] = best;
      iters[row] = count;
      converged[row] = stall >= p.patience;
    }
  });
}

// The operators' inputs, checked and converted to one dtype, contiguous.
struct Inputs {
  at::Tensor st, z, u, ref, mu, P, b2, pr, msk, lg, ph, lw, wts, Sk, Cb, md, tg, sc, ex, gd, off, a, v, cc, cx, cv, co;
  int64_t R = 0, S = 0, per = 1, N = 0, K = 0, T = 0, M = 0, C = 0, first_free = 0;
  std::vector<int64_t> steps, ints;
  std::vector<double> fc, consts, chance;
  bool info = false, foot = false;
};

Inputs prepare(const at::Tensor& state0, const at::Tensor& z0, const at::Tensor& u0, const at::Tensor& reference,
               int64_t per, const at::Tensor& means, const at::Tensor& prec, const at::Tensor& bures2,
               const at::Tensor& probs, const at::Tensor& mask, const c10::optional<at::Tensor>& logits,
               const c10::optional<at::Tensor>& phi, const c10::optional<at::Tensor>& log_weights,
               const c10::optional<at::Tensor>& Ssum, const c10::optional<at::Tensor>& Cbar,
               const c10::optional<at::Tensor>& middle, const c10::optional<at::Tensor>& tangent,
               const c10::optional<at::Tensor>& screen2, const c10::optional<at::Tensor>& extra,
               const c10::optional<at::Tensor>& guarded, const c10::optional<at::Tensor>& at_,
               const c10::optional<at::Tensor>& velocity, const c10::optional<at::Tensor>& offsets,
               at::IntArrayRef steps, at::ArrayRef<double> foot_consts, int64_t first_free,
               at::ArrayRef<double> consts, at::IntArrayRef ints, const c10::optional<at::Tensor>& chance_centres,
               const c10::optional<at::Tensor>& chance_extra, const c10::optional<at::Tensor>& chance_cov,
               const c10::optional<at::Tensor>& chance_offsets, at::ArrayRef<double> chance_consts) {
  Inputs in;
  TORCH_CHECK(state0.device().is_cpu(), "adam_solve: the native solve runs on the CPU, got ", state0.device());
  TORCH_CHECK(z0.dim() == 3 && z0.size(2) == 2, "adam_solve: z0 must be (R, T, 2), got ", z0.sizes());
  const int64_t R = z0.size(0), T = z0.size(1);
  TORCH_CHECK(per >= 1 && R % per == 0, "adam_solve: rows ", R, " are not a multiple of rows per scene ", per);
  const int64_t S = R / per;
  TORCH_CHECK(state0.sizes() == at::IntArrayRef({R, 4}) && u0.sizes() == z0.sizes() &&
                  reference.sizes() == at::IntArrayRef({R, T + 1, 4}),
              "adam_solve: state0 (R, 4), u0 (R, T, 2), reference (R, T+1, 4) expected");
  TORCH_CHECK(means.dim() == 5 && means.size(0) == S && means.size(3) == T && means.size(4) == 2,
              "adam_solve: means must be (S, N, K, T, 2), got ", means.sizes());
  const int64_t N = means.size(1), K = means.size(2);
  TORCH_CHECK(prec.numel() == S * N * K * T * 4 && bures2.numel() == S * N * K * T && probs.numel() == S * N * K &&
                  mask.numel() == S * N,
              "adam_solve: prec (S, N, K, T, 2, 2), bures2 (S, N, K, T), probs (S, N, K), mask (S, N) expected");
  TORCH_CHECK(consts.size() == 25 && ints.size() == 5, "adam_solve: expected 25 constants and 5 integers");
  const auto dt = z0.scalar_type();
  auto c = [&](const at::Tensor& x) { return x.to(dt).contiguous(); };
  auto oc = [&](const c10::optional<at::Tensor>& x) {
    return x.has_value() && x->defined() ? c(*x) : at::Tensor();
  };
  in.R = R; in.S = S; in.per = per; in.N = N; in.K = K; in.T = T;
  in.st = c(state0); in.z = c(z0); in.u = c(u0); in.ref = c(reference); in.mu = c(means); in.P = c(prec);
  in.b2 = c(bures2); in.pr = c(probs);
  in.msk = mask.to(at::kBool).contiguous();
  in.lg = oc(logits); in.ph = oc(phi); in.lw = oc(log_weights); in.Sk = oc(Ssum); in.Cb = oc(Cbar);
  in.info = in.lg.defined();
  if (in.info) {
    const int64_t M = in.lg.size(-1);
    in.M = M;
    TORCH_CHECK(in.lg.numel() == S * N * K * M && in.ph.numel() == S * N * M && in.lw.numel() == S * N * M &&
                    in.Sk.numel() == S * N * K && in.Cb.numel() == S * N,
                "adam_solve: logits (S, N, K, M), phi and log_weights (S, N, M), Ssum (S, N, K), Cbar (S, N) expected");
    // the particles padded to whole blocks of kl_agent_fused with weightless ones (log-weight
    // -inf, weight, phi and logits 0): every sum over the particles is the same, and their
    // loops run in whole vectors, without a scalar remainder
    constexpr int64_t block = torchprobe_native::kParticleBlock;
    const int64_t Mp = (M + block - 1) / block * block;
    if (Mp != M) {
      in.lg = at::constant_pad_nd(in.lg.reshape({S * N * K, M}), {0, Mp - M}, 0.0).contiguous();
      in.ph = at::constant_pad_nd(in.ph.reshape({S * N, M}), {0, Mp - M}, 0.0).contiguous();
      in.lw = at::constant_pad_nd(in.lw.reshape({S * N, M}), {0, Mp - M}, -std::numeric_limits<double>::infinity())
                  .contiguous();
      in.M = Mp;
    }
    in.wts = in.lw.exp().contiguous();  // the particles' weights, once per solve
  }
  in.md = oc(middle); in.tg = oc(tangent); in.sc = oc(screen2); in.ex = oc(extra); in.gd = oc(guarded);
  in.off = oc(offsets);
  in.foot = in.md.defined();
  in.steps.assign(steps.begin(), steps.end());
  const int64_t St = static_cast<int64_t>(in.steps.size());
  if (in.foot) {
    TORCH_CHECK(in.md.numel() == 2 * S * N * K * T && in.tg.numel() == in.md.numel() &&
                    in.sc.numel() == S * N * K * T && in.ex.numel() == in.sc.numel() && in.gd.numel() == S * N * K &&
                    foot_consts.size() == 8 && in.off.defined(),
                "adam_solve: middle, tangent (2, S, N, K, T), screen2, extra (S, N, K, T), guarded (S, N, K), offsets "
                "and 8 footprint constants expected");
    in.C = in.off.size(0);
    if (St) {
      in.a = c(at_->narrow(3, 0, St));
      in.v = c(velocity->narrow(3, 0, St));
    }
  } else {
    in.steps.clear();
  }
  in.cc = oc(chance_centres); in.cx = oc(chance_extra); in.cv = oc(chance_cov); in.co = oc(chance_offsets);
  if (in.cc.defined()) {
    TORCH_CHECK(in.cc.dim() == 6 && in.cc.size(0) == S && in.cc.size(1) == N && in.cc.size(2) == K &&
                    in.cc.size(4) == 2 && in.cc.size(5) == T && in.cx.numel() == S * N * K * T &&
                    in.cv.numel() == 3 * S * N * K * T && in.co.defined() && in.co.numel() == in.cc.size(3) &&
                    chance_consts.size() == 4 && chance_consts[3] >= 1,
                "adam_solve: chance centres (S, N, K, Cc, 2, T), extra (S, N, K, T), cov (3, S, N, K, T), "
                "offsets (Cc) and 4 chance constants (z, r_safe, rho, every) expected");
    in.chance.assign(chance_consts.begin(), chance_consts.end());
  }
  in.fc.assign(foot_consts.begin(), foot_consts.end());
  if (in.fc.size() < 8) in.fc.resize(8, 1.0);
  in.first_free = first_free;
  in.consts.assign(consts.begin(), consts.end());
  in.ints.assign(ints.begin(), ints.end());
  return in;
}

template <typename scalar_t>
Problem<scalar_t> problem(const Inputs& in) {
  Problem<scalar_t> p;
  p.R = in.R; p.S = in.S; p.per = in.per; p.N = in.N; p.K = in.K; p.T = in.T; p.M = in.M; p.C = in.C;
  p.iterations = in.ints[0]; p.patience = in.ints[1];
  p.reference_frame = in.ints[2] != 0; p.risk_on_reference = in.ints[3] != 0; p.per_mode = in.ints[4] != 0;
  auto ptr = [](const at::Tensor& t) { return t.defined() ? t.data_ptr<scalar_t>() : nullptr; };
  p.state0 = ptr(in.st); p.z0 = ptr(in.z); p.u0 = ptr(in.u); p.reference = ptr(in.ref);
  p.means = ptr(in.mu); p.prec = ptr(in.P); p.bures2 = ptr(in.b2); p.probs = ptr(in.pr);
  p.mask = in.msk.data_ptr<bool>();
  p.logits = ptr(in.lg); p.phi = ptr(in.ph); p.log_weights = ptr(in.lw); p.weights = ptr(in.wts);
  p.Ssum = ptr(in.Sk); p.Cbar = ptr(in.Cb);
  p.middle = ptr(in.md); p.tangent = ptr(in.tg); p.screen2 = ptr(in.sc); p.extra = ptr(in.ex);
  p.guarded = ptr(in.gd); p.offsets = ptr(in.off); p.at = ptr(in.a); p.velocity = ptr(in.v);
  p.steps = in.steps;
  p.plane = in.S * in.N * in.K * in.T;
  p.c_centres = ptr(in.cc); p.c_extra = ptr(in.cx); p.c_cov = ptr(in.cv); p.c_offsets = ptr(in.co);
  p.c_circles = in.cc.defined() ? in.cc.size(3) : 0;
  p.c_z = in.chance.empty() ? 0 : in.chance[0];
  p.c_r_safe = in.chance.empty() ? 0 : in.chance[1];
  p.c_rho = in.chance.empty() ? 1 : in.chance[2];
  p.c_every = in.chance.empty() ? 1 : static_cast<int64_t>(in.chance[3]);
  p.foot = FootConsts<scalar_t>(in.fc, in.first_free);
  // consts: dt, a1, a2, a3, risk alpha, L, beta, d_max, tau, lr, tol, footprint weight, the controls'
  // centres (2) and half-widths (2), Q's diagonal (4), R's (2), the turn speed, Adam's beta1 and beta2
  const std::vector<double>& cs = in.consts;
  p.dt = cs[0]; p.a1 = cs[1]; p.a2 = cs[2]; p.a3 = cs[3]; p.risk_alpha = cs[4]; p.L = cs[5]; p.beta = cs[6];
  p.d_max = cs[7]; p.tau = cs[8]; p.lr = cs[9]; p.tol = cs[10]; p.w_foot = p.middle ? cs[11] : 0.0;
  for (int j = 0; j < 2; ++j) {
    p.centre[j] = cs[12 + j];
    p.half[j] = cs[14 + j];
    p.r[j] = cs[20 + j];
  }
  for (int j = 0; j < 4; ++j) p.q[j] = cs[16 + j];
  p.turn_speed = cs[22];
  p.beta1 = cs[23];
  p.beta2 = cs[24];
  p.keep1 = 1.0 - cs[23];
  p.keep2 = 1.0 - cs[24];
  return p;
}

#define TORCHPROBE_SOLVE_ARGS                                                                                       \
  const at::Tensor &state0, const at::Tensor &z0, const at::Tensor &u0, const at::Tensor &reference, int64_t per, \
      const at::Tensor &means, const at::Tensor &prec, const at::Tensor &bures2, const at::Tensor &probs,           \
      const at::Tensor &mask, const c10::optional<at::Tensor> &logits, const c10::optional<at::Tensor> &phi,        \
      const c10::optional<at::Tensor> &log_weights, const c10::optional<at::Tensor> &Ssum,                          \
      const c10::optional<at::Tensor> &Cbar, const c10::optional<at::Tensor> &middle,                               \
      const c10::optional<at::Tensor> &tangent, const c10::optional<at::Tensor> &screen2,                           \
      const c10::optional<at::Tensor> &extra, const c10::optional<at::Tensor> &guarded,                             \
      const c10::optional<at::Tensor> &at_, const c10::optional<at::Tensor> &velocity,                              \
      const c10::optional<at::Tensor> &offsets, at::IntArrayRef steps, at::ArrayRef<double> foot_consts,            \
      int64_t first_free, at::ArrayRef<double> consts, at::IntArrayRef ints,                                        \
      const c10::optional<at::Tensor> &chance_centres, const c10::optional<at::Tensor> &chance_extra,                \
      const c10::optional<at::Tensor> &chance_cov, const c10::optional<at::Tensor> &chance_offsets,                  \
      at::ArrayRef<double> chance_consts
#define TORCHPROBE_SOLVE_NAMES                                                                                 \
  state0, z0, u0, reference, per, means, prec, bures2, probs, mask, logits, phi, log_weights, Ssum, Cbar, middle, \
      tangent, screen2, extra, guarded, at_, velocity, offsets, steps, foot_consts, first_free, consts, ints,     \
      chance_centres, chance_extra, chance_cov, chance_offsets, chance_consts

std::vector<at::Tensor> adam_solve(TORCHPROBE_SOLVE_ARGS) {
  const Inputs in = prepare(TORCHPROBE_SOLVE_NAMES);
  const auto o = in.z.options();
  auto best_u = at::empty({in.R, in.T, 2}, o);
  auto best_f = at::empty({in.R}, o);
  auto iters = at::empty({in.R}, o.dtype(at::kLong));
  auto converged = at::empty({in.R}, o.dtype(at::kBool));
  auto history = at::empty({in.ints[0], in.R}, o);
  auto states = at::empty({in.R, in.T + 1, 4}, o);
  auto terms = at::empty({in.R, 5}, o);
  auto risk = at::empty({in.R, in.N, in.K, in.T}, o);
  auto info = at::empty({in.R, in.N}, o);
  auto violation = at::empty({in.R}, o);
  AT_DISPATCH_FLOATING_TYPES(in.z.scalar_type(), "adam_solve", [&] {
    const BestValues<scalar_t> kept{states.data_ptr<scalar_t>(), terms.data_ptr<scalar_t>(), risk.data_ptr<scalar_t>(),
                                    info.data_ptr<scalar_t>(), violation.data_ptr<scalar_t>()};
    solve_rows<scalar_t>(problem<scalar_t>(in), best_u.data_ptr<scalar_t>(), best_f.data_ptr<scalar_t>(),
                         iters.data_ptr<int64_t>(), converged.data_ptr<bool>(), history.data_ptr<scalar_t>(), kept);
  });
  return {best_u, best_f, iters, converged, history, states, terms, risk, info, violation};
}

// The objective (R,) at z0 and its gradient with respect to z0 (R, T, 2), row by row: what
// each Adam iteration of adam_solve evaluates (u0 and the Adam settings are not read).
std::vector<at::Tensor> adam_objective(TORCHPROBE_SOLVE_ARGS) {
  const Inputs in = prepare(TORCHPROBE_SOLVE_NAMES);
  auto f = at::empty({in.R}, in.z.options());
  auto grad = at::empty({in.R, in.T, 2}, in.z.options());
  AT_DISPATCH_FLOATING_TYPES(in.z.scalar_type(), "adam_objective", [&] {
    const Problem<scalar_t> p = problem<scalar_t>(in);
    scalar_t* fp = f.data_ptr<scalar_t>();
    scalar_t* gp = grad.data_ptr<scalar_t>();
    at::parallel_for(0, p.R, 1, [&](int64_t r0, int64_t r1) {
      Work<scalar_t> w(p);
      for (int64_t row = r0; row < r1; ++row) fp[row] = evaluate(p, row, p.z0 + row * p.T * 2, gp + row * p.T * 2, w);
    });
  });
  return {f, grad};
}

}  // namespace

// How many threads at::parallel_for runs `rows` one-row chunks on, as the solve splits its
// rows: torch's thread count where the library was built with OpenMP, 1 where the loop
// was compiled serial (what tests/test_native_solve.py guards against).
int64_t parallel_threads(int64_t rows) {
  std::vector<char> seen(static_cast<size_t>(std::max<int64_t>(at::get_num_threads(), 1)), 0);
  at::parallel_for(0, rows, 1, [&](int64_t r0, int64_t r1) {
    const int64_t t = at::get_thread_num();
    if (r1 > r0 && t >= 0 && t < static_cast<int64_t>(seen.size())) seen[t] = 1;
  });
  return std::count(seen.begin(), seen.end(), 1);
}

// torch.ops.torchprobe.adam_solve: best controls (R, T, 2), best objective (R,), iterations (R,),
// converged (R,), history (iterations, R), and at the best iterate the states (R, T+1, 4), the
// unweighted terms (R, 5: utility, safety, information, footprint, chance), risk (R, N, K, T),
// Info^i (R, N) and the largest chance-constraint violation (R,); NaN for a row without a
// finite evaluation. Registered for the CPU only; a CUDA kernel would
// register under the same schema.
TORCH_LIBRARY_FRAGMENT(torchprobe, m) {
  m.def("adam_solve(Tensor state0, Tensor z0, Tensor u0, Tensor reference, int per, Tensor means, Tensor prec, "
        "Tensor bures2, Tensor probs, Tensor mask, Tensor? logits, Tensor? phi, Tensor? log_weights, Tensor? Ssum, "
        "Tensor? Cbar, Tensor? middle, Tensor? tangent, Tensor? screen2, Tensor? extra, Tensor? guarded, "
        "Tensor? at, Tensor? velocity, Tensor? offsets, int[] steps, float[] foot_consts, int first_free, "
        "float[] consts, int[] ints, Tensor? chance_centres, Tensor? chance_extra, Tensor? chance_cov, "
        "Tensor? chance_offsets, float[] chance_consts) -> Tensor[]");
  m.def("adam_objective(Tensor state0, Tensor z0, Tensor u0, Tensor reference, int per, Tensor means, Tensor prec, "
        "Tensor bures2, Tensor probs, Tensor mask, Tensor? logits, Tensor? phi, Tensor? log_weights, Tensor? Ssum, "
        "Tensor? Cbar, Tensor? middle, Tensor? tangent, Tensor? screen2, Tensor? extra, Tensor? guarded, "
        "Tensor? at, Tensor? velocity, Tensor? offsets, int[] steps, float[] foot_consts, int first_free, "
        "float[] consts, int[] ints, Tensor? chance_centres, Tensor? chance_extra, Tensor? chance_cov, "
        "Tensor? chance_offsets, float[] chance_consts) -> Tensor[]");
  m.def("parallel_threads(int rows) -> int", &parallel_threads);
}

TORCH_LIBRARY_IMPL(torchprobe, CPU, m) {
  m.impl("adam_solve", &adam_solve);
  m.impl("adam_objective", &adam_objective);
}
