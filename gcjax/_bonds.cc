// gcjax's compiled bond kernel: an XLA FFI custom call, built at first use by gcjax/_kernel.py.
//
// Pass 1, over the bonds: overlap delta = -gap0 - (2 d0.du + du.du) / (|d0| + |d|), d = d0 + u_j - u_i, the
// contact force F(delta) and the push F n, n = d / |d|. Pass 2, over the particles: the sum of the pushes
// through the (N, Z) slot table (+ at j, - at i), in the table's order. The same arithmetic as
// gcjax._rollout._bond_kinematics, gcjax._contact (hertz_force, _exact_force) and gcjax._rollout._bond_sum,
// so the two paths agree to round-off (tests/test_kernel.py). The caller and one task on XLA's intra-op
// thread pool share each pass in chunks (in_chunks). Within a chunk the geometry and the law's elastic branches
// are straight-line loops that g++ vectorises (built with -fno-math-errno -fno-trapping-math, which change no
// value, and -ffp-contract=off: no fused multiply-adds). Also here: the kinematics pass (overlaps and overlap
// rates at a step's start), the history pass, the push pass (forces given by a law in JAX), the reverse passes
// of the bond and kinematics passes, a collinear chain's whole RK4 step and the bond table's (with the exact
// plastic law, each with its history grown in the first stage: ChainHistoryGrowth, HistoryGrowth).
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <numeric>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kSplitAbove = 2048;  // passes shorter than this run on the caller's thread alone
// The history's reverse pass, ~100 ns a bond, splits from 512 bonds: the bench's 3D gradient (1320 bonds) 188-200 ->
// 79-102 us a call (with the shared logarithms; 141-162 with those alone). Its forward pass, ~10-20 ns a bond, does
// not gain from the split at 280-540 bonds (the 100-sphere crystals: 5-11 -> 10-23 us, waiting on a late thread).
constexpr int64_t kSplitHistoryVjpAbove = 512;
constexpr int64_t kChunk = 256;

template <typename T>
inline T pow15(T x) {  // x^(3/2) for x > 0, else 0 (gcjax._contact._pow15), branch-free
  const T positive = x > T(0) ? x : T(0);
  return positive * std::sqrt(positive);
}

// Hertz: F = k_H delta^(3/2) (gcjax._contact.hertz_force).
template <typename T>
struct Hertz {
  const T* hertz;
  T operator()(int64_t e, T delta) const { return hertz[e] * pow15(delta); }
  void forces(int64_t begin, int64_t m, const T* delta, T* out) const {
    for (int64_t k = 0; k < m; ++k) out[k] = hertz[begin + k] * pow15(delta[k]);
  }
};

// The virgin loading curve of bond e (gcjax._contact.loading_force, exact): 0 for delta <= 0, Hertz below delta_y,
// the transition delta (alpha + beta ln delta) below delta_p, else the linear branch pi c1 sigma_y (2 r* delta + c2).
// ``Law`` holds the per-bond parameter arrays (the first eight fields of Plastic and of Law, below). ``log_delta``
// (where given) gets ln delta where the transition branch took it, else is left as it is.
template <typename T, typename Law>
inline T virgin_loading(const Law& law, int64_t e, T delta, T* log_delta = nullptr) {
  if (!(delta > T(0))) return T(0);
  if (delta < law.delta_y[e]) return law.hertz[e] * pow15(delta);
  if (delta < law.delta_p[e]) {
    const T lg = std::log(delta);
    if (log_delta) *log_delta = lg;
    return delta * (law.alpha[e] + law.beta[e] * lg);
  }
  return law.linear_scale[e] * (law.two_radius[e] * delta + law.c2[e]);
}

// The exact elastic-plastic law with its history (gcjax._contact._exact_force): the unloading curve
// k_un (delta - delta_r)^(3/2) below delta_max, else the virgin loading curve.
template <typename T>
struct Plastic {
  const T *hertz, *delta_y, *delta_p, *alpha, *beta, *linear_scale, *two_radius, *c2, *delta_max, *k_un, *delta_r;
  T operator()(int64_t e, T delta) const {
    if (delta > T(0) && delta < delta_max[e]) return k_un[e] * pow15(delta - delta_r[e]);
    return virgin_loading(*this, e, delta);
  }
  // the elastic branches (Hertz below delta_y, the unloading curve below delta_max) branch-free for every bond,
  // then the logarithmic or linear branch only for the bonds loading beyond first yield
  void forces(int64_t begin, int64_t m, const T* delta, T* out) const {
    int64_t yielding = 0;
    for (int64_t k = 0; k < m; ++k) {
      const int64_t e = begin + k;
      const T x = delta[k], peak = delta_max[e], unloading_stiffness = k_un[e], virgin = hertz[e], rest = delta_r[e];
      const bool unloading = x < peak;
      const T elastic = (unloading ? unloading_stiffness : virgin) * pow15(unloading ? x - rest : x);
      out[k] = x > T(0) ? elastic : T(0);
      yielding += beyond_yield(e, x);
    }
    if (yielding)  // until 2026-12-25 every bond of the chunk again: the 100-sphere steps 2-4 % longer
      for (int64_t k = 0; k < m; ++k)
        if (beyond_yield(begin + k, delta[k])) out[k] = virgin_loading(*this, begin + k, delta[k]);
  }
  bool beyond_yield(int64_t e, T x) const {  // loading (not unloading) beyond first yield
    return (x > T(0)) & !(x < delta_max[e]) & !(x < delta_y[e]);
  }
};

// The C1 cubic blend of gcjax._contact._switch, below + s (above - below) with s = t^2 (3 - 2t),
// t = clip((x - (at - h)) / 2h, 0, 1), h = c at (c = w / 2): s and its derivatives in x and in the switch point at.
template <typename T>
struct Blend {
  T s, ds_dx, ds_dat;
};

template <typename T>
inline Blend<T> blend(T x, T at, T c) {
  const T half = c * at;
  const bool wide = half > T(0);
  const T width = wide ? T(2) * half : T(1);
  const T r = (x - (at - half)) / width;
  const T t = std::min(std::max(r, T(0)), T(1));
  const T ds_dr = (r > T(0) && r < T(1)) ? T(6) * t * (T(1) - t) : T(0);  // clip's derivative: 1 strictly inside
  return {t * t * (T(3) - T(2) * t), ds_dr / width, ds_dr * (-(T(1) - c) - (wide ? T(2) * c * r : T(0))) / width};
}

// The smoothed elastic-plastic law (gcjax._contact.contact_force with smoothing w > 0, the same arithmetic): the
// loading curve's branches blended over delta_y (1 -/+ w/2) and delta_p (1 -/+ w/2), the unloading curve
// k_un (delta - delta_r)^(3/2) blended into it over max(delta_max, floor delta_y) (1 -/+ w/2); 0 for delta <= 0. The
// logarithm of the transition branch only where its blend weight is not 0. ``vjp``: the reverse derivative in
// every operand for the cotangent g of the force (the same operands, in order, as the exact law's).
// The smoothed virgin loading curve at bond e (gcjax._contact.loading_force with smoothing w = 2c > 0, delta > 0): its
// branches blended over delta_y (1 -/+ c) and delta_p (1 -/+ c), the logarithm only where the first blend's weight
// is not 0. ``P`` holds the per-bond arrays hertz, delta_y, delta_p, alpha, beta, linear_scale, two_radius, c2.
template <typename T>
struct Loading {  // the curve's intermediate values at one bond
  T hz, ts, lg, tr, lin, f1, load;
  Blend<T> b1, b2;
  bool blended;  // whether the transition branch's blend weight is not 0 (lg = ln ts taken), else lg = 0
};

template <typename T, typename P>
inline Loading<T> smoothed_loading(const P& p, int64_t e, T delta, T c) {
  Loading<T> q;
  const T dy = p.delta_y[e];
  q.hz = p.hertz[e] * pow15(delta);
  q.ts = delta > T(0.5) * dy ? delta : dy;
  q.b1 = blend(delta, dy, c);
  q.blended = q.b1.s != T(0) || q.b1.ds_dx != T(0);
  q.lg = q.blended ? std::log(q.ts) : T(0);
  q.tr = q.blended ? q.ts * (p.alpha[e] + p.beta[e] * q.lg) : T(0);
  q.lin = p.linear_scale[e] * (p.two_radius[e] * delta + p.c2[e]);
  q.f1 = q.hz + q.b1.s * (q.tr - q.hz);
  q.b2 = blend(delta, p.delta_p[e], c);
  q.load = q.f1 + q.b2.s * (q.lin - q.f1);
  return q;
}

// The cotangents of the smoothed loading curve's operands for the cotangent g of its value q.load, added to g_delta
// and to the entries 0-7 of ``g`` (hertz, delta_y, delta_p, alpha, beta, linear_scale, two_radius, c2).
template <typename T, typename P>
inline void smoothed_loading_vjp(const P& p, int64_t e, T delta, const Loading<T>& q, T g_load, T& g_delta, T* g) {
  // load = f1 + s2 (lin - f1), s2 at delta_p; lin = linear_scale (two_radius delta + c2)
  const T g_f1 = g_load * (T(1) - q.b2.s), g_lin = g_load * q.b2.s, g2 = g_load * (q.lin - q.f1);
  g_delta += g2 * q.b2.ds_dx + g_lin * p.linear_scale[e] * p.two_radius[e];
  g[2] += g2 * q.b2.ds_dat;
  g[5] += g_lin * (p.two_radius[e] * delta + p.c2[e]);
  g[6] += g_lin * p.linear_scale[e] * delta;
  g[7] += g_lin * p.linear_scale[e];
  // f1 = hz + s1 (tr - hz), s1 at delta_y; hz = hertz delta^(3/2); tr = ts (alpha + beta ln ts)
  const T g_hz = g_f1 * (T(1) - q.b1.s), g_tr = g_f1 * q.b1.s, g1 = g_f1 * (q.tr - q.hz);
  g_delta += g1 * q.b1.ds_dx + g_hz * p.hertz[e] * T(1.5) * std::sqrt(delta);
  g[1] += g1 * q.b1.ds_dat;
  g[0] += g_hz * pow15(delta);
  g[3] += g_tr * q.ts;
  g[4] += g_tr * q.ts * q.lg;
  const T g_ts = g_tr * (p.alpha[e] + p.beta[e] * q.lg + p.beta[e]);
  if (delta > T(0.5) * p.delta_y[e])
    g_delta += g_ts;
  else
    g[1] += g_ts;
}

// The smoothed elastic-plastic law (gcjax._contact.contact_force with smoothing w > 0, the same arithmetic): the
// smoothed loading curve, the unloading curve k_un (delta - delta_r)^(3/2) blended into it over
// max(delta_max, floor delta_y) (1 -/+ w/2); 0 for delta <= 0. ``vjp``: the reverse derivative in every operand for
// the cotangent g of the force (the same operands, in order, as the exact law's).
template <typename T>
struct Smoothed {
  const T *hertz, *delta_y, *delta_p, *alpha, *beta, *linear_scale, *two_radius, *c2, *delta_max, *k_un, *delta_r;
  T c, floor;  // half the relative blend width, and the switch floor (gcjax._contact.SWITCH_FLOOR)

  struct Terms {  // the law's intermediate values at one bond
    Loading<T> loading;
    T xu, un, at;
    Blend<T> b3;
  };
  Terms terms(int64_t e, T delta) const {
    Terms q;
    q.loading = smoothed_loading(*this, e, delta, c);
    q.xu = delta - delta_r[e];
    q.un = k_un[e] * pow15(q.xu);
    const T lowest = floor * delta_y[e];
    q.at = delta_max[e] > lowest ? delta_max[e] : lowest;
    q.b3 = blend(delta, q.at, c);
    return q;
  }
  T operator()(int64_t e, T delta) const {
    if (!(delta > T(0))) return T(0);
    const Terms q = terms(e, delta);
    return q.un + q.b3.s * (q.loading.load - q.un);
  }
  // The reverse pass over the bonds begin..begin + m (m <= kChunk) at overlaps delta[k] for cotangents g[k] of the
  // forces, into lanes[0][k] the force, lanes[1][k] the cotangent of delta and lanes[2 + o][k] that of operand o
  // (hertz, ..., delta_r); 0 where delta <= 0. Bond by bond the arithmetic of terms() and of
  // smoothed_loading_vjp() (the same sums in the same order), in one straight-line loop g++ vectorises (the
  // logarithms first, in a loop of their own, each only where the first blend's weight is not 0): until 2026-12-25
  // a scalar loop, 35-50 us a stage for 1320 bonds where XLA's vectorised reverse derivative took ~22 (session 24).
  static constexpr int kOutputs = 13;
  void vjp_chunk(int64_t begin, int64_t m, const T* __restrict delta, const T* __restrict g,
                 T (&__restrict lanes)[kOutputs][kChunk]) const {
    alignas(64) T lg[kChunk], blended[kChunk];  // blended: 1 where the first blend's weight is not 0, else 0
    for (int64_t k = 0; k < m; ++k) {
      const Blend<T> b1 = blend(delta[k], delta_y[begin + k], c);
      blended[k] = b1.s + b1.ds_dx != T(0) ? T(1) : T(0);  // s != 0 or ds/dx != 0: both >= 0 (or NaN)
    }
    for (int64_t k = 0; k < m; ++k) {
      const T x = delta[k], dy = delta_y[begin + k];
      lg[k] = blended[k] != T(0) ? std::log(x > T(0.5) * dy ? x : dy) : T(0);
    }
    // the operands as local restrict pointers and ivdep (the lanes do not alias them): else g++ keeps the loop
    // scalar (its branches, and more alias checks than it versions a loop for)
    const T *__restrict hertz = this->hertz, *__restrict delta_y = this->delta_y, *__restrict delta_p = this->delta_p;
    const T *__restrict alpha = this->alpha, *__restrict beta = this->beta, *__restrict c2 = this->c2;
    const T *__restrict linear_scale = this->linear_scale, *__restrict two_radius = this->two_radius;
    const T *__restrict delta_max = this->delta_max, *__restrict k_un = this->k_un, *__restrict delta_r = this->delta_r;
    const T c = this->c, floor = this->floor;
#pragma GCC ivdep
    for (int64_t k = 0; k < m; ++k) {
      const int64_t e = begin + k;
      const T x = delta[k], dy = delta_y[e], gk = g[k];
      // the loading curve (smoothed_loading)
      const T hz = hertz[e] * pow15(x), ts = x > T(0.5) * dy ? x : dy;
      const Blend<T> b1 = blend(x, dy, c), b2 = blend(x, delta_p[e], c);
      const bool bl = blended[k] != T(0);
      const T tr = bl ? ts * (alpha[e] + beta[e] * lg[k]) : T(0);
      const T lin = linear_scale[e] * (two_radius[e] * x + c2[e]);
      const T f1 = hz + b1.s * (tr - hz), load = f1 + b2.s * (lin - f1);
      // the unloading curve and its blend into the loading curve (terms)
      const T xu = x - delta_r[e], un = k_un[e] * pow15(xu), lowest = floor * dy;
      const bool above_floor = delta_max[e] > lowest;
      const Blend<T> b3 = blend(x, above_floor ? delta_max[e] : lowest, c);
      // F = un + s3 (load - un), s3 at max(delta_max, floor delta_y)
      const T g_un = gk * (T(1) - b3.s), g_load = gk * b3.s, g3 = gk * (load - un);
      const T g_xu = xu > T(0) ? g_un * k_un[e] * T(1.5) * std::sqrt(xu) : T(0);
      // load = f1 + s2 (lin - f1), s2 at delta_p; lin = linear_scale (two_radius delta + c2)
      const T g_f1 = g_load * (T(1) - b2.s), g_lin = g_load * b2.s, g2 = g_load * (lin - f1);
      // f1 = hz + s1 (tr - hz), s1 at delta_y; hz = hertz delta^(3/2); tr = ts (alpha + beta ln ts)
      const T g_hz = g_f1 * (T(1) - b1.s), g_tr = g_f1 * b1.s, g1 = g_f1 * (tr - hz);
      const T g_ts = g_tr * (alpha[e] + beta[e] * lg[k] + beta[e]);
      const bool at_delta = x > T(0.5) * dy;
      T g_delta = g3 * b3.ds_dx;
      g_delta += g_xu;
      g_delta += g2 * b2.ds_dx + g_lin * linear_scale[e] * two_radius[e];
      g_delta += g1 * b1.ds_dx + g_hz * hertz[e] * T(1.5) * std::sqrt(x);
      g_delta += at_delta ? g_ts : T(0);
      T g_delta_y = above_floor ? T(0) : g3 * b3.ds_dat * floor;
      g_delta_y += g1 * b1.ds_dat;
      g_delta_y += at_delta ? T(0) : g_ts;
      const bool positive = x > T(0);
      lanes[0][k] = positive ? un + b3.s * (load - un) : T(0);
      lanes[1][k] = positive ? g_delta : T(0);
      lanes[2][k] = positive ? g_hz * pow15(x) : T(0);
      lanes[3][k] = positive ? g_delta_y : T(0);
      lanes[4][k] = positive ? g2 * b2.ds_dat : T(0);
      lanes[5][k] = positive ? g_tr * ts : T(0);
      lanes[6][k] = positive ? g_tr * ts * lg[k] : T(0);
      lanes[7][k] = positive ? g_lin * (two_radius[e] * x + c2[e]) : T(0);
      lanes[8][k] = positive ? g_lin * linear_scale[e] * x : T(0);
      lanes[9][k] = positive ? g_lin * linear_scale[e] : T(0);
      lanes[10][k] = positive ? (above_floor ? g3 * b3.ds_dat : T(0)) : T(0);
      lanes[11][k] = positive ? g_un * pow15(xu) : T(0);
      lanes[12][k] = positive ? -g_xu : T(0);
    }
  }
};

// body(begin, end) over [0, n) in chunks, taken by this thread and by one task on XLA's intra-op pool from a
// shared counter: a pool thread that wakes late takes what is left (or nothing), and the call never waits
// on a busy pool, only for a chunk already begun. Passes shorter than ``split_above`` run on this thread alone.
template <typename Body>
void in_chunks(ffi::ThreadPool& pool, int64_t n, const Body& body, int64_t split_above = kSplitAbove) {
  if (n < split_above || pool.num_threads() < 2) {
    body(0, n);
    return;
  }
  struct Work {
    std::atomic<int64_t> next{0};
    std::atomic<int> active{0};
  };
  auto work = std::make_shared<Work>();
  auto drain = [n](Work& w, const Body& b) {
    for (int64_t begin; (begin = w.next.fetch_add(kChunk)) < n;) b(begin, std::min(begin + kChunk, n));
  };
  pool.Schedule([work, &body, drain] {
    work->active.fetch_add(1);
    drain(*work, body);  // once the caller has taken every chunk this touches nothing of its frame
    work->active.fetch_sub(1);
  });
  drain(*work, body);
  while (work->active.load() > 0) std::this_thread::yield();
}

// A bond's separation d = d0 + u_j - u_i, its length and its overlap delta = -gap0 - (2 d0.du + du.du) / (|d0| + |d|)
// (gcjax._rollout._bond_kinematics), inlined into loops the compiler vectorises.
template <typename T>
struct Separation {
  T x, y, z, dist, delta;
};

template <typename T>
inline Separation<T> separation(int64_t e, const T* __restrict u, const int32_t* __restrict bond_i,
                                const int32_t* __restrict bond_j, const T* __restrict d0,
                                const T* __restrict d0_norm, const T* __restrict gap0) {
  const int64_t i = bond_i[e], j = bond_j[e];
  const T du0 = u[3 * j] - u[3 * i], du1 = u[3 * j + 1] - u[3 * i + 1], du2 = u[3 * j + 2] - u[3 * i + 2];
  const T a0 = d0[3 * e], a1 = d0[3 * e + 1], a2 = d0[3 * e + 2];
  const T x = a0 + du0, y = a1 + du1, z = a2 + du2;
  const T r = std::sqrt(x * x + y * y + z * z);
  const T delta = -gap0[e] - (T(2) * (a0 * du0 + a1 * du1 + a2 * du2) + (du0 * du0 + du1 * du1 + du2 * du2))
                  / (d0_norm[e] + r);
  return {x, y, z, r, delta};
}

// The first n elements of a scratch vector, from a 64-byte boundary (a cache line, an AVX-512 vector): a vector's
// own storage is 16-byte aligned, and a vectorised loop over a misaligned array splits its loads across lines.
template <typename T>
T* aligned(std::vector<T>& scratch, int64_t n) {
  constexpr int64_t kLine = 64, kExtra = kLine / sizeof(T);
  scratch.resize(n + kExtra);
  const auto address = reinterpret_cast<std::uintptr_t>(scratch.data());
  return reinterpret_cast<T*>((address + kLine - 1) & ~std::uintptr_t(kLine - 1));
}

// n rounded up to whole 64-byte lines of T: the stride of arrays laid end to end in one aligned() scratch vector,
// so that each starts on a line too.
template <typename T>
constexpr int64_t line_stride(int64_t n) {
  constexpr int64_t kPerLine = 64 / sizeof(T);
  return (n + kPerLine - 1) / kPerLine * kPerLine;
}

// Rows (b + 1, 3) of per-bond vectors in ``scratch``, the last one (the slot table's pad b) zero.
template <typename T>
T* padded_rows(std::vector<T>& scratch, int64_t b) {
  T* rows = aligned(scratch, 3 * (b + 1));
  for (int c = 0; c < 3; ++c) rows[3 * b + c] = T(0);
  return rows;
}

// out[p] = sum over p's slots z of signs[p, z] rows[table[p, z]] (gcjax._rollout._bond_sum): + at j, - at i, in
// the table's order, for particles begin..end. kWidth > 0: the table's width known to the compiler, which then
// unrolls the slots (0: ``width``, read at run time); the same sums bit for bit.
template <int64_t kWidth, typename T>
void table_rows(int64_t begin, int64_t end, int64_t width, const int32_t* __restrict table, const T* __restrict signs,
                const T* __restrict rows, T* __restrict out) {
  const int64_t slots = kWidth > 0 ? kWidth : width;
  for (int64_t p = begin; p < end; ++p) {
    T s0 = T(0), s1 = T(0), s2 = T(0);
    for (int64_t z = 0; z < slots; ++z) {
      const T sign = signs[p * slots + z];
      const T* q = rows + 3 * int64_t(table[p * slots + z]);
      s0 += sign * q[0];
      s1 += sign * q[1];
      s2 += sign * q[2];
    }
    out[3 * p] = s0;
    out[3 * p + 1] = s1;
    out[3 * p + 2] = s2;
  }
}

// table_rows over every particle, the width of the crystals gcjax builds unrolled: 6 (hexagonal) and 12 (HCP, FCC).
// The bond pass's sums were a sixth to a quarter of the 100-sphere crystals' steps; unrolled, the hexagonal Hertz
// and plastic and HCP Hertz and plastic steps took 0.88, 0.91, 0.95 and 0.98 of the time (medians of five
// gcjax bench --kernel-variant runs, 2026-12-25), the same bits.
template <typename T>
void table_sum(ffi::ThreadPool& pool, int64_t n, int64_t width, const int32_t* table, const T* signs, const T* rows,
               T* out) {
  in_chunks(pool, n, [&](int64_t begin, int64_t end) {
    switch (width) {
      case 6:
        return table_rows<6>(begin, end, width, table, signs, rows, out);
      case 12:
        return table_rows<12>(begin, end, width, table, signs, rows, out);
      default:
        return table_rows<0>(begin, end, width, table, signs, rows, out);
    }
  });
}

// The guard's two measures, each in kLanes lanes (a vectorised max and sum; the max is exact in any order, the
// sum's order is not XLA's): the largest overlap ratio delta / limit of the step's start, initial 0 and NaN where
// any ratio is (jnp.max's, gcjax._kernel.overlap_ratio), and the kinetic energy sum 0.5 m v^2 + 0 u of the new
// state (NaN or inf where any velocity or displacement is: gcjax._rollout._kinetic_energy's poisoned total).
inline constexpr int kLanes = 8;

template <typename T>
inline T larger(T candidate, T so_far) {  // max propagating NaN
  return (candidate > so_far || candidate != candidate) ? candidate : so_far;
}

// jnp.argmax's index of the values seen in order where none is NaN: the first of the largest; ``none`` where none was
// above -inf. The guard reads a candidate only where its values are finite: the bond of the largest ratio where that
// ratio exceeds 1 (a NaN ratio makes the largest NaN), the hottest particle where the kinetic energy exceeds its
// bound (finite).
template <typename T>
struct Argmax {
  T best = -std::numeric_limits<T>::infinity();
  int64_t index = -1;
  void add(T x, int64_t at) {
    if (x > best) {
      best = x;
      index = at;
    }
  }
  int64_t result(int64_t none = 0) const { return index < 0 ? none : index; }
};

// The first of n particles with a displacement or velocity component (``components`` each) that is not finite, else 0.
template <typename T>
int64_t first_not_finite(int64_t n, int components, const T* u, const T* v) {
  for (int64_t k = 0; k < n * components; ++k)
    if (!(std::isfinite(u[k]) && std::isfinite(v[k]))) return k / components;
  return 0;
}

template <typename T>
struct Measures {
  alignas(64) T largest[kLanes] = {}, kinetic[kLanes] = {}, work[kLanes] = {};

  void ratios(int64_t bonds, const T* __restrict delta, const T* __restrict limit) {
    alignas(64) T r[kChunk];
    for (int64_t k = 0; k < bonds; ++k) r[k] = delta[k] / limit[k];
    int64_t k = 0;
    for (; k + kLanes <= bonds; k += kLanes)
      for (int l = 0; l < kLanes; ++l) largest[l] = larger(r[k + l], largest[l]);
    for (; k < bonds; ++k) largest[0] = larger(r[k], largest[0]);
  }

  void energies(int64_t m, const T* __restrict mass, const T* __restrict u, const T* __restrict v) {
    alignas(64) T e[kChunk];
    for (int64_t k = 0; k < m; ++k) e[k] = T(0.5) * mass[k] * (v[k] * v[k]) + T(0) * u[k];
    int64_t k = 0;
    for (; k + kLanes <= m; k += kLanes)
      for (int l = 0; l < kLanes; ++l) kinetic[l] += e[k + l];
    for (; k < m; ++k) kinetic[0] += e[k];
  }

  // the step's work of the loads, sum F (u_new - u) (in kLanes lanes: an order other than XLA's)
  void load_work(int64_t m, const T* __restrict load, const T* __restrict u, const T* __restrict u_new) {
    alignas(64) T w[kChunk];
    for (int64_t k = 0; k < m; ++k) w[k] = load[k] * (u_new[k] - u[k]);
    int64_t k = 0;
    for (; k + kLanes <= m; k += kLanes)
      for (int l = 0; l < kLanes; ++l) work[l] += w[k + l];
    for (; k < m; ++k) work[0] += w[k];
  }

  T largest_ratio() const {
    T r = largest[0];
    for (int l = 1; l < kLanes; ++l) r = larger(largest[l], r);
    return r;
  }

  void write(T* ratio, T* energy) const {
    T e = kinetic[0];
    for (int l = 1; l < kLanes; ++l) e += kinetic[l];
    *ratio = largest_ratio();
    *energy = e;
  }

  T step_work() const {  // the loads' work this step: its lanes summed
    T w = work[0];
    for (int l = 1; l < kLanes; ++l) w += work[l];
    return w;
  }
};

// The offender's candidates of gcjax._rollout._offender_candidates, each jnp.argmax's, where the step stops the run
// (``needed``; else zeros, unread): the bond of the largest ratio (``ratio_of(e)``, b bonds), the first particle whose
// displacement or velocity is not finite, and the particle of most kinetic energy 0.5 m |v|^2 (``components`` of v a
// particle, summed as XLA sums them), of the new state (u, v) of n particles.
template <typename T, typename Ratio>
void write_candidates(bool needed, int64_t b, const Ratio& ratio_of, int64_t n, int components, const T* mass,
                      const T* u, const T* v, int32_t* out) {
  out[0] = out[1] = out[2] = 0;
  if (!needed) return;
  Argmax<T> bond, hottest;
  for (int64_t e = 0; e < b; ++e) bond.add(ratio_of(e), e);
  for (int64_t p = 0; p < n; ++p) {
    const T* w = v + components * p;
    T sum = w[0] * w[0];
    for (int c = 1; c < components; ++c) sum += w[c] * w[c];
    hottest.add(T(0.5) * mass[p] * sum, p);
  }
  out[0] = int32_t(bond.result());
  out[1] = int32_t(first_not_finite(n, components, u, v));
  out[2] = int32_t(hottest.result());
}

// The guard's state before the step (gcjax._rollout._guard_update): the energy given E_0, the loads' work W so far,
// the kinetic energy bound's factor K and whether the run has stopped.
template <typename T>
struct Watch {
  T energy0, work, factor;
  bool stopped;
};

// The guard's step (gcjax._rollout._stops and _guard_update, the same operations, so the same decision): whether the
// measures of a step (the largest overlap ratio, the kinetic energy of the new state; ``work`` the loads' work after
// it) stop the run: a kinetic energy not finite, a ratio above 1 or a kinetic energy above K (E_0 + work).
template <typename T>
bool stops(const Watch<T>& watch, T ratio, T kinetic, T work) {
  return !std::isfinite(kinetic) || ratio > T(1) || kinetic > watch.factor * (watch.energy0 + work);
}

// The end of a compiled step: the loads' work after it (W + the step's, with a load), the offender's candidates where
// the step stops the run, and the new state (u_new, v_new: the step's (next_u, next_v), n particles of
// ``components``), frozen (u_new = u, v_new = v) where the step stops the run or it had stopped
// (gcjax._rollout._guard_update's freeze). The outputs may be the inputs' buffers (gcjax._kernel's
// input_output_aliases: no copies between the steps), which are read until here.
template <typename T, typename Ratio>
void guard_step(const Watch<T>& watch, const Measures<T>& measures, bool with_load, T ratio, T kinetic, int64_t b,
                const Ratio& ratio_of, int64_t n, int components, const T* mass, const T* u, const T* v,
                const T* next_u, const T* next_v, T* u_new, T* v_new, T* work_after, int32_t* candidates) {
  *work_after = with_load ? watch.work + measures.step_work() : watch.work;
  const bool fresh = stops(watch, ratio, kinetic, *work_after);
  write_candidates(fresh, b, ratio_of, n, components, mass, next_u, next_v, candidates);
  const bool frozen = fresh || watch.stopped;
  const int64_t m = n * components;
  for (const auto& [from, to] : {std::pair{frozen ? u : next_u, u_new}, std::pair{frozen ? v : next_v, v_new}})
    if (from != to) std::copy(from, from + m, to);
}

// The bond pass's (and chain::rk4's) hook between a chunk's geometry and its law: none (HistoryGrowth and
// ChainHistoryGrowth grow the history there).
struct NoGrowth {
  template <typename... Geometry>
  void operator()(Geometry&&...) const {}
};

template <typename T, typename Law, typename Grow = NoGrowth>
void bond_pass(ffi::ThreadPool& pool, int64_t n, int64_t b, int64_t width, const T* u, const int32_t* bond_i,
               const int32_t* bond_j, const T* d0, const T* d0_norm, const T* gap0, const int32_t* table,
               const T* signs, const Law& law, T* force, T* bond_force, T* overlap = nullptr,
               const T* limit = nullptr, T* ratio = nullptr, const Grow& grow = Grow{}) {
  static thread_local std::vector<T> scratch, chunk_ratios;
  T* __restrict push = padded_rows(scratch, b);  // the pushes F n
  if (limit) chunk_ratios.assign((b + kChunk - 1) / kChunk, T(0));
  T* __restrict chunk_ratio = chunk_ratios.data();  // each chunk's largest delta / limit (this thread's vector)
  in_chunks(pool, b, [&](int64_t first, int64_t last) {
    for (int64_t begin = first; begin < last; begin += kChunk) {
      alignas(64) T delta[kChunk], nx[kChunk], ny[kChunk], nz[kChunk];
      const int64_t m = std::min(last - begin, kChunk);
      // geometry: gathers, then straight-line arithmetic (vectorised); the normals kept for the pushes and the
      // growth's rates (until 2026-12-25 d and |d|, each divided by the other: 3 divisions a bond more in the first
      // stage, a store more in each; the 100-sphere Hertz steps 0.96-0.97 of the time, the same bits)
      for (int64_t k = 0; k < m; ++k) {
        const Separation<T> g = separation(begin + k, u, bond_i, bond_j, d0, d0_norm, gap0);
        delta[k] = g.delta;
        nx[k] = g.x / g.dist;
        ny[k] = g.y / g.dist;
        nz[k] = g.z / g.dist;
      }
      grow(begin, m, delta, nx, ny, nz);  // before the law, which may read what it grows
      law.forces(begin, m, delta, bond_force + begin);
      if (overlap) std::copy(delta, delta + m, overlap + begin);
      if (limit) {
        Measures<T> measures;
        measures.ratios(m, delta, limit + begin);
        chunk_ratio[begin / kChunk] = measures.largest_ratio();
      }
      for (int64_t k = 0; k < m; ++k) {
        const T f = bond_force[begin + k];
        T* p = push + 3 * (begin + k);
        p[0] = f * nx[k];
        p[1] = f * ny[k];
        p[2] = f * nz[k];
      }
    }
  });
  table_sum(pool, n, width, table, signs, push, force);
  if (limit) *ratio = std::accumulate(chunk_ratios.begin(), chunk_ratios.end(), T(0),
                                      [](T so_far, T chunk) { return larger(chunk, so_far); });
}

// A collinear chain's RK4 step, in the arithmetic of gcjax._integrate.rk4_step and the axial path's shifted
// slices (gcjax._rollout._bond_kinematics, _bond_sum) element by element: per stage, the positions
// x = u + h v' (v' the previous stage's velocity; x = u at the step's start), the overlaps
// delta_k = -gap0_k - s (x_{k+1} - x_k) of the n - 1 bonds (s the sign of every d0_z), the law, the sums
// s F_{k-1} - s F_k (z only), a = (F + F_load) / m and the stage velocity v + h a of the stage before; the last
// stage ends in the increment (k1 + 2 k2 + 2 k3 + k4) / 6. Each stage is one pass over the beads in chunks of
// kChunk whose straight-line loops g++ vectorises (with the arrays' __restrict): until 2026-12-24 a pass over the
// whole chain for each of those seven, 1000 beads 12.1-15.9 against 8.6-10.5 us a step alone (this machine); the
// records bit for bit the old step's (checked once; tests/test_structured.py compares with the slices).
namespace chain {

inline constexpr int64_t kBlock = kChunk;

template <typename T>
void positions(int64_t begin, int64_t end, const T* __restrict u, const T* __restrict previous_v, T h,
               T* __restrict x) {
  if (previous_v)
    for (int64_t k = begin; k < end; ++k) x[k - begin] = u[k] + h * previous_v[k];
  else
    std::copy(u + begin, u + end, x);
}

template <typename T>
void overlaps(int64_t bonds, const T* __restrict gap0, T sign, const T* __restrict x, T* __restrict delta) {
  for (int64_t k = 0; k < bonds; ++k) delta[k] = -gap0[k] - sign * (x[k + 1] - x[k]);
}

// push[0] the push s F of the bond before the block (0 before bead 0), push[k + 1] that of the block's bond k:
// bead k's sum push[k] - push[k + 1], the chain's last bead push[bonds] alone.
template <typename T>
void sums(int64_t bonds, bool last, const T* __restrict bond_force, T sign, T* __restrict push, T* __restrict force) {
  for (int64_t k = 0; k < bonds; ++k) push[k + 1] = bond_force[k] * sign;
  for (int64_t k = 0; k < bonds; ++k) force[k] = push[k] - push[k + 1];
  if (last) force[bonds] = push[bonds];
}

template <bool kLoad, typename T>
void accelerations(int64_t m, const T* __restrict force, const T* __restrict load, const T* __restrict mass,
                   T* __restrict a) {
  for (int64_t k = 0; k < m; ++k) a[k] = (kLoad ? force[k] + load[k] : force[k]) / mass[k];
}

template <typename T>
void stage_velocities(int64_t m, const T* __restrict v, T h, const T* __restrict a, T* __restrict out) {
  for (int64_t k = 0; k < m; ++k) out[k] = v[k] + h * a[k];
}

// The last stage's accelerations a3 and stage velocity v + dt a2, then the step's increment and new state.
template <bool kLoad, typename T>
void increment(int64_t m, const T* __restrict u, const T* __restrict v, const T* __restrict force,
               const T* __restrict load, const T* __restrict mass, T dt, const T* __restrict a0,
               const T* __restrict a1, const T* __restrict a2, const T* __restrict v0, const T* __restrict v1,
               T* __restrict u_new, T* __restrict v_new) {
  for (int64_t k = 0; k < m; ++k) {
    const T a3 = (kLoad ? force[k] + load[k] : force[k]) / mass[k];
    const T v2 = v[k] + dt * a2[k];
    const T du = (v[k] + T(2) * v0[k] + T(2) * v1[k] + v2) / T(6);
    const T dv = (a0[k] + T(2) * a1[k] + T(2) * a2[k] + a3) / T(6);
    u_new[k] = u[k] + dt * du;
    v_new[k] = v[k] + dt * dv;
  }
}

// The step of n beads (u, v, load, mass: n each; load read with kLoad): the bond forces and force sums at the
// step's start (first_bond_force (n - 1), first_force (n)), the new state and the guard's Measures (ratio: each
// bond's overlap over its ``limit``, at the step's start; kinetic: of the new state).
// ``grow`` (the first stage's hook, ChainHistoryGrowth or none) sees each block's overlaps before its law.
template <bool kLoad, typename T, typename Law, typename Grow = NoGrowth>
void rk4(int64_t n, const T* u, const T* v, const T* load, const T* mass, T dt, const T* gap0, T sign,
         const T* limit, const Law& law, T* first_bond_force, T* first_force, T* u_new, T* v_new, T* ratio,
         T* kinetic, const Watch<T>& watch, T* work_after, int32_t* candidates, const Grow& grow = Grow{}) {
  Measures<T> measures;
  const int64_t b = n - 1;
  static thread_local std::vector<T> scratch;
  const int64_t stride = line_stride<T>(n);
  T* const base = aligned(scratch, 7 * stride);
  T* const a[3] = {base, base + stride, base + 2 * stride};  // k1-k3's accelerations
  T* const stage_v[2] = {base + 3 * stride, base + 4 * stride};  // k2, k3's velocities
  T* const next_u = base + 5 * stride;  // the new state, written out by guard_step unless the guard freezes it
  T* const next_v = base + 6 * stride;
  const T half = T(0.5) * dt, h[4] = {T(0), half, half, dt};  // stage s: x = u + h[s] v', v' of stage s - 1
  const T* previous_v[4] = {nullptr, v, stage_v[0], stage_v[1]};
  for (int s = 0; s < 4; ++s) {
    T before = T(0);  // the push of the bond before the block
    for (int64_t begin = 0; begin < n; begin += kBlock) {
      const int64_t end = std::min(n, begin + kBlock), m = end - begin, bonds = std::min(end, b) - begin;
      alignas(64) T x[kBlock + 1], delta[kBlock], stage_bond_force[kBlock], push[kBlock + 1], force[kBlock];
      positions(begin, std::min(n, end + 1), u, previous_v[s], h[s], x);
      overlaps(bonds, gap0 + begin, sign, x, delta);
      if (s == 0) {
        measures.ratios(bonds, delta, limit + begin);
        grow(begin, bonds, delta);  // before the law, which may read what it grows
      }
      T* bond_force = s ? stage_bond_force : first_bond_force + begin;
      law.forces(begin, bonds, delta, bond_force);
      T* sum = s ? force : first_force + begin;  // the stage's force sums (the step's start: returned)
      push[0] = before;
      sums(bonds, end == n, bond_force, sign, push, sum);
      before = push[bonds];
      const T* block_load = kLoad ? load + begin : nullptr;
      if (s < 3) {
        accelerations<kLoad>(m, sum, block_load, mass + begin, a[s] + begin);
        if (s) stage_velocities(m, v + begin, h[s], a[s - 1] + begin, stage_v[s - 1] + begin);
      } else {
        increment<kLoad>(m, u + begin, v + begin, sum, block_load, mass + begin, dt, a[0] + begin, a[1] + begin,
                         a[2] + begin, stage_v[0] + begin, stage_v[1] + begin, next_u + begin, next_v + begin);
        measures.energies(m, mass + begin, next_u + begin, next_v + begin);
        if (kLoad) measures.load_work(m, block_load, u + begin, next_u + begin);
      }
    }
  }
  measures.write(ratio, kinetic);
  const auto ratio_of = [&](int64_t e) { return (-gap0[e] - sign * (u[e + 1] - u[e])) / limit[e]; };  // overlaps()
  guard_step(watch, measures, kLoad, *ratio, *kinetic, b, ratio_of, n, 1, mass, u, v, next_u, next_v, u_new, v_new,
             work_after, candidates);
}

}  // namespace chain

// The bond table's RK4 step (no flats, no friction), in the arithmetic that XLA makes of gcjax._integrate.rk4_step
// and gcjax._rollout._forces (its optimised HLO, 2026-12-24): per stage the positions x = u + h v' over the 3N
// components, the bond pass (bond_pass: the overlaps, the law, the pushes and their sums through the slot table),
// a = (F + F_load) (1 / m) (XLA multiplies by the reciprocal of the masses broadcast over the components) and the
// stage velocity v + h a of the stage before; the last stage ends in u + (v + 2 v_2 + 2 v_3 + v_4) (dt (1 / 6)), and
// the same for v (XLA takes the division by 6 as a product and folds it into dt).
namespace table {

template <bool kLoad, typename T>
void accelerations(int64_t m, const T* __restrict force, const T* __restrict load, const T* __restrict inverse_mass,
                   T* __restrict a) {
  for (int64_t k = 0; k < m; ++k) a[k] = (kLoad ? force[k] + load[k] : force[k]) * inverse_mass[k];
}

template <bool kLoad, typename T>
void increment(int64_t m, const T* __restrict u, const T* __restrict v, const T* __restrict force,
               const T* __restrict load, const T* __restrict inverse_mass, T dt, const T* __restrict a0,
               const T* __restrict a1, const T* __restrict a2, const T* __restrict v0, const T* __restrict v1,
               T* __restrict u_new, T* __restrict v_new) {
  const T sixth = dt * (T(1) / T(6));
  for (int64_t k = 0; k < m; ++k) {
    const T a3 = (kLoad ? force[k] + load[k] : force[k]) * inverse_mass[k];
    const T v2 = v[k] + dt * a2[k];
    u_new[k] = u[k] + (v[k] + T(2) * v0[k] + T(2) * v1[k] + v2) * sixth;
    v_new[k] = v[k] + (a0[k] + T(2) * a1[k] + T(2) * a2[k] + a3) * sixth;
  }
}

template <bool kLoad, typename T, typename Law, typename Grow>
void rk4(ffi::ThreadPool& pool, int64_t n, int64_t b, int64_t width, const T* u, const T* v, const T* load,
         const T* mass, T dt, const int32_t* bond_i, const int32_t* bond_j, const T* d0, const T* d0_norm,
         const T* gap0, const int32_t* table, const T* signs, const T* limit, const Law& law, T* first_bond_force,
         T* first_force, T* first_overlap, T* u_new, T* v_new, T* ratio, T* kinetic, const Watch<T>& watch,
         T* work_after, int32_t* candidates, const Grow& grow) {
  const int64_t m = 3 * n;
  static thread_local std::vector<T> scratch, stage_bond_force;
  const int64_t stride = line_stride<T>(m);
  T* const base = aligned(scratch, 11 * stride);
  T* const bond_force = aligned(stage_bond_force, b);
  T* const a[3] = {base, base + stride, base + 2 * stride};  // k1-k3's accelerations
  T* const stage_v[2] = {base + 3 * stride, base + 4 * stride};  // k2, k3's velocities
  T* const x = base + 5 * stride;
  T* const force = base + 6 * stride;
  T* const component_mass = base + 7 * stride;  // each particle's mass and its reciprocal, on its components
  T* const inverse_mass = base + 8 * stride;
  T* const next_u = base + 9 * stride;  // the new state, written out by guard_step unless the guard freezes it
  T* const next_v = base + 10 * stride;
  for (int64_t p = 0; p < n; ++p) {
    std::fill(component_mass + 3 * p, component_mass + 3 * p + 3, mass[p]);
    std::fill(inverse_mass + 3 * p, inverse_mass + 3 * p + 3, T(1) / mass[p]);
  }
  const T half = T(0.5) * dt, h[4] = {T(0), half, half, dt};
  const T* previous_v[4] = {nullptr, v, stage_v[0], stage_v[1]};
  for (int s = 0; s < 4; ++s) {
    if (s == 0) {
      bond_pass(pool, n, b, width, u, bond_i, bond_j, d0, d0_norm, gap0, table, signs, law, first_force,
                first_bond_force, first_overlap, limit, ratio, grow);
    } else {
      chain::positions(0, m, u, previous_v[s], h[s], x);
      bond_pass(pool, n, b, width, x, bond_i, bond_j, d0, d0_norm, gap0, table, signs, law, force, bond_force);
    }
    const T* sum = s ? force : first_force;
    if (s < 3) {
      accelerations<kLoad>(m, sum, load, inverse_mass, a[s]);
      if (s) chain::stage_velocities(m, v, h[s], a[s - 1], stage_v[s - 1]);
    } else {
      increment<kLoad>(m, u, v, sum, load, inverse_mass, dt, a[0], a[1], a[2], stage_v[0], stage_v[1], next_u,
                       next_v);
    }
  }
  Measures<T> measures;
  for (int64_t begin = 0; begin < m; begin += kChunk) {
    const int64_t chunk = std::min(kChunk, m - begin);
    measures.energies(chunk, component_mass + begin, next_u + begin, next_v + begin);
    if (kLoad) measures.load_work(chunk, load + begin, u + begin, next_u + begin);
  }
  T unused;
  measures.write(&unused, kinetic);
  const auto ratio_of = [&](int64_t e) { return first_overlap[e] / limit[e]; };
  guard_step(watch, measures, kLoad, *ratio, *kinetic, b, ratio_of, n, 3, mass, u, v, next_u, next_v, u_new, v_new,
             work_after, candidates);
}

}  // namespace table

// The kinematics kernel: each bond's overlap and, with ``rate``, its overlap rate
// d delta/dt = -(v_j - v_i).n (gcjax._rollout._bond_kinematics and _overlap_rates), for the step's start.
template <typename T, bool kRate>
void kinematics_chunk(int64_t begin, int64_t end, const T* __restrict u, const T* __restrict v,
                      const int32_t* __restrict bond_i, const int32_t* __restrict bond_j, const T* __restrict d0,
                      const T* __restrict d0_norm, const T* __restrict gap0, T* __restrict delta,
                      T* __restrict rate) {
  for (int64_t e = begin; e < end; ++e) {  // gathers, then straight-line arithmetic (vectorised)
    const Separation<T> g = separation(e, u, bond_i, bond_j, d0, d0_norm, gap0);
    delta[e] = g.delta;
    if constexpr (kRate) {
      const int64_t i = bond_i[e], j = bond_j[e];
      const T dv0 = v[3 * j] - v[3 * i], dv1 = v[3 * j + 1] - v[3 * i + 1], dv2 = v[3 * j + 2] - v[3 * i + 2];
      rate[e] = -(dv0 * (g.x / g.dist) + dv1 * (g.y / g.dist) + dv2 * (g.z / g.dist));
    }
  }
}

template <typename T>
void kinematics_pass(ffi::ThreadPool& pool, int64_t b, const T* u, const T* v, const int32_t* bond_i,
                     const int32_t* bond_j, const T* d0, const T* d0_norm, const T* gap0, T* delta, T* rate) {
  in_chunks(pool, b, [&](int64_t begin, int64_t end) {
    if (rate)
      kinematics_chunk<T, true>(begin, end, u, v, bond_i, bond_j, d0, d0_norm, gap0, delta, rate);
    else
      kinematics_chunk<T, false>(begin, end, u, v, bond_i, bond_j, d0, d0_norm, gap0, delta, rate);
  });
}

// Forces computed elsewhere (a law in JAX: the smoothed law): F given per bond; the push pass sums F n.
template <typename T>
struct Given {
  const T* force;
  void forces(int64_t begin, int64_t m, const T*, T* out) const { std::copy(force + begin, force + begin + m, out); }
};

// The reverse pass of the bond pass for cotangents bar_force (N, 3) of the force sums and bar_bond_force (B,) of the
// bond forces and bar_delta (B,) of the overlaps: per bond g = bar_force_j - bar_force_i, the cotangent of F,
// bar_F = g.n + bar_bond_force, and of d = d0 + u_j - u_i, bar_d = (F / |d|) (g - (g.n) n) - (bar_F F'(delta) +
// bar_delta) n (delta = |d0| - gap0 - |d|, so d delta / d d = -n), summed through the slot table like the pushes.
// Per chunk of bonds the geometry, then ``law(begin, m, delta, bar_F, force, stretch)``, which gives each bond's F
// and bar_F F' (push_vjp_pass: F and F' from the law's JAX reference; smoothed_push_vjp_pass: the smoothed law's
// reverse pass in C++), then the rows.
template <typename T, typename LawReverse>
void bond_pass_vjp(ffi::ThreadPool& pool, int64_t n, int64_t b, int64_t width, const T* u, const int32_t* bond_i,
                   const int32_t* bond_j, const T* d0, const T* d0_norm, const T* gap0, const int32_t* table,
                   const T* signs, const T* bar_force, const T* bar_bond_force, const T* bar_delta,
                   const LawReverse& law, T* bar_u) {
  static thread_local std::vector<T> scratch;
  T* __restrict rows = padded_rows(scratch, b);
  in_chunks(pool, b, [&](int64_t first, int64_t last) {
    for (int64_t begin = first; begin < last; begin += kChunk) {
      const int64_t m = std::min(last - begin, kChunk);
      alignas(64) T delta[kChunk], dist[kChunk], nx[kChunk], ny[kChunk], nz[kChunk], gx[kChunk], gy[kChunk],
          gz[kChunk], along[kChunk], bar[kChunk], force[kChunk], stretch[kChunk];
      for (int64_t k = 0; k < m; ++k) {
        const int64_t e = begin + k, i = bond_i[e], j = bond_j[e];
        const Separation<T> s = separation(e, u, bond_i, bond_j, d0, d0_norm, gap0);
        delta[k] = s.delta;
        dist[k] = s.dist;
        nx[k] = s.x / s.dist;
        ny[k] = s.y / s.dist;
        nz[k] = s.z / s.dist;
        gx[k] = bar_force[3 * j] - bar_force[3 * i];
        gy[k] = bar_force[3 * j + 1] - bar_force[3 * i + 1];
        gz[k] = bar_force[3 * j + 2] - bar_force[3 * i + 2];
        along[k] = gx[k] * nx[k] + gy[k] * ny[k] + gz[k] * nz[k];
        bar[k] = along[k] + bar_bond_force[e];
      }
      law(begin, m, delta, bar, force, stretch);
      for (int64_t k = 0; k < m; ++k) {
        const T bend = force[k] / dist[k], pull = stretch[k] + bar_delta[begin + k];
        T* r = rows + 3 * (begin + k);
        r[0] = bend * (gx[k] - along[k] * nx[k]) - pull * nx[k];
        r[1] = bend * (gy[k] - along[k] * ny[k]) - pull * ny[k];
        r[2] = bend * (gz[k] - along[k] * nz[k]) - pull * nz[k];
      }
    }
  });
  table_sum(pool, n, width, table, signs, rows, bar_u);
}

// bond_pass_vjp with the forces F and slopes F' (B,) given (the law's JAX reference); bar_f: bar_F (B,), for the law's
// parameters.
template <typename T>
void push_vjp_pass(ffi::ThreadPool& pool, int64_t n, int64_t b, int64_t width, const T* u, const int32_t* bond_i,
                   const int32_t* bond_j, const T* d0, const T* d0_norm, const T* gap0, const int32_t* table,
                   const T* signs, const T* force, const T* slope, const T* bar_force, const T* bar_bond_force,
                   const T* bar_delta, T* bar_u, T* bar_f) {
  const auto given = [&](int64_t begin, int64_t m, const T* delta, const T* bar, T* forces, T* stretch) {
    for (int64_t k = 0; k < m; ++k) {
      forces[k] = force[begin + k];
      stretch[k] = bar[k] * slope[begin + k];
      bar_f[begin + k] = bar[k];
    }
  };
  bond_pass_vjp(pool, n, b, width, u, bond_i, bond_j, d0, d0_norm, gap0, table, signs, bar_force, bar_bond_force,
                bar_delta, given, bar_u);
}

// bond_pass_vjp with the smoothed law in C++ (``law``): its reverse pass for bar_F (Smoothed::vjp_chunk: F, F' bar_F
// and the cotangents of its 11 operands, written to bar_law) inside the pass, where the law's reverse derivative in
// JAX ran as ~45 XLA passes an RK4 stage beside the kinematics and push_vjp calls.
template <typename T>
void smoothed_push_vjp_pass(ffi::ThreadPool& pool, int64_t n, int64_t b, int64_t width, const T* u,
                            const int32_t* bond_i, const int32_t* bond_j, const T* d0, const T* d0_norm,
                            const T* gap0, const int32_t* table, const T* signs, const Smoothed<T>& law,
                            const T* bar_force, const T* bar_bond_force, const T* bar_delta, T* bar_u,
                            T* const* bar_law) {
  const auto smoothed = [&](int64_t begin, int64_t m, const T* delta, const T* bar, T* force, T* stretch) {
    alignas(64) T lanes[Smoothed<T>::kOutputs][kChunk];
    law.vjp_chunk(begin, m, delta, bar, lanes);
    std::copy(lanes[0], lanes[0] + m, force);
    std::copy(lanes[1], lanes[1] + m, stretch);
    for (int o = 0; o < 11; ++o) std::copy(lanes[o + 2], lanes[o + 2] + m, bar_law[o] + begin);
  };
  bond_pass_vjp(pool, n, b, width, u, bond_i, bond_j, d0, d0_norm, gap0, table, signs, bar_force, bar_bond_force,
                bar_delta, smoothed, bar_u);
}

// The reverse pass of the kinematics pass for cotangents bar_delta and bar_rate (B,) of the overlaps and the overlap
// rates: bar_d = -bar_delta n - (bar_rate / |d|) (w - (w.n) n) for d, bar_w = -bar_rate n for w = v_j - v_i
// (rate = -w.n), each summed through the slot table.
template <typename T>
void kinematics_vjp_pass(ffi::ThreadPool& pool, int64_t n, int64_t b, int64_t width, const T* u, const T* v,
                         const int32_t* bond_i, const int32_t* bond_j, const T* d0, const T* d0_norm, const T* gap0,
                         const int32_t* table, const T* signs, const T* bar_delta, const T* bar_rate, T* bar_u,
                         T* bar_v) {
  static thread_local std::vector<T> scratch_u, scratch_v;
  T* __restrict rows_u = padded_rows(scratch_u, b);
  T* __restrict rows_v = padded_rows(scratch_v, bar_rate ? b : 0);
  in_chunks(pool, b, [&](int64_t begin, int64_t end) {
    for (int64_t e = begin; e < end; ++e) {
      const Separation<T> s = separation(e, u, bond_i, bond_j, d0, d0_norm, gap0);
      const T nx = s.x / s.dist, ny = s.y / s.dist, nz = s.z / s.dist, bd = bar_delta[e];
      if (!bar_rate) {
        rows_u[3 * e] = -bd * nx;
        rows_u[3 * e + 1] = -bd * ny;
        rows_u[3 * e + 2] = -bd * nz;
        continue;
      }
      const int64_t i = bond_i[e], j = bond_j[e];
      const T wx = v[3 * j] - v[3 * i], wy = v[3 * j + 1] - v[3 * i + 1], wz = v[3 * j + 2] - v[3 * i + 2];
      const T along = wx * nx + wy * ny + wz * nz, br = bar_rate[e], bend = br / s.dist;
      rows_u[3 * e] = -bd * nx - bend * (wx - along * nx);
      rows_u[3 * e + 1] = -bd * ny - bend * (wy - along * ny);
      rows_u[3 * e + 2] = -bd * nz - bend * (wz - along * nz);
      rows_v[3 * e] = -br * nx;
      rows_v[3 * e + 1] = -br * ny;
      rows_v[3 * e + 2] = -br * nz;
    }
  });
  table_sum(pool, n, width, table, signs, rows_u, bar_u);
  if (bar_rate)
    table_sum(pool, n, width, table, signs, rows_v, bar_v);
  else
    std::fill(bar_v, bar_v + 3 * n, T(0));
}

// The logarithms one bond's history pass takes, each once: ln delta (of the grown overlap; the loading curve's, where
// it took it), ln delta_y and ln delta_p (the plastic work's); NaN until taken. The same values as taking each
// where it is used.
template <typename T>
struct HistoryLogs {
  T delta = std::numeric_limits<T>::quiet_NaN(), delta_y = delta, delta_p = delta;
  static T of(T& known, T x) {  // ln x, taken into ``known`` the first time
    if (known != known) known = std::log(x);
    return known;
  }
  void took(const Loading<T>& q, T x) {  // the logarithm smoothed_loading(x) took, if it took one
    if (q.blended) (q.ts == x ? delta : delta_y) = q.lg;
  }
  T& clipped(T x, T overlap) {  // ln x's slot for the plastic work's x = clip(overlap, delta_y, delta_p), x > delta_y
    return x == overlap ? delta : delta_p;
  }
};

// The history kernel: per bond, the history grown to the in-step peak overlap (gcjax._contact.update_history, the
// exact or, with a half blend width c > 0, the smoothed loading curve) and, where it grew beyond first yield, the
// unloading curve (gcjax._contact._unloading with the energy guard) and the plastic work W_load(delta_max) - stored
// energy (gcjax._contact._curve_and_dissipation); elsewhere the carried values. The logarithms are taken only for
// those bonds.
template <typename T>
struct Law {
  const T *hertz, *delta_y, *delta_p, *alpha, *beta, *linear_scale, *two_radius, *c2, *force_y, *yield_stress,
      *modulus, *stiffness;
  T c;  // half the relative blend width of the smoothed law; 0: the exact law
  using Logs = HistoryLogs<T>;
  static constexpr T kYieldPressure = T(1.6);  // gcjax._contact.YIELD_PRESSURE_FACTOR
  static constexpr T kPi = T(3.141592653589793238462643383279502884L);

  // The unloading curve after loading bond e beyond first yield to (dmax, fmax) (gcjax._contact._unloading, with
  // the energy guard if ``guard``): its intermediate values, for the history pass and its reverse pass. The
  // loading work W_load(dmax) is taken with the guard or ``with_work`` (else 0), with the logarithms of ``logs``
  // (those the loading curve took, the others taken here and kept there for the reverse pass).
  struct Curve {
    T f, p_y, area, a_p, shift, dr1, work, dr2, dr, gap, width, w15, k;
  };
  Curve curve(int64_t e, T dmax, T fmax, bool guard, bool with_work, Logs& logs) const {
    Curve q;
    q.f = fmax > T(0) ? fmax : T(1);
    q.p_y = kYieldPressure * yield_stress[e];
    q.area = (T(2) * q.f + force_y[e]) / (T(2) * kPi * q.p_y);  // a_p^2
    q.a_p = std::sqrt(q.area);
    q.shift = T(3) * q.f / (T(4) * modulus[e] * q.a_p);  // a_p^2 / R_p
    q.dr1 = dmax - q.shift;
    q.work = (guard || with_work) ? work(e, dmax, logs) : T(0);
    q.dr2 = dmax - T(2.5) * q.work / q.f;
    q.dr = guard ? std::max(q.dr1, q.dr2) : q.dr1;
    q.gap = dmax - q.dr;
    q.width = q.gap > T(0) ? q.gap : T(1);
    q.w15 = q.width * std::sqrt(q.width);
    q.k = q.f / q.w15;  // F_un(delta_max) = F_max
    return q;
  }

  T loading(int64_t e, T delta, Logs& logs) const {
    if (c == T(0)) return virgin_loading(*this, e, delta, &logs.delta);
    if (!(delta > T(0))) return T(0);
    const Loading<T> q = smoothed_loading(*this, e, delta, c);
    logs.took(q, delta);
    return q.load;
  }
  T primitive(int64_t e, T x, T& log_x) const {  // G(x) = alpha x^2/2 + beta x^2 (ln x / 2 - 1/4)
    const T safe = x > T(0) ? x : T(1);
    const T lx = x > T(0) ? Logs::of(log_x, x) : T(0);
    return alpha[e] * (safe * safe) / T(2) + beta[e] * (safe * safe) * (lx / T(2) - T(0.25));
  }
  T work(int64_t e, T delta, Logs& logs) const {  // gcjax._contact.loading_work
    const T dy = delta_y[e], dp = delta_p[e];
    const T m = std::min(delta, dy);
    const T hertz_part = T(0.4) * hertz[e] * (m > T(0) ? m * m * std::sqrt(m) : T(0));
    T transition = T(0);
    if (delta > dy) {
      const T x = std::min(std::max(delta, dy), dp);
      transition = primitive(e, x, logs.clipped(x, delta)) - primitive(e, dy, logs.delta_y);
    }
    const T beyond = std::max(delta, dp);
    const T linear = delta > dp ? T(0.5) * stiffness[e] * (beyond * beyond - dp * dp)
                                      + linear_scale[e] * c2[e] * (beyond - dp) : T(0);
    return hertz_part + transition + linear;
  }
  // the cotangents of work(e, delta) for its cotangent g_work, added to g_delta and to g (the 12 parameters), with
  // the logarithms of ``logs`` (those work took)
  void work_vjp(int64_t e, T delta, T g_work, T& g_delta, T* g, Logs& logs) const {
    const T dy = delta_y[e], dp = delta_p[e];
    const T m = std::min(delta, dy);
    g[0] += g_work * T(0.4) * (m > T(0) ? m * m * std::sqrt(m) : T(0));
    split(delta, dy, m > T(0) ? g_work * hertz[e] * m * std::sqrt(m) : T(0), g_delta, g[1], false);
    if (delta > dy) {  // G(clip(delta, delta_y, delta_p)) - G(delta_y), G' = alpha x + beta x ln x
      const T x = std::min(delta, dp), lx = Logs::of(logs.clipped(x, delta), x);
      const T ly = Logs::of(logs.delta_y, dy);
      split(delta, dp, g_work * (alpha[e] * x + beta[e] * x * lx), g_delta, g[2], false);
      g[1] -= g_work * (alpha[e] * dy + beta[e] * dy * ly);
      g[3] += g_work * (x * x - dy * dy) / T(2);
      g[4] += g_work * (x * x * (lx / T(2) - T(0.25)) - dy * dy * (ly / T(2) - T(0.25)));
    }
    if (delta > dp) {
      g_delta += g_work * (stiffness[e] * delta + linear_scale[e] * c2[e]);
      g[2] -= g_work * (stiffness[e] * dp + linear_scale[e] * c2[e]);
      g[11] += g_work * T(0.5) * (delta * delta - dp * dp);
      g[5] += g_work * c2[e] * (delta - dp);
      g[7] += g_work * linear_scale[e] * (delta - dp);
    }
  }
  // the cotangent g of min(x, y) (larger: max) sent to x or y, half each at a tie (JAX's minimum and maximum)
  static void split(T x, T y, T g, T& g_x, T& g_y, bool larger) {
    if (x == y) {
      g_x += T(0.5) * g;
      g_y += T(0.5) * g;
    } else if ((x < y) != larger) {
      g_x += g;
    } else {
      g_y += g;
    }
  }
};

template <typename T>
inline T pow25(T x) {
  return x > T(0) ? x * x * std::sqrt(x) : T(0);
}

// The largest overlap within the step from (y0, d0) at its start to (y1, d1) at its end: the maximum of their Hermite
// cubic (gcjax._integrate.hermite_peak, the same arithmetic: the stationary point s where the slope turns from
// rising to falling, else the larger end), branch-free.
template <typename T>
struct Peak {
  T value, s;
  bool interior;
};

template <typename T>
inline Peak<T> hermite_max(T y0, T d0, T y1, T d1, T h) {
  const T c1 = h * d0, c2 = T(3) * (y1 - y0) - h * (T(2) * d0 + d1), c3 = T(2) * (y0 - y1) + h * (d0 + d1);
  T a = T(3) * c3, b = T(2) * c2, q = c1;
  const T largest = std::max(std::max(std::abs(a), std::abs(b)), std::abs(q));
  const bool resolved = largest > std::sqrt(std::numeric_limits<T>::min());
  const T scale = resolved ? largest : T(1);
  a = a / scale;
  b = b / scale;
  q = q / scale;
  const T disc = b * b - T(4) * a * q;
  const T root = disc > T(0) ? std::sqrt(disc > T(0) ? disc : T(1)) : T(0);
  const T denominator = root - b;
  const bool interior = resolved & (d0 > T(0)) & (d1 <= T(0)) & (denominator > T(0));
  const T s = std::min(std::max(T(2) * q / (interior ? denominator : T(1)), T(0)), T(1));
  const T end = y1 >= y0 ? y1 : y0;
  return {interior ? y0 + s * (c1 + s * (c2 + s * c3)) : end, s, interior};
}

template <typename T>
inline T hermite_peak(T y0, T d0, T y1, T d1, T h) {
  return hermite_max(y0, d0, y1, d1, h).value;
}

// Bond e's history grown to the in-step ``peak``: delta_max, F_max = F_load(peak) where it grew, and where it grew
// beyond first yield the unloading curve (k_un, delta_r) and, given ``new_dissipated``, the plastic work W_load -
// stored energy; elsewhere the carried values (the new arrays may be the old ones' buffers: each bond's entries are
// read before they are written).
template <typename T>
inline void grow_bond(const Law<T>& law, bool guard, int64_t e, T peak, const T* delta_max, const T* force_max,
                      const T* k_un, const T* delta_r, const T* dissipated, T* new_delta_max, T* new_force_max,
                      T* new_k_un, T* new_delta_r, T* new_dissipated) {
  const bool grew = peak > delta_max[e];
  const T dmax = grew ? peak : delta_max[e];
  typename Law<T>::Logs logs;
  const T fmax = grew ? law.loading(e, peak, logs) : force_max[e];
  new_delta_max[e] = dmax;
  new_force_max[e] = fmax;
  if (!(grew && dmax > law.delta_y[e])) {
    new_k_un[e] = k_un[e];
    new_delta_r[e] = delta_r[e];
    if (new_dissipated) new_dissipated[e] = dissipated[e];
    return;
  }
  const auto q = law.curve(e, dmax, fmax, guard, new_dissipated != nullptr, logs);
  new_k_un[e] = q.k;
  new_delta_r[e] = q.dr;
  if (new_dissipated) {
    const T floor = T(0.4) * q.k * pow25(-q.dr);
    const T stored = dmax > std::max(q.dr, T(0)) ? T(0.4) * q.k * pow25(dmax - q.dr) - floor : T(0);
    new_dissipated[e] = q.work - stored;
  }
}

template <typename T>
void history_pass(ffi::ThreadPool& pool, int64_t b, const T* delta, const T* rate, const T* last_delta,
                  const T* last_rate, bool started, T dt, const T* delta_max, const T* force_max,
                  const T* k_un, const T* delta_r, const T* dissipated, const Law<T>& law, bool guard, T* out_peak,
                  T* new_delta_max, T* new_force_max, T* new_k_un, T* new_delta_r, T* new_dissipated,
                  T* new_last_delta, T* new_last_rate) {
  in_chunks(pool, b, [&](int64_t begin, int64_t end) {
    {
      const T* __restrict y0 = last_delta;
      const T* __restrict d0 = last_rate;
      const T* __restrict y1 = delta;
      const T* __restrict d1 = rate;
      T* __restrict peak = out_peak;
      if (started)  // the in-step peak of the step that ended now (vectorised); the sample itself at the first step
        for (int64_t e = begin; e < end; ++e) peak[e] = hermite_peak(y0[e], d0[e], y1[e], d1[e], dt);
      else
        for (int64_t e = begin; e < end; ++e) peak[e] = y1[e];
    }
    // the next step's start samples: these samples, written over the last ones once read (in place, so that the
    // step's carry holds them without a copy)
    std::copy(delta + begin, delta + end, new_last_delta + begin);
    std::copy(rate + begin, rate + end, new_last_rate + begin);
    for (int64_t e = begin; e < end; ++e)
      grow_bond(law, guard, e, out_peak[e], delta_max, force_max, k_un, delta_r, dissipated, new_delta_max,
                new_force_max, new_k_un, new_delta_r, new_dissipated);
  });
}

// The history grown in a step's first stage (table::rk4's hook, the table_history_rk4 handler): for a chunk of the
// bond pass, between its geometry (overlaps delta, normals n = d / |d|) and its law, each bond's overlap rate
// -(v_j - v_i).n (kinematics_chunk's arithmetic), the in-step peak of the step that ended and the samples
// kept for the next (history_pass's) and the history grown to the peak (grow_bond), so that the law reads the grown
// history: the kinematics, history and table passes of a step in one pass, with their results.
template <typename T>
struct HistoryGrowth {
  const Law<T>& law;
  bool guard, started;
  T dt;
  const T* v;
  const int32_t *bond_i, *bond_j;
  const T *last_delta, *last_rate, *delta_max, *force_max, *k_un, *delta_r, *dissipated;
  T *peak, *new_last_delta, *new_last_rate, *new_delta_max, *new_force_max, *new_k_un, *new_delta_r,
      *new_dissipated;  // new_dissipated: nullptr without the plastic work

  void operator()(int64_t begin, int64_t m, const T* delta, const T* nx, const T* ny, const T* nz) const {
    alignas(64) T rate[kChunk];
    for (int64_t k = 0; k < m; ++k) {
      const int64_t i = bond_i[begin + k], j = bond_j[begin + k];
      const T dv0 = v[3 * j] - v[3 * i], dv1 = v[3 * j + 1] - v[3 * i + 1], dv2 = v[3 * j + 2] - v[3 * i + 2];
      rate[k] = -(dv0 * nx[k] + dv1 * ny[k] + dv2 * nz[k]);
    }
    grow(begin, m, delta, rate);
  }

  // bonds begin..begin + m: the in-step peaks from the last samples and these (overlaps delta, rates rate), these
  // kept for the next step, the history grown to the peaks
  void grow(int64_t begin, int64_t m, const T* delta, const T* rate) const {
    T* __restrict out = peak + begin;
    if (started)
      for (int64_t k = 0; k < m; ++k)
        out[k] = hermite_peak(last_delta[begin + k], last_rate[begin + k], delta[k], rate[k], dt);
    else
      std::copy(delta, delta + m, out);
    std::copy(delta, delta + m, new_last_delta + begin);  // after the peaks read the last samples (in place)
    std::copy(rate, rate + m, new_last_rate + begin);
    for (int64_t e = begin; e < begin + m; ++e)
      grow_bond(law, guard, e, peak[e], delta_max, force_max, k_un, delta_r, dissipated, new_delta_max,
                new_force_max, new_k_un, new_delta_r, new_dissipated);
  }
};

// The history grown in a collinear chain's first stage (chain::rk4's hook, the chain_history_rk4 handler): for a
// block of the chain's bonds, from its overlaps, each bond's overlap rate -(v_k+1 - v_k) s (the axial path's
// gcjax._rollout._bond_rates, the normal the sign s of d0_z) and HistoryGrowth's peaks, samples and growth.
template <typename T>
struct ChainHistoryGrowth {
  const HistoryGrowth<T>& growth;
  T sign;

  void operator()(int64_t begin, int64_t bonds, const T* delta) const {
    alignas(64) T rate[kChunk];
    const T* __restrict v = growth.v + begin;
    for (int64_t k = 0; k < bonds; ++k) rate[k] = -((v[k + 1] - v[k]) * sign);
    growth.grow(begin, bonds, delta, rate);
  }
};

// The cotangents of the exact virgin loading curve's operands (virgin_loading; delta > 0) for the cotangent g of its
// value, added to g_delta and to g (hertz, delta_y, delta_p, alpha, beta, linear_scale, two_radius, c2): none to
// the switch points, where the branches are selected, not blended.
template <typename T, typename P>
inline void virgin_loading_vjp(const P& p, int64_t e, T delta, T g, T& g_delta, T* g_law, T& log_delta) {
  if (delta < p.delta_y[e]) {
    g_delta += g * p.hertz[e] * T(1.5) * std::sqrt(delta);
    g_law[0] += g * pow15(delta);
  } else if (delta < p.delta_p[e]) {
    const T lg = HistoryLogs<T>::of(log_delta, delta);
    g_delta += g * (p.alpha[e] + p.beta[e] * lg + p.beta[e]);
    g_law[3] += g * delta;
    g_law[4] += g * delta * lg;
  } else {
    g_delta += g * p.linear_scale[e] * p.two_radius[e];
    g_law[5] += g * (p.two_radius[e] * delta + p.c2[e]);
    g_law[6] += g * p.linear_scale[e] * delta;
    g_law[7] += g * p.linear_scale[e];
  }
}

// The history kernel's reverse pass at bond e (the smoothed law's for c > 0, else the exact law's; the derivative of
// gcjax._rollout._kernel_history's reference, the Hermite peak's at its fixed s): for the cotangents g of (peak,
// delta_max, force_max, k_un, delta_r, dissipated) after the step, out (22 arrays) gets those of delta, rate,
// last_delta, last_rate, dt (the bond's share), delta_max, force_max, k_un, delta_r, dissipated before it and of the
// law's 12 parameters (the grown_history handler's argument order).
template <typename T>
void history_vjp(const Law<T>& law, int64_t e, T y1, T d1, T y0, T d0, bool started, T h, T delta_max, T force_max,
                 bool guard, bool dissipation, const T* g, T* const* out) {
  constexpr T kYieldPressure = Law<T>::kYieldPressure, kPi = Law<T>::kPi;
  T bar[22] = {};
  T* g_law = bar + 10;
  const Peak<T> p = started ? hermite_max(y0, d0, y1, d1, h) : Peak<T>{y1, T(0), false};
  const T peak = p.value;
  const bool grew = peak > delta_max;
  const T dmax = grew ? peak : delta_max;
  // the smoothed loading curve's terms at a grown peak, evaluated once for F_max and its reverse pass
  const bool smoothed_peak = grew && peak > T(0) && law.c != T(0);
  const Loading<T> loading = smoothed_peak ? smoothed_loading(law, e, peak, law.c) : Loading<T>{};
  typename Law<T>::Logs logs;
  if (smoothed_peak) logs.took(loading, peak);
  const T fmax = !grew ? force_max : smoothed_peak ? loading.load : law.loading(e, peak, logs);
  T g_peak = g[0], g_dmax = g[1], g_fmax = g[2];
  if (grew && dmax > law.delta_y[e]) {  // the curve (and plastic work) of the grown history
    const auto q = law.curve(e, dmax, fmax, guard, dissipation, logs);
    const T f = q.f, p_y = q.p_y, area = q.area, a_p = q.a_p, shift = q.shift, dr1 = q.dr1, work = q.work;
    const T dr2 = q.dr2, dr = q.dr, gap = q.gap, width = q.width, w15 = q.w15, k = q.k;
    T g_k = g[3], g_dr = g[4], g_work = T(0), g_d = T(0), g_f = T(0);
    if (dissipation) {  // W_p = W_load(delta_max) - 0.4 k ((delta_max - dr)^(5/2) - (-dr)^(5/2)_+)
      g_work += g[5];
      if (dmax > std::max(dr, T(0))) {
        const T x = dmax - dr, x15 = x * std::sqrt(x), floor15 = -dr > T(0) ? -dr * std::sqrt(-dr) : T(0);
        g_k -= g[5] * T(0.4) * (pow25(x) - pow25(-dr));
        g_d -= g[5] * k * x15;
        g_dr -= g[5] * (k * floor15 - k * x15);
      }
    }
    g_f += g_k / w15;  // k = f / width^(3/2)
    if (gap > T(0)) {
      const T g_width = T(-1.5) * g_k * k / width;
      g_d += g_width;
      g_dr -= g_width;
    }
    T g_dr1 = T(0), g_dr2 = T(0);
    if (guard)
      Law<T>::split(dr1, dr2, g_dr, g_dr1, g_dr2, true);
    else
      g_dr1 = g_dr;
    g_d += g_dr2 + g_dr1;  // dr2 = delta_max - 2.5 W / f; dr1 = delta_max - 3 f / (4 E* a_p)
    g_work -= T(2.5) * g_dr2 / f;
    g_f += T(2.5) * g_dr2 * work / (f * f) - g_dr1 * T(3) / (T(4) * law.modulus[e] * a_p);
    g_law[10] += g_dr1 * shift / law.modulus[e];
    const T g_area = g_dr1 * shift / a_p / (T(2) * a_p);  // a_p = sqrt((2 f + F_y) / (2 pi p_y))
    g_f += g_area / (kPi * p_y);
    g_law[8] += g_area / (T(2) * kPi * p_y);
    g_law[9] -= kYieldPressure * g_area * area / p_y;
    if (guard || dissipation) law.work_vjp(e, dmax, g_work, g_d, g_law, logs);
    g_dmax += g_d;
    if (fmax > T(0)) g_fmax += g_f;
  } else {  // the curve carried
    bar[7] = g[3];
    bar[8] = g[4];
    bar[9] = g[5];
  }
  if (grew) {  // delta_max <- peak, F_max <- F_load(peak)
    g_peak += g_dmax;
    if (smoothed_peak)
      smoothed_loading_vjp(law, e, peak, loading, g_fmax, g_peak, g_law);
    else if (peak > T(0))
      virgin_loading_vjp(law, e, peak, g_fmax, g_peak, g_law, logs.delta);
  } else {
    bar[5] = g_dmax;
    bar[6] = g_fmax;
  }
  if (!started) {
    bar[0] = g_peak;
  } else if (p.interior) {  // y0 + s c1 + s^2 c2 + s^3 c3 at the fixed s
    const T s = p.s, s2 = s * s, s3 = s2 * s;
    bar[2] = g_peak * (T(1) - T(3) * s2 + T(2) * s3);
    bar[3] = g_peak * h * (s - T(2) * s2 + s3);
    bar[0] = g_peak * (T(3) * s2 - T(2) * s3);
    bar[1] = g_peak * h * (s3 - s2);
    bar[4] = g_peak * (d0 * s - (T(2) * d0 + d1) * s2 + (d0 + d1) * s3);
  } else {
    bar[y1 >= y0 ? 0 : 2] = g_peak;
  }
  for (int k = 0; k < 22; ++k) out[k][e] = bar[k];
}

// history_vjp for the bonds begin..end whose history did not grow (their in-step peak not above delta_max): the
// cotangents of the carried delta_max, F_max, curve and work pass through, the peak's goes to the samples of the
// Hermite cubic at its fixed s, the law's parameters get none; in one straight-line loop g++ vectorises (the same
// arithmetic as history_vjp there). grew[e - begin]: 1 where the history grew (its 22 entries left to history_vjp),
// else 0. ``in`` and ``out``: grown_history_vjp's operands and results.
template <bool kStarted, typename T>
void carried_history_vjp(int64_t begin, int64_t end, const T* const* in, T h, T* const* out, T* __restrict grew) {
  const T *__restrict y1 = in[0], *__restrict d1 = in[1], *__restrict y0 = in[2], *__restrict d0 = in[3];
  const T *__restrict delta_max = in[6], *__restrict g_peak = in[23], *__restrict g_dmax = in[24];
  const T *__restrict g_fmax = in[25], *__restrict g_k = in[26], *__restrict g_dr = in[27], *__restrict g_w = in[28];
  T *__restrict o0 = out[0], *__restrict o1 = out[1], *__restrict o2 = out[2], *__restrict o3 = out[3];
  T *__restrict o4 = out[4], *__restrict o5 = out[5], *__restrict o6 = out[6], *__restrict o7 = out[7];
  T *__restrict o8 = out[8], *__restrict o9 = out[9];
#pragma GCC ivdep
  for (int64_t e = begin; e < end; ++e) {
    const Peak<T> p = kStarted ? hermite_max(y0[e], d0[e], y1[e], d1[e], h) : Peak<T>{y1[e], T(0), false};
    grew[e - begin] = p.value > delta_max[e] ? T(1) : T(0);
    const T g = g_peak[e], s = p.s, s2 = s * s, s3 = s2 * s;
    const bool interior = kStarted && p.interior, rising = y1[e] >= y0[e];
    const T at_end = rising ? g : T(0), at_start = rising ? T(0) : g;
    o0[e] = !kStarted ? g : interior ? g * (T(3) * s2 - T(2) * s3) : at_end;
    o1[e] = interior ? g * h * (s3 - s2) : T(0);
    o2[e] = interior ? g * (T(1) - T(3) * s2 + T(2) * s3) : kStarted ? at_start : T(0);
    o3[e] = interior ? g * h * (s - T(2) * s2 + s3) : T(0);
    o4[e] = interior ? g * (d0[e] * s - (T(2) * d0[e] + d1[e]) * s2 + (d0[e] + d1[e]) * s3) : T(0);
    o5[e] = g_dmax[e];
    o6[e] = g_fmax[e];
    o7[e] = g_k[e];
    o8[e] = g_dr[e];
    o9[e] = g_w[e];
  }
  for (int k = 10; k < 22; ++k) std::fill(out[k] + begin, out[k] + end, T(0));
}

template <ffi::DataType DT>
using Buf = ffi::Buffer<DT>;

// The bond pass's handlers' operands and results: the geometry, each bond's overlap limit (read with
// ``with_ratio``), the force sums, bond forces, overlaps and the largest overlap ratio (0 without ``with_ratio``).
template <ffi::DataType DT>
struct BondPass {
  ffi::ThreadPool& pool;
  Buf<DT>&u, &d0, &d0_norm, &gap0, &signs, &limit;
  Buf<ffi::S32>&bond_i, &bond_j, &table;
  ffi::ResultBuffer<DT>&force, &bond_force, &overlap, &ratio;

  template <typename Law>
  void run(const Law& law, bool with_ratio) {
    ratio->typed_data()[0] = 0;
    bond_pass(pool, u.dimensions()[0], bond_i.dimensions()[0], table.dimensions()[1], u.typed_data(),
              bond_i.typed_data(), bond_j.typed_data(), d0.typed_data(), d0_norm.typed_data(), gap0.typed_data(),
              table.typed_data(), signs.typed_data(), law, force->typed_data(), bond_force->typed_data(),
              overlap->typed_data(), with_ratio ? limit.typed_data() : nullptr, ratio->typed_data());
  }
};

// The exact plastic law over the bonds' operands (the bond pass, and the law alone on the structured paths).
template <ffi::DataType DT>
Plastic<ffi::NativeType<DT>> plastic(Buf<DT>& hertz, Buf<DT>& delta_y, Buf<DT>& delta_p, Buf<DT>& alpha,
                                     Buf<DT>& beta, Buf<DT>& linear_scale, Buf<DT>& two_radius, Buf<DT>& c2,
                                     Buf<DT>& delta_max, Buf<DT>& k_un, Buf<DT>& delta_r) {
  return {hertz.typed_data(), delta_y.typed_data(), delta_p.typed_data(), alpha.typed_data(), beta.typed_data(),
          linear_scale.typed_data(), two_radius.typed_data(), c2.typed_data(), delta_max.typed_data(),
          k_un.typed_data(), delta_r.typed_data()};
}

// The eleven per-bond operands of the plastic laws (Plastic's and Law's first fields, GCJAX_PLASTIC_OPERANDS's
// buffers) as handler parameters, and as the arguments of plastic() and smoothed().
#define GCJAX_PLASTIC_PARAMETERS                                                                                     \
  Buf<DT> hertz, Buf<DT> delta_y, Buf<DT> delta_p, Buf<DT> alpha, Buf<DT> beta, Buf<DT> linear_scale,                \
      Buf<DT> two_radius, Buf<DT> c2, Buf<DT> delta_max, Buf<DT> k_un, Buf<DT> delta_r
#define GCJAX_PLASTIC_ARGUMENTS \
  hertz, delta_y, delta_p, alpha, beta, linear_scale, two_radius, c2, delta_max, k_un, delta_r

template <ffi::DataType DT>
ffi::Error hertz_forces(ffi::ThreadPool pool, Buf<DT> u, Buf<ffi::S32> bond_i, Buf<ffi::S32> bond_j, Buf<DT> d0,
                        Buf<DT> d0_norm, Buf<DT> gap0, Buf<ffi::S32> table, Buf<DT> signs, Buf<DT> hertz,
                        Buf<DT> limit, ffi::ResultBuffer<DT> force, ffi::ResultBuffer<DT> bond_force,
                        ffi::ResultBuffer<DT> overlap, ffi::ResultBuffer<DT> ratio, bool with_ratio) {
  BondPass<DT>{pool, u, d0, d0_norm, gap0, signs, limit, bond_i, bond_j, table, force, bond_force, overlap, ratio}
      .run(Hertz<ffi::NativeType<DT>>{hertz.typed_data()}, with_ratio);
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error plastic_forces(ffi::ThreadPool pool, Buf<DT> u, Buf<ffi::S32> bond_i, Buf<ffi::S32> bond_j, Buf<DT> d0,
                          Buf<DT> d0_norm, Buf<DT> gap0, Buf<ffi::S32> table, Buf<DT> signs, GCJAX_PLASTIC_PARAMETERS,
                          Buf<DT> limit, ffi::ResultBuffer<DT> force, ffi::ResultBuffer<DT> bond_force,
                          ffi::ResultBuffer<DT> overlap, ffi::ResultBuffer<DT> ratio, bool with_ratio) {
  BondPass<DT>{pool, u, d0, d0_norm, gap0, signs, limit, bond_i, bond_j, table, force, bond_force, overlap, ratio}
      .run(plastic<DT>(GCJAX_PLASTIC_ARGUMENTS), with_ratio);
  return ffi::Error::Success();
}

// The guard's state before the step (Watch) from the energy given E_0 and the loads' work W so far (()), the guard's
// error (step, code, index: (3,), a code other than 0 once the run has stopped) and the bound's factor K (an
// attribute).
template <ffi::DataType DT>
Watch<ffi::NativeType<DT>> watch(Buf<DT>& energy0, Buf<DT>& work, Buf<ffi::S32>& error, double factor) {
  return {energy0.typed_data()[0], work.typed_data()[0], ffi::NativeType<DT>(factor), error.typed_data()[1] != 0};
}

// A collinear chain's RK4 step under ``law`` (chain::rk4): u, v (N, 1), the load (N, 1; unread without
// with_load), the masses (N,), dt (), gap0 (B,), each bond's overlap limit (B,), the guard's energy given and loads'
// work before the step (()) and its error (3,); returns the bond forces (B,) and force sums (N, 1) at the step's
// start, the new (u, v) (guard_step), the guard's measures (the largest overlap ratio, the kinetic energy: ()), the
// loads' work after the step (()) and the offender's candidates (3,).
template <ffi::DataType DT>
struct ChainStep {
  Buf<DT> &u, &v, &load, &mass, &dt, &gap0, &limit, &energy0, &work;
  Buf<ffi::S32>& error;
  ffi::ResultBuffer<DT> &first_bond_force, &first_force, &u_new, &v_new, &ratio, &kinetic, &work_after;
  ffi::ResultBuffer<ffi::S32>& candidates;

  template <typename Law, typename Grow = NoGrowth>
  void run(const Law& law, bool with_load, double sign, double kinetic_bound, const Grow& grow = Grow{}) {
    using T = ffi::NativeType<DT>;
    const auto step = with_load ? chain::rk4<true, T, Law, Grow> : chain::rk4<false, T, Law, Grow>;
    step(u.dimensions()[0], u.typed_data(), v.typed_data(), load.typed_data(), mass.typed_data(),
         dt.typed_data()[0], gap0.typed_data(), T(sign), limit.typed_data(), law, first_bond_force->typed_data(),
         first_force->typed_data(), u_new->typed_data(), v_new->typed_data(), ratio->typed_data(),
         kinetic->typed_data(), watch(energy0, work, error, kinetic_bound), work_after->typed_data(),
         candidates->typed_data(), grow);
  }
};

#define GCJAX_CHAIN_STEP_PARAMETERS                                                                                  \
  Buf<DT> u, Buf<DT> v, Buf<DT> load, Buf<DT> mass, Buf<DT> dt, Buf<DT> gap0, Buf<DT> limit, Buf<DT> energy0,        \
      Buf<DT> work, Buf<ffi::S32> error
#define GCJAX_CHAIN_STEP_RESULTS                                                                                     \
  ffi::ResultBuffer<DT> first_bond_force, ffi::ResultBuffer<DT> first_force, ffi::ResultBuffer<DT> u_new,           \
      ffi::ResultBuffer<DT> v_new, ffi::ResultBuffer<DT> ratio, ffi::ResultBuffer<DT> kinetic,                       \
      ffi::ResultBuffer<DT> work_after, ffi::ResultBuffer<ffi::S32> candidates, bool with_load, double sign,           \
      double kinetic_bound
#define GCJAX_CHAIN_STEP(...)                                                                                        \
  ChainStep<DT>{u, v, load, mass, dt, gap0, limit, energy0, work, error, first_bond_force, first_force, u_new,      \
                v_new, ratio, kinetic, work_after, candidates}                                                        \
      .run(__VA_ARGS__, with_load, sign, kinetic_bound)

template <ffi::DataType DT>
ffi::Error chain_hertz_rk4(GCJAX_CHAIN_STEP_PARAMETERS, Buf<DT> hertz, GCJAX_CHAIN_STEP_RESULTS) {
  GCJAX_CHAIN_STEP(Hertz<ffi::NativeType<DT>>{hertz.typed_data()});
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error chain_plastic_rk4(GCJAX_CHAIN_STEP_PARAMETERS, GCJAX_PLASTIC_PARAMETERS, GCJAX_CHAIN_STEP_RESULTS) {
  GCJAX_CHAIN_STEP(plastic<DT>(GCJAX_PLASTIC_ARGUMENTS));
  return ffi::Error::Success();
}

// The bond table's RK4 step under ``law`` (table::rk4): u, v (N, 3), the load (N, 3; unread without with_load),
// the masses (N,), dt (), the bond geometry and slot table, each bond's overlap limit (B,), the guard's energy given
// and loads' work before the step (()) and its error (3,); returns the bond forces, force sums and overlaps at the
// step's start, the new (u, v) (guard_step), the guard's measures (the largest overlap ratio, the kinetic energy: ()),
// the loads' work after the step (()) and the offender's candidates (3,).
template <ffi::DataType DT>
struct TableStep {
  ffi::ThreadPool& pool;
  Buf<DT> &u, &v, &load, &mass, &dt;
  Buf<ffi::S32> &bond_i, &bond_j;
  Buf<DT> &d0, &d0_norm, &gap0;
  Buf<ffi::S32>& table;
  Buf<DT> &signs, &limit, &energy0, &work;
  Buf<ffi::S32>& error;
  ffi::ResultBuffer<DT> &first_bond_force, &first_force, &first_overlap, &u_new, &v_new, &ratio, &kinetic, &work_after;
  ffi::ResultBuffer<ffi::S32>& candidates;

  template <typename Law, typename Grow = NoGrowth>
  void run(const Law& law, bool with_load, double kinetic_bound, const Grow& grow = Grow{}) {
    using T = ffi::NativeType<DT>;
    const auto step = with_load ? table::rk4<true, T, Law, Grow> : table::rk4<false, T, Law, Grow>;
    step(pool, u.dimensions()[0], bond_i.dimensions()[0], table.dimensions()[1], u.typed_data(), v.typed_data(),
         load.typed_data(), mass.typed_data(), dt.typed_data()[0], bond_i.typed_data(), bond_j.typed_data(),
         d0.typed_data(), d0_norm.typed_data(), gap0.typed_data(), table.typed_data(), signs.typed_data(),
         limit.typed_data(), law, first_bond_force->typed_data(), first_force->typed_data(),
         first_overlap->typed_data(), u_new->typed_data(), v_new->typed_data(), ratio->typed_data(),
         kinetic->typed_data(), watch(energy0, work, error, kinetic_bound), work_after->typed_data(),
         candidates->typed_data(), grow);
  }
};

#define GCJAX_TABLE_STEP_PARAMETERS                                                                                  \
  ffi::ThreadPool pool, Buf<DT> u, Buf<DT> v, Buf<DT> load, Buf<DT> mass, Buf<DT> dt, Buf<ffi::S32> bond_i,          \
      Buf<ffi::S32> bond_j, Buf<DT> d0, Buf<DT> d0_norm, Buf<DT> gap0, Buf<ffi::S32> table, Buf<DT> signs,           \
      Buf<DT> limit, Buf<DT> energy0, Buf<DT> work, Buf<ffi::S32> error
#define GCJAX_TABLE_STEP_RESULTS                                                                                     \
  ffi::ResultBuffer<DT> first_bond_force, ffi::ResultBuffer<DT> first_force, ffi::ResultBuffer<DT> first_overlap,   \
      ffi::ResultBuffer<DT> u_new, ffi::ResultBuffer<DT> v_new, ffi::ResultBuffer<DT> ratio,                         \
      ffi::ResultBuffer<DT> kinetic, ffi::ResultBuffer<DT> work_after, ffi::ResultBuffer<ffi::S32> candidates,        \
      bool with_load, double kinetic_bound
#define GCJAX_TABLE_STEP(...)                                                                                        \
  TableStep<DT>{pool, u, v, load, mass, dt, bond_i, bond_j, d0, d0_norm, gap0, table, signs, limit, energy0, work,  \
                error, first_bond_force, first_force, first_overlap, u_new, v_new, ratio, kinetic, work_after,       \
                candidates}                                                                                          \
      .run(__VA_ARGS__, with_load, kinetic_bound)

template <ffi::DataType DT>
ffi::Error table_hertz_rk4(GCJAX_TABLE_STEP_PARAMETERS, Buf<DT> hertz, GCJAX_TABLE_STEP_RESULTS) {
  GCJAX_TABLE_STEP(Hertz<ffi::NativeType<DT>>{hertz.typed_data()});
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error table_plastic_rk4(GCJAX_TABLE_STEP_PARAMETERS, GCJAX_PLASTIC_PARAMETERS, GCJAX_TABLE_STEP_RESULTS) {
  GCJAX_TABLE_STEP(plastic<DT>(GCJAX_PLASTIC_ARGUMENTS));
  return ffi::Error::Success();
}

// The operands and results of a step that grows the bonds' history in its first stage (table_history_rk4,
// chain_history_rk4): after the exact law's (delta_max, k_un, delta_r: the history before the step), the history
// law's four more (F_y, sigma_y, E*, stiffness), the last step's samples (overlaps and rates), started (()), F_max
// and the plastic work (unread without with_dissipation); after the step's results, the in-step peaks, the grown
// delta_max, F_max, k_un, delta_r and plastic work (zeros without it), and this step's samples.
#define GCJAX_HISTORY_STEP_PARAMETERS                                                                                \
  Buf<DT> force_y, Buf<DT> yield_stress, Buf<DT> modulus, Buf<DT> stiffness, Buf<DT> last_delta,                    \
      Buf<DT> last_rate, ffi::Buffer<ffi::S32, 0> started, Buf<DT> force_max, Buf<DT> dissipated
#define GCJAX_HISTORY_STEP_RESULTS                                                                                   \
  ffi::ResultBuffer<DT> peak, ffi::ResultBuffer<DT> new_delta_max, ffi::ResultBuffer<DT> new_force_max,             \
      ffi::ResultBuffer<DT> new_k_un, ffi::ResultBuffer<DT> new_delta_r, ffi::ResultBuffer<DT> new_dissipated,       \
      ffi::ResultBuffer<DT> new_last_delta, ffi::ResultBuffer<DT> new_last_rate
#define GCJAX_HISTORY_STEP_ARGUMENTS                                                                                 \
  GCJAX_PLASTIC_ARGUMENTS, force_y, yield_stress, modulus, stiffness, last_delta, last_rate, started, force_max,     \
      dissipated, peak, new_delta_max, new_force_max, new_k_un, new_delta_r, new_dissipated, new_last_delta,       \
      new_last_rate

// Runs ``step(law, growth)`` with the step's exact law on the grown history and the HistoryGrowth that grows it (v:
// the velocities; bond_i, bond_j: the bonds' particles, unread by a chain's), then zeros the plastic work without it.
template <ffi::DataType DT, typename Step>
void grown_in_the_step(GCJAX_PLASTIC_PARAMETERS, GCJAX_HISTORY_STEP_PARAMETERS, GCJAX_HISTORY_STEP_RESULTS,
                       ffi::NativeType<DT> dt, const ffi::NativeType<DT>* v, const int32_t* bond_i,
                       const int32_t* bond_j, int64_t bonds, bool guard, bool with_dissipation, const Step& step) {
  using T = ffi::NativeType<DT>;
  const Law<T> history_law{hertz.typed_data(), delta_y.typed_data(), delta_p.typed_data(), alpha.typed_data(),
                           beta.typed_data(), linear_scale.typed_data(), two_radius.typed_data(), c2.typed_data(),
                           force_y.typed_data(), yield_stress.typed_data(), modulus.typed_data(),
                           stiffness.typed_data(), T(0)};
  const HistoryGrowth<T> growth{history_law, guard, started.typed_data()[0] != 0, dt, v, bond_i, bond_j,
                                last_delta.typed_data(), last_rate.typed_data(), delta_max.typed_data(),
                                force_max.typed_data(), k_un.typed_data(), delta_r.typed_data(),
                                dissipated.typed_data(), peak->typed_data(), new_last_delta->typed_data(),
                                new_last_rate->typed_data(), new_delta_max->typed_data(), new_force_max->typed_data(),
                                new_k_un->typed_data(), new_delta_r->typed_data(),
                                with_dissipation ? new_dissipated->typed_data() : nullptr};
  const Plastic<T> law{hertz.typed_data(), delta_y.typed_data(), delta_p.typed_data(), alpha.typed_data(),
                       beta.typed_data(), linear_scale.typed_data(), two_radius.typed_data(), c2.typed_data(),
                       new_delta_max->typed_data(), new_k_un->typed_data(), new_delta_r->typed_data()};
  step(law, growth);
  if (!with_dissipation) std::fill(new_dissipated->typed_data(), new_dissipated->typed_data() + bonds, T(0));
}

// The exact plastic law's table step that grows the history in its first stage (HistoryGrowth): the operands of
// table_plastic_rk4, then the history's (GCJAX_HISTORY_STEP_PARAMETERS); returns table_plastic_rk4's results, then
// the history's. The step's law reads the grown history.
template <ffi::DataType DT>
ffi::Error table_history_rk4(GCJAX_TABLE_STEP_PARAMETERS, GCJAX_PLASTIC_PARAMETERS, GCJAX_HISTORY_STEP_PARAMETERS,
                             ffi::ResultBuffer<DT> first_bond_force, ffi::ResultBuffer<DT> first_force,
                             ffi::ResultBuffer<DT> first_overlap, ffi::ResultBuffer<DT> u_new,
                             ffi::ResultBuffer<DT> v_new, ffi::ResultBuffer<DT> ratio, ffi::ResultBuffer<DT> kinetic,
                             ffi::ResultBuffer<DT> work_after, ffi::ResultBuffer<ffi::S32> candidates,
                             GCJAX_HISTORY_STEP_RESULTS, bool with_load, double kinetic_bound, bool guard,
                             bool with_dissipation) {
  grown_in_the_step<DT>(GCJAX_HISTORY_STEP_ARGUMENTS, dt.typed_data()[0], v.typed_data(), bond_i.typed_data(),
                        bond_j.typed_data(), bond_i.dimensions()[0], guard, with_dissipation,
                        [&](const auto& law, const auto& growth) {
                          TableStep<DT>{pool, u, v, load, mass, dt, bond_i, bond_j, d0, d0_norm, gap0, table,
                                        signs, limit, energy0, work, error, first_bond_force, first_force,
                                        first_overlap, u_new, v_new, ratio, kinetic, work_after, candidates}
                              .run(law, with_load, kinetic_bound, growth);
                        });
  return ffi::Error::Success();
}

// The exact plastic law's chain step that grows the history in its first stage (ChainHistoryGrowth): the operands
// of chain_plastic_rk4, then the history's (GCJAX_HISTORY_STEP_PARAMETERS); returns chain_plastic_rk4's results,
// then the history's. The step's law reads the grown history.
template <ffi::DataType DT>
ffi::Error chain_history_rk4(GCJAX_CHAIN_STEP_PARAMETERS, GCJAX_PLASTIC_PARAMETERS, GCJAX_HISTORY_STEP_PARAMETERS,
                             ffi::ResultBuffer<DT> first_bond_force, ffi::ResultBuffer<DT> first_force,
                             ffi::ResultBuffer<DT> u_new, ffi::ResultBuffer<DT> v_new, ffi::ResultBuffer<DT> ratio,
                             ffi::ResultBuffer<DT> kinetic, ffi::ResultBuffer<DT> work_after,
                             ffi::ResultBuffer<ffi::S32> candidates, GCJAX_HISTORY_STEP_RESULTS, bool with_load,
                             double sign, double kinetic_bound, bool guard, bool with_dissipation) {
  using T = ffi::NativeType<DT>;
  grown_in_the_step<DT>(GCJAX_HISTORY_STEP_ARGUMENTS, dt.typed_data()[0], v.typed_data(), nullptr, nullptr,
                        gap0.dimensions()[0], guard, with_dissipation, [&](const auto& law, const auto& growth) {
                          ChainStep<DT>{u, v, load, mass, dt, gap0, limit, energy0, work, error, first_bond_force,
                                        first_force, u_new, v_new, ratio, kinetic, work_after, candidates}
                              .run(law, with_load, sign, kinetic_bound, ChainHistoryGrowth<T>{growth, T(sign)});
                        });
  return ffi::Error::Success();
}

// The exact plastic law alone on given overlaps (the structured paths, whose slices stay in JAX): the bond forces (B,).
template <ffi::DataType DT>
ffi::Error plastic_law(ffi::ThreadPool pool, Buf<DT> delta, GCJAX_PLASTIC_PARAMETERS,
                       ffi::ResultBuffer<DT> bond_force) {
  using T = ffi::NativeType<DT>;
  const auto law = plastic<DT>(GCJAX_PLASTIC_ARGUMENTS);
  const T* overlap = delta.typed_data();
  T* out = bond_force->typed_data();
  in_chunks(pool, delta.dimensions()[0], [&](int64_t first, int64_t last) {
    for (int64_t begin = first; begin < last; begin += kChunk)
      law.forces(begin, std::min(last - begin, kChunk), overlap + begin, out + begin);
  });
  return ffi::Error::Success();
}

template <ffi::DataType DT>
Smoothed<ffi::NativeType<DT>> smoothed(Buf<DT>& hertz, Buf<DT>& delta_y, Buf<DT>& delta_p, Buf<DT>& alpha,
                                       Buf<DT>& beta, Buf<DT>& linear_scale, Buf<DT>& two_radius, Buf<DT>& c2,
                                       Buf<DT>& delta_max, Buf<DT>& k_un, Buf<DT>& delta_r, double half_width,
                                       double floor) {
  using T = ffi::NativeType<DT>;
  return {hertz.typed_data(), delta_y.typed_data(), delta_p.typed_data(), alpha.typed_data(), beta.typed_data(),
          linear_scale.typed_data(), two_radius.typed_data(), c2.typed_data(), delta_max.typed_data(),
          k_un.typed_data(), delta_r.typed_data(), T(half_width), T(floor)};
}

// The smoothed law alone on given overlaps (the sphere-flat contacts): the forces (B,). Scalar code (a logarithm per
// blended contact): per contact ~3x XLA's vectorised law, but one pass where XLA's reverse pass is ~25.
template <ffi::DataType DT>
ffi::Error smoothed_law(ffi::ThreadPool pool, Buf<DT> delta, GCJAX_PLASTIC_PARAMETERS,
                        ffi::ResultBuffer<DT> bond_force, double half_width, double floor) {
  using T = ffi::NativeType<DT>;
  const auto law = smoothed<DT>(GCJAX_PLASTIC_ARGUMENTS, half_width, floor);
  const T* overlap = delta.typed_data();
  T* out = bond_force->typed_data();
  in_chunks(pool, delta.dimensions()[0], [&](int64_t first, int64_t last) {
    for (int64_t e = first; e < last; ++e) out[e] = law(e, overlap[e]);
  });
  return ffi::Error::Success();
}

// The data of results first..first + n - 1 of a handler bound with RemainingRets, each a buffer of DT, into out;
// the error of the first that is not.
template <ffi::DataType DT>
ffi::Error results(ffi::RemainingRets& rets, size_t first, size_t n, ffi::NativeType<DT>** out) {
  for (size_t k = 0; k < n; ++k) {
    auto buffer = rets.get<Buf<DT>>(first + k);
    if (!buffer.has_value()) return buffer.error();
    out[k] = (*buffer)->typed_data();
  }
  return ffi::Error::Success();
}

// The smoothed law's reverse pass: for the cotangent of the forces (B,), those of delta and its 11 operands (B,).
template <ffi::DataType DT>
ffi::Error smoothed_law_vjp(ffi::ThreadPool pool, Buf<DT> delta, GCJAX_PLASTIC_PARAMETERS, Buf<DT> bar_force,
                            ffi::RemainingRets rets, double half_width, double floor) {
  using T = ffi::NativeType<DT>;
  const auto law = smoothed<DT>(GCJAX_PLASTIC_ARGUMENTS, half_width, floor);
  T* out[12];
  if (auto error = results<DT>(rets, 0, 12, out); error.failure()) return error;
  const T *overlap = delta.typed_data(), *g = bar_force.typed_data();
  in_chunks(pool, delta.dimensions()[0], [&](int64_t first, int64_t last) {
    for (int64_t begin = first; begin < last; begin += kChunk) {
      const int64_t m = std::min(last - begin, kChunk);
      alignas(64) T lanes[Smoothed<T>::kOutputs][kChunk];
      law.vjp_chunk(begin, m, overlap + begin, g + begin, lanes);
      for (int o = 0; o < 12; ++o) std::copy(lanes[o + 1], lanes[o + 1] + m, out[o] + begin);
    }
  });
  return ffi::Error::Success();
}

// The bond pass's reverse pass with the smoothed law in C++ (gcjax._kernel.bond_forces "smoothed"): the geometry,
// the law's 11 operands, the cotangents of the force sums (N, 3), of the bond forces and of the overlaps (B,);
// returns the cotangents of u (N, 3) and of the 11 operands (B,).
template <ffi::DataType DT>
ffi::Error smoothed_push_vjp(ffi::ThreadPool pool, Buf<DT> u, Buf<ffi::S32> bond_i, Buf<ffi::S32> bond_j, Buf<DT> d0,
                             Buf<DT> d0_norm, Buf<DT> gap0, Buf<ffi::S32> table, Buf<DT> signs,
                             GCJAX_PLASTIC_PARAMETERS, Buf<DT> bar_force, Buf<DT> bar_bond_force, Buf<DT> bar_delta,
                             ffi::RemainingRets rets, double half_width, double floor) {
  using T = ffi::NativeType<DT>;
  T* bar_u[1];
  T* bar_law[11];
  if (auto error = results<DT>(rets, 0, 1, bar_u); error.failure()) return error;
  if (auto error = results<DT>(rets, 1, 11, bar_law); error.failure()) return error;
  smoothed_push_vjp_pass(pool, u.dimensions()[0], bond_i.dimensions()[0], table.dimensions()[1], u.typed_data(),
                         bond_i.typed_data(), bond_j.typed_data(), d0.typed_data(), d0_norm.typed_data(),
                         gap0.typed_data(), table.typed_data(), signs.typed_data(),
                         smoothed<DT>(GCJAX_PLASTIC_ARGUMENTS, half_width, floor), bar_force.typed_data(),
                         bar_bond_force.typed_data(), bar_delta.typed_data(), bar_u[0], bar_law);
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error grown_history(ffi::ThreadPool pool, Buf<DT> delta, Buf<DT> rate, Buf<DT> last_delta, Buf<DT> last_rate,
                         ffi::Buffer<ffi::S32, 0> started, Buf<DT> dt, Buf<DT> delta_max, Buf<DT> force_max,
                         Buf<DT> k_un, Buf<DT> delta_r, Buf<DT> dissipated, Buf<DT> hertz, Buf<DT> delta_y,
                         Buf<DT> delta_p, Buf<DT> alpha, Buf<DT> beta, Buf<DT> linear_scale, Buf<DT> two_radius,
                         Buf<DT> c2, Buf<DT> force_y, Buf<DT> yield_stress, Buf<DT> modulus, Buf<DT> stiffness,
                         ffi::ResultBuffer<DT> peak, ffi::ResultBuffer<DT> new_delta_max,
                         ffi::ResultBuffer<DT> new_force_max, ffi::ResultBuffer<DT> new_k_un,
                         ffi::ResultBuffer<DT> new_delta_r, ffi::ResultBuffer<DT> new_dissipated,
                         ffi::ResultBuffer<DT> new_last_delta, ffi::ResultBuffer<DT> new_last_rate, bool guard,
                         bool with_dissipation, double half_width) {
  using T = ffi::NativeType<DT>;
  const Law<T> law{hertz.typed_data(), delta_y.typed_data(), delta_p.typed_data(), alpha.typed_data(),
                   beta.typed_data(), linear_scale.typed_data(), two_radius.typed_data(), c2.typed_data(),
                   force_y.typed_data(), yield_stress.typed_data(), modulus.typed_data(), stiffness.typed_data(),
                   T(half_width)};
  const int64_t b = delta.dimensions()[0];
  history_pass<T>(pool, b, delta.typed_data(), rate.typed_data(), last_delta.typed_data(), last_rate.typed_data(),
                  started.typed_data()[0] != 0, dt.typed_data()[0], delta_max.typed_data(), force_max.typed_data(),
                  k_un.typed_data(), delta_r.typed_data(), dissipated.typed_data(), law, guard, peak->typed_data(),
                  new_delta_max->typed_data(), new_force_max->typed_data(), new_k_un->typed_data(),
                  new_delta_r->typed_data(), with_dissipation ? new_dissipated->typed_data() : nullptr,
                  new_last_delta->typed_data(), new_last_rate->typed_data());
  if (!with_dissipation) std::fill(new_dissipated->typed_data(), new_dissipated->typed_data() + b, T(0));
  return ffi::Error::Success();
}

// The history kernel's reverse pass: the arguments of grown_history, then the cotangents of its
// six results; returns the 22 cotangents of history_vjp, each (B,).
template <ffi::DataType DT>
ffi::Error grown_history_vjp(ffi::ThreadPool pool, ffi::RemainingArgs args, ffi::RemainingRets rets, bool guard,
                             bool with_dissipation, double half_width) {
  using T = ffi::NativeType<DT>;
  const T* in[29] = {};
  for (size_t k = 0; k < 29; ++k) {
    if (k == 4) continue;
    const auto buffer = args.get<Buf<DT>>(k);
    if (!buffer.has_value()) return buffer.error();
    in[k] = buffer->typed_data();
  }
  const auto started = args.get<ffi::Buffer<ffi::S32, 0>>(4);
  if (!started.has_value()) return started.error();
  T* out[22];
  if (auto error = results<DT>(rets, 0, 22, out); error.failure()) return error;
  const Law<T> law{in[11], in[12], in[13], in[14], in[15], in[16], in[17], in[18], in[19], in[20], in[21], in[22],
                   T(half_width)};
  const bool first = started->typed_data()[0] != 0;
  const T h = in[5][0];
  in_chunks(pool, args.get<Buf<DT>>(0)->dimensions()[0], [&](int64_t first_bond, int64_t last_bond) {
    for (int64_t begin = first_bond; begin < last_bond; begin += kChunk) {
      const int64_t end = std::min(last_bond, begin + kChunk);
      alignas(64) T grew[kChunk];
      if (first)
        carried_history_vjp<true>(begin, end, in, h, out, grew);
      else
        carried_history_vjp<false>(begin, end, in, h, out, grew);
      for (int64_t e = begin; e < end; ++e) {
        if (grew[e - begin] == T(0)) continue;
        const T g[6] = {in[23][e], in[24][e], in[25][e], in[26][e], in[27][e], in[28][e]};
        history_vjp(law, e, in[0][e], in[1][e], in[2][e], in[3][e], first, h, in[6][e], in[7][e], guard,
                    with_dissipation, g, out);
      }
    }
  }, kSplitHistoryVjpAbove);
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error kinematics(ffi::ThreadPool pool, Buf<DT> u, Buf<DT> v, Buf<ffi::S32> bond_i, Buf<ffi::S32> bond_j,
                      Buf<DT> d0, Buf<DT> d0_norm, Buf<DT> gap0, ffi::ResultBuffer<DT> delta,
                      ffi::ResultBuffer<DT> rate, bool with_rate) {
  const int64_t b = bond_i.dimensions()[0];
  kinematics_pass(pool, b, u.typed_data(), v.typed_data(), bond_i.typed_data(), bond_j.typed_data(),
                  d0.typed_data(), d0_norm.typed_data(), gap0.typed_data(), delta->typed_data(),
                  with_rate ? rate->typed_data() : nullptr);
  if (!with_rate) std::fill(rate->typed_data(), rate->typed_data() + b, ffi::NativeType<DT>(0));
  return ffi::Error::Success();
}

// The push pass of forces F (B,) given by the JAX law: the force sums (N, 3).
template <ffi::DataType DT>
ffi::Error push_forces(ffi::ThreadPool pool, Buf<DT> u, Buf<ffi::S32> bond_i, Buf<ffi::S32> bond_j, Buf<DT> d0,
                       Buf<DT> d0_norm, Buf<DT> gap0, Buf<ffi::S32> table, Buf<DT> signs, Buf<DT> bond_force,
                       ffi::ResultBuffer<DT> force) {
  using T = ffi::NativeType<DT>;
  static thread_local std::vector<T> copy;
  copy.resize(bond_i.dimensions()[0]);
  bond_pass(pool, u.dimensions()[0], bond_i.dimensions()[0], table.dimensions()[1], u.typed_data(),
            bond_i.typed_data(), bond_j.typed_data(), d0.typed_data(), d0_norm.typed_data(), gap0.typed_data(),
            table.typed_data(), signs.typed_data(), Given<T>{bond_force.typed_data()}, force->typed_data(),
            copy.data());
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error push_vjp(ffi::ThreadPool pool, Buf<DT> u, Buf<ffi::S32> bond_i, Buf<ffi::S32> bond_j, Buf<DT> d0,
                    Buf<DT> d0_norm, Buf<DT> gap0, Buf<ffi::S32> table, Buf<DT> signs, Buf<DT> bond_force,
                    Buf<DT> slope, Buf<DT> bar_force, Buf<DT> bar_bond_force, Buf<DT> bar_delta,
                    ffi::ResultBuffer<DT> bar_u, ffi::ResultBuffer<DT> bar_f) {
  push_vjp_pass(pool, u.dimensions()[0], bond_i.dimensions()[0], table.dimensions()[1], u.typed_data(),
                bond_i.typed_data(), bond_j.typed_data(), d0.typed_data(), d0_norm.typed_data(), gap0.typed_data(),
                table.typed_data(), signs.typed_data(), bond_force.typed_data(), slope.typed_data(),
                bar_force.typed_data(), bar_bond_force.typed_data(), bar_delta.typed_data(), bar_u->typed_data(),
                bar_f->typed_data());
  return ffi::Error::Success();
}

template <ffi::DataType DT>
ffi::Error kinematics_vjp(ffi::ThreadPool pool, Buf<DT> u, Buf<DT> v, Buf<ffi::S32> bond_i, Buf<ffi::S32> bond_j,
                          Buf<DT> d0, Buf<DT> d0_norm, Buf<DT> gap0, Buf<ffi::S32> table, Buf<DT> signs,
                          Buf<DT> bar_delta, Buf<DT> bar_rate, ffi::ResultBuffer<DT> bar_u,
                          ffi::ResultBuffer<DT> bar_v, bool with_rate) {
  kinematics_vjp_pass(pool, u.dimensions()[0], bond_i.dimensions()[0], table.dimensions()[1], u.typed_data(),
                      v.typed_data(), bond_i.typed_data(), bond_j.typed_data(), d0.typed_data(), d0_norm.typed_data(),
                      gap0.typed_data(), table.typed_data(), signs.typed_data(), bar_delta.typed_data(),
                      with_rate ? bar_rate.typed_data() : nullptr, bar_u->typed_data(), bar_v->typed_data());
  return ffi::Error::Success();
}

}  // namespace

// One build of this file defines one precision's handlers (-DGCJAX_F32: the float32 ones, else float64), so that
// the two compile side by side and link into one library (gcjax/_kernel.py::_compile)
#ifdef GCJAX_F32
#define GCJAX_DT ffi::F32
#define GCJAX_SYMBOL(name) gcjax_##name##_f32
#else
#define GCJAX_DT ffi::F64
#define GCJAX_SYMBOL(name) gcjax_##name##_f64
#endif

// the pool; u, bond_i, bond_j, d0, d0_norm, gap0, table, signs; the law's per-bond operands; the overlap limits
// (B,); returns (force (N, 3), bond force (B,), overlap (B,), the largest overlap ratio ()) and takes with_ratio
#define GCJAX_GEOMETRY(DT) ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<Buf<DT>>().Arg<Buf<ffi::S32>>() \
    .Arg<Buf<ffi::S32>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<ffi::S32>>().Arg<Buf<DT>>()
#define GCJAX_FORCES_RETURN(DT) .Arg<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>() \
    .Attr<bool>("with_ratio")
// the exact plastic law's 11 per-bond operands (Plastic's fields, in order), in every handler that takes them
#define GCJAX_PLASTIC_OPERANDS(DT) .Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>()
#define GCJAX_HERTZ(DT) GCJAX_GEOMETRY(DT).Arg<Buf<DT>>() GCJAX_FORCES_RETURN(DT)
#define GCJAX_PLASTIC(DT) GCJAX_GEOMETRY(DT) GCJAX_PLASTIC_OPERANDS(DT) GCJAX_FORCES_RETURN(DT)

XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(hertz), hertz_forces<GCJAX_DT>, GCJAX_HERTZ(GCJAX_DT));
XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(plastic), plastic_forces<GCJAX_DT>, GCJAX_PLASTIC(GCJAX_DT));

// u, v (N, 1), the load (N, 1), the masses (N,), dt (), gap0 (B,), the overlap limits (B,) and the law's per-bond
// operands; returns the first stage's bond forces (B,) and force sums (N, 1), the new (u, v), the largest overlap
// ratio and the kinetic energy (), the loads' work after the step () and the offender's candidates (3,); the
// operands after the limits: the guard's energy given, loads' work so far and error (guard_step)
#define GCJAX_CHAIN_RK4(DT) ffi::Ffi::Bind().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<ffi::S32>>()
#define GCJAX_CHAIN_RK4_RETURNS(DT) .Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>() \
    .Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<ffi::S32>>().Attr<bool>("with_load").Attr<double>("sign") \
    .Attr<double>("kinetic_bound")
#define GCJAX_CHAIN_HERTZ_RK4(DT) GCJAX_CHAIN_RK4(DT).Arg<Buf<DT>>() GCJAX_CHAIN_RK4_RETURNS(DT)
#define GCJAX_CHAIN_PLASTIC_RK4(DT) GCJAX_CHAIN_RK4(DT) GCJAX_PLASTIC_OPERANDS(DT) GCJAX_CHAIN_RK4_RETURNS(DT)

XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(chain_hertz_rk4), chain_hertz_rk4<GCJAX_DT>,
                              GCJAX_CHAIN_HERTZ_RK4(GCJAX_DT));
XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(chain_plastic_rk4), chain_plastic_rk4<GCJAX_DT>,
                              GCJAX_CHAIN_PLASTIC_RK4(GCJAX_DT));

// the pool; u, v (N, 3), the load (N, 3), the masses (N,), dt (), bond_i, bond_j, d0, d0_norm, gap0, table, signs,
// the overlap limits (B,) and the law's per-bond operands; returns the first stage's bond forces (B,), force sums
// (N, 3) and overlaps (B,), the new (u, v), the largest overlap ratio and the kinetic energy (), the loads' work after
// the step () and the offender's candidates (3,); the operands after the limits: the guard's energy given, loads'
// work so far and error (guard_step)
#define GCJAX_TABLE_RK4(DT) ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<ffi::S32>>().Arg<Buf<ffi::S32>>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<DT>>().Arg<Buf<ffi::S32>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<ffi::S32>>()
#define GCJAX_TABLE_RK4_RETURNS(DT) .Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>() \
    .Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<ffi::S32>>().Attr<bool>("with_load") \
    .Attr<double>("kinetic_bound")
#define GCJAX_TABLE_HERTZ_RK4(DT) GCJAX_TABLE_RK4(DT).Arg<Buf<DT>>() GCJAX_TABLE_RK4_RETURNS(DT)
#define GCJAX_TABLE_PLASTIC_RK4(DT) GCJAX_TABLE_RK4(DT) GCJAX_PLASTIC_OPERANDS(DT) GCJAX_TABLE_RK4_RETURNS(DT)

XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(table_hertz_rk4), table_hertz_rk4<GCJAX_DT>,
                              GCJAX_TABLE_HERTZ_RK4(GCJAX_DT));
XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(table_plastic_rk4), table_plastic_rk4<GCJAX_DT>,
                              GCJAX_TABLE_PLASTIC_RK4(GCJAX_DT));
// a step's history operands after the exact law's: F_y, sigma_y, E*, stiffness, the last overlaps and rates, started
// (()), F_max and the plastic work; its results after the step's: the peaks, delta_max, F_max, k_un, delta_r, plastic
// work, overlaps and rates (B,); its attributes after the step's: the energy guard and the plastic work
#define GCJAX_HISTORY_STEP_OPERANDS(DT) .Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<DT>>().Arg<ffi::Buffer<ffi::S32, 0>>().Arg<Buf<DT>>().Arg<Buf<DT>>()
#define GCJAX_HISTORY_STEP_RETURNS(DT) .Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>() \
    .Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>()
#define GCJAX_HISTORY_STEP_ATTRS .Attr<bool>("guard").Attr<bool>("with_dissipation")
#define GCJAX_TABLE_HISTORY_RK4(DT) GCJAX_TABLE_RK4(DT) GCJAX_PLASTIC_OPERANDS(DT) GCJAX_HISTORY_STEP_OPERANDS(DT) \
    .Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>() \
    .Ret<Buf<DT>>().Ret<Buf<ffi::S32>>() GCJAX_HISTORY_STEP_RETURNS(DT).Attr<bool>("with_load") \
    .Attr<double>("kinetic_bound") GCJAX_HISTORY_STEP_ATTRS
#define GCJAX_CHAIN_HISTORY_RK4(DT) GCJAX_CHAIN_RK4(DT) GCJAX_PLASTIC_OPERANDS(DT) GCJAX_HISTORY_STEP_OPERANDS(DT) \
    .Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>() \
    .Ret<Buf<ffi::S32>>() GCJAX_HISTORY_STEP_RETURNS(DT).Attr<bool>("with_load").Attr<double>("sign") \
    .Attr<double>("kinetic_bound") GCJAX_HISTORY_STEP_ATTRS
XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(table_history_rk4), table_history_rk4<GCJAX_DT>,
                              GCJAX_TABLE_HISTORY_RK4(GCJAX_DT));
XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(chain_history_rk4), chain_history_rk4<GCJAX_DT>,
                              GCJAX_CHAIN_HISTORY_RK4(GCJAX_DT));

// delta (B,) and the plastic law's 11 per-bond operands; returns the bond forces (B,)
#define GCJAX_PLASTIC_LAW(DT) ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<Buf<DT>>() GCJAX_PLASTIC_OPERANDS(DT) \
    .Ret<Buf<DT>>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(plastic_law), plastic_law<GCJAX_DT>, GCJAX_PLASTIC_LAW(GCJAX_DT));

// the smoothed law alone: as the exact law's, with the attributes half_width (w / 2) and floor; its reverse pass:
// delta, the 11 operands and the cotangent of the forces, returning 12 cotangents
#define GCJAX_SMOOTHED_ATTRS .Attr<double>("half_width").Attr<double>("floor")
#define GCJAX_SMOOTHED_LAW_VJP(DT) ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<Buf<DT>>() GCJAX_PLASTIC_OPERANDS(DT) \
    .Arg<Buf<DT>>().RemainingRets() GCJAX_SMOOTHED_ATTRS

XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(smoothed_law), smoothed_law<GCJAX_DT>,
                              GCJAX_PLASTIC_LAW(GCJAX_DT) GCJAX_SMOOTHED_ATTRS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(smoothed_law_vjp), smoothed_law_vjp<GCJAX_DT>,
                              GCJAX_SMOOTHED_LAW_VJP(GCJAX_DT));
// the geometry, the 11 operands and the cotangents of the force sums, bond forces and overlaps; returns 12 (above)
XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(smoothed_push_vjp), smoothed_push_vjp<GCJAX_DT>,
                              GCJAX_GEOMETRY(GCJAX_DT) GCJAX_PLASTIC_OPERANDS(GCJAX_DT).Arg<Buf<GCJAX_DT>>()
                                  .Arg<Buf<GCJAX_DT>>().Arg<Buf<GCJAX_DT>>().RemainingRets() GCJAX_SMOOTHED_ATTRS);

// delta, rate, last delta, last rate (B,), started (s32[]), dt ([]), delta_max, force_max, k_un, delta_r, dissipated;
// the law's 12 per-bond parameters; returns the in-step peak, the new five and the next step's last delta and rate
// (this step's delta and rate)
#define GCJAX_HISTORY(DT) ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<DT>>().Arg<ffi::Buffer<ffi::S32, 0>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>() \
    .Ret<Buf<DT>>() GCJAX_HISTORY_ATTRS
// the history's attributes: the energy guard, the plastic work, and the smoothed law's half blend width (0: exact)
#define GCJAX_HISTORY_ATTRS .Attr<bool>("guard").Attr<bool>("with_dissipation").Attr<double>("half_width")

XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(history), grown_history<GCJAX_DT>, GCJAX_HISTORY(GCJAX_DT));
// its reverse pass: the history's arguments and the cotangents of its six results; returns 22
XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(history_vjp), grown_history_vjp<GCJAX_DT>,
                              ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().RemainingArgs().RemainingRets()
                                  GCJAX_HISTORY_ATTRS);

// u, v, bond_i, bond_j, d0, d0_norm, gap0; returns the overlaps and (with_rate) the overlap rates, each (B,)
#define GCJAX_KINEMATICS(DT) ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<ffi::S32>>().Arg<Buf<ffi::S32>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Ret<Buf<DT>>() \
    .Ret<Buf<DT>>().Attr<bool>("with_rate")

XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(kinematics), kinematics<GCJAX_DT>, GCJAX_KINEMATICS(GCJAX_DT));

// the geometry; the bond forces (B,); returns the force sums (N, 3)
#define GCJAX_PUSH(DT) GCJAX_GEOMETRY(DT).Arg<Buf<DT>>().Ret<Buf<DT>>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(push), push_forces<GCJAX_DT>, GCJAX_PUSH(GCJAX_DT));

// the geometry; F, F' (B,), the cotangents of the force sums (N, 3), of the bond forces (B,) and of the overlaps
// (B,); returns the cotangents of u (N, 3) and of F (B,)
#define GCJAX_PUSH_VJP(DT) GCJAX_GEOMETRY(DT).Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(push_vjp), push_vjp<GCJAX_DT>, GCJAX_PUSH_VJP(GCJAX_DT));

// u, v, bond_i, bond_j, d0, d0_norm, gap0, table, signs, the cotangents of the overlaps and of the rates (B,);
// returns the cotangents of u and v (N, 3)
#define GCJAX_KINEMATICS_VJP(DT) ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().Arg<Buf<DT>>().Arg<Buf<DT>>() \
    .Arg<Buf<ffi::S32>>().Arg<Buf<ffi::S32>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<ffi::S32>>() \
    .Arg<Buf<DT>>().Arg<Buf<DT>>().Arg<Buf<DT>>().Ret<Buf<DT>>().Ret<Buf<DT>>().Attr<bool>("with_rate")

XLA_FFI_DEFINE_HANDLER_SYMBOL(GCJAX_SYMBOL(kinematics_vjp), kinematics_vjp<GCJAX_DT>, GCJAX_KINEMATICS_VJP(GCJAX_DT));
