// Fused supporting-pixel scoring kernels of the PatchMatch engine (CPU, OpenMP).
//
// Owns the C++ side of `pipeline/kernels/cpu.py`: the support-weighted group-wise correlation
// and the weighted NCC over the dilated supporting pixels, computed per (source, candidate,
// pixel) without materialising the S x N x Q x C x H x W warped tensor. Forward only
// (inference). The Python wrapper checks shapes, dtypes and devices; this file trusts them.
//
// The warp is the one of `pipeline/scoring.py` (read its module docstring), step for step:
//   r_q = K_ref^-1 [q, 1],  d_q = d (m . r_p) / (m . r_q)  (|den| < 1e-8 -> -1e-8),
//   x = d_q (K_s R_s K_ref^-1) [q, 1] + K_s t_s,  q' = (x_0 / x_2, x_1 / x_2);
// a sample is valid iff q is inside the reference image, d_q > 0, x_2 > MIN_Z and q' lies in
// [0, Ws-1] x [0, Hs-1]; source values are bilinear with border-clamped corners, pixel
// centres at integers. Invalid samples and zero-weight samples contribute nothing.
// Variants of both: per-pixel selected sources (SEL: only the views that view selection kept
// are warped) and compact supports (COMPACT: per-pixel offset slots, so adaptive sampling
// warps only the drawn samples).

#include <torch/extension.h>

#include <ATen/Parallel.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

// Per source view: A = K_s R K_ref^-1 (row-major), b = K_s t.
template <typename T>
struct SourceGeo {
  T A[9];
  T b[3];
};

template <typename T>
std::vector<SourceGeo<T>> unpack_geo(const at::Tensor& geo) {
  // geo: (S, 12) [A row-major (9), b (3)]
  const int64_t S = geo.size(0);
  std::vector<SourceGeo<T>> out(S);
  const T* a = geo.data_ptr<T>();
  for (int64_t s = 0; s < S; ++s) {
    for (int i = 0; i < 9; ++i) out[s].A[i] = a[12 * s + i];
    for (int i = 0; i < 3; ++i) out[s].b[i] = a[12 * s + 9 + i];
  }
  return out;
}

struct Offsets {
  std::vector<int64_t> dx, dy;
  explicit Offsets(const at::Tensor& off) {
    const int64_t Q = off.size(0);
    const int64_t* o = off.data_ptr<int64_t>();
    dx.resize(Q);
    dy.resize(Q);
    for (int64_t q = 0; q < Q; ++q) {
      dx[q] = o[2 * q];
      dy[q] = o[2 * q + 1];
    }
  }
};

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
// One AVX2 and one baseline build of each row function, picked at load time by the CPU.
#define PF_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define PF_CLONES
#endif

// Everything one row (source s, candidate n, reference row v) needs.
template <typename T>
struct Problem {
  const T* ref;     // correlation: H x W x C; ncc: H x W
  const T* src;     // correlation: S x Hs x Ws x C; ncc: S x Hs x Ws
  const T* depth;   // N x H x W
  const T* normal;  // N x 3 x H x W
  const T* weights; // Q x H x W
  const T* total;   // ncc: H x W sum of the weights
  T* out;
  T Kinv[9];
  const SourceGeo<T>* geo;
  const int64_t* dx;
  const int64_t* dy;
  int64_t S, N, H, W, Hs, Ws, C, G, Q;
  const int32_t* view = nullptr;  // ncc on selected views: J x H x W source index per pixel
  const int32_t* slot = nullptr;  // compact supports: Q x H x W offset index per pixel (weights Q x H x W)
  const T* geo_flat = nullptr;     // the same geometry as `geo`, S x 12 [A (9), b (3)]
  int64_t J = 0;
  T min_z, min_var, min_weight_fraction, invalid;
};

// Per-thread row buffers (length W unless noted).
template <typename T>
struct Scratch {
  std::vector<T> dnum, mp, m0, m1;  // plane terms of each pixel
  std::vector<T> a, fx, fy;         // one supporting offset: weight (0 if invalid), bilinear fractions
  std::vector<int32_t> i00, ox, oy; // top-left source pixel index, steps to the right / lower corner
  std::vector<T> xv, yv;            // ncc: reference and source intensities of the samples
  std::vector<T> acc;               // correlation: W x C per-channel sums
  std::vector<T> mom;               // ncc: 6 x W moments (of samples shifted by the pixel's own intensity)
  std::vector<T> gsel;              // selected views: 12 x W per-pixel A (9), b (3) of the row
  std::vector<int32_t> base;        // selected views: offset of each pixel's source image
  std::vector<int32_t> sdx, sdy, ridx;  // compact supports: per-pixel offset and reference index
  explicit Scratch(int64_t W, int64_t C, bool ncc, bool sel = false)
      : dnum(W), mp(W), m0(W), m1(W), a(W), fx(W), fy(W), i00(W), ox(W), oy(W), xv(ncc ? W : 0),
        yv(ncc ? W : 0), acc(ncc ? 0 : W * C), mom(ncc ? 6 * W : 0), gsel(sel ? 12 * W : 0),
        base(sel ? W : 0), sdx(W), sdy(W), ridx(W) {}
};

// Plane terms of every pixel of row v for candidate n (SIMD).
template <typename T>
__attribute__((always_inline)) inline void row_planes(const Problem<T>& P, int64_t n, int64_t v, Scratch<T>& sc) {
  const int64_t W = P.W, HW = P.H * P.W;
  const T* d = P.depth + n * HW + v * W;
  const T* nx = P.normal + n * 3 * HW + v * W;
  const T* ny = nx + HW;
  const T* nz = ny + HW;
  const T k0 = P.Kinv[0], k1 = P.Kinv[1], k2 = P.Kinv[2], k3 = P.Kinv[3], k4 = P.Kinv[4], k5 = P.Kinv[5];
  const T k6 = P.Kinv[6], k7 = P.Kinv[7], k8 = P.Kinv[8];
  const T vf = T(v);
  T* dnum = sc.dnum.data();
  T* mp = sc.mp.data();
  T* m0 = sc.m0.data();
  T* m1 = sc.m1.data();
  const int Wi = static_cast<int>(W);
  // int index: int32 -> float converts in SIMD, int64 does not; ivdep: the buffers are distinct
#pragma GCC ivdep
  for (int u = 0; u < Wi; ++u) {
    const T uf = T(u);
    const T rx = k0 * uf + k1 * vf + k2;
    const T ry = k3 * uf + k4 * vf + k5;
    const T rz = k6 * uf + k7 * vf + k8;
    const T nxu = nx[u], nyu = ny[u], nzu = nz[u];
    const T p = nxu * rx + nyu * ry + nzu * rz;
    mp[u] = p;
    dnum[u] = d[u] * p;
    m0[u] = nxu * k0 + nyu * k3 + nzu * k6;
    m1[u] = nxu * k1 + nyu * k4 + nzu * k7;
  }
}

// Warp of supporting offset q for every pixel of row v (SIMD, branch-free): a = weight where the
// sample is valid else 0, and its bilinear footprint (clamped into the source image where
// invalid, so every index is safe to read). Returns false when the whole row
// v + dy lies outside the reference image.
// SEL: the source differs per pixel: its A, b come from the scratch rows that
// select_row_geometry filled, and i00 includes the source's offset in the S x Hs x Ws stack.
// COMPACT: q is a slot, the offset differs per pixel (sc.sdx / sc.sdy, filled by
// compact_row_offsets); the row check becomes a per-pixel mask and sc.ridx gets each sample's
// (clamped) reference pixel index.
template <typename T, bool SEL = false, bool COMPACT = false>
__attribute__((always_inline)) inline bool row_warp(const Problem<T>& P, const SourceGeo<T>& g, int64_t q,
                                                    int64_t v, Scratch<T>& sc) {
  const int64_t W = P.W, H = P.H;
  const int64_t dxi = COMPACT ? 0 : P.dx[q], dyi = COMPACT ? 0 : P.dy[q];
  const int64_t qy = v + dyi;
  if (qy < 0 || qy >= H) return false;
  const T* w = P.weights + q * H * W + v * W;
  const T dx = T(dxi), dy = T(dyi), qyf = T(qy);
  const T xmax = T(P.Ws - 1), ymax = T(P.Hs - 1), min_z = P.min_z, wmax = T(W - 1);
  const int32_t Wsi = static_cast<int32_t>(P.Ws), Hsi = static_cast<int32_t>(P.Hs);
  const T* dnum = sc.dnum.data();
  const T* mp = sc.mp.data();
  const T* m0 = sc.m0.data();
  const T* m1 = sc.m1.data();
  T* a = sc.a.data();
  T* fxs = sc.fx.data();
  T* fys = sc.fy.data();
  int32_t* i00 = sc.i00.data();
  int32_t* oxs = sc.ox.data();
  int32_t* oys = sc.oy.data();
  const int Wi = static_cast<int>(W), dxs = static_cast<int>(dxi);
  const T* gs = sc.gsel.data();  // SEL: 12 rows of W, filled by select_row_geometry
  const int32_t* bs = sc.base.data();
  const int32_t* sdx = sc.sdx.data();
  const int32_t* sdy = sc.sdy.data();
  int32_t* ridx = sc.ridx.data();
  const int Hi = static_cast<int>(H), vi = static_cast<int>(v);
#pragma GCC ivdep
  for (int u = 0; u < Wi; ++u) {
    T a0 = g.A[0], a1 = g.A[1], a2 = g.A[2], a3 = g.A[3], a4 = g.A[4], a5 = g.A[5];
    T a6 = g.A[6], a7 = g.A[7], a8 = g.A[8], b0 = g.b[0], b1 = g.b[1], b2 = g.b[2];
    int32_t base = 0;
    if constexpr (SEL) {
      a0 = gs[u], a1 = gs[Wi + u], a2 = gs[2 * Wi + u], a3 = gs[3 * Wi + u], a4 = gs[4 * Wi + u];
      a5 = gs[5 * Wi + u], a6 = gs[6 * Wi + u], a7 = gs[7 * Wi + u], a8 = gs[8 * Wi + u];
      b0 = gs[9 * Wi + u], b1 = gs[10 * Wi + u], b2 = gs[11 * Wi + u];
      base = bs[u];
    }
    T ddx = dx, ddy = dy, qyr = qyf;
    int qxi = u + dxs;
    bool row_ok = true;
    if constexpr (COMPACT) {
      const int qyi = vi + sdy[u];
      qxi = u + sdx[u];
      ddx = T(sdx[u]);
      ddy = T(sdy[u]);
      qyr = T(qyi);
      row_ok = (qyi >= 0) & (qyi < Hi);
      ridx[u] = std::min(std::max(qyi, 0), Hi - 1) * Wi + std::min(std::max(qxi, 0), Wi - 1);
    }
    const T qx = T(qxi);
    T den = mp[u] + m0[u] * ddx + m1[u] * ddy;
    den = std::abs(den) < T(1e-8) ? T(-1e-8) : den;
    // With d_q = dnum / den, x_i = d_q A_i [q, 1] + b_i = X_i / den for X_i = dnum A_i [q, 1] + b_i den,
    // so q' = (X_0 / X_2, X_1 / X_2): one division per sample instead of three. The tests
    // d_q > 0 and x_2 > MIN_Z become dnum den > 0 and X_2 den > MIN_Z den^2 (den^2 > 0).
    const T dn = dnum[u];
    const T Z = dn * (a6 * qx + a7 * qyr + a8) + b2 * den;
    const T iz = T(1) / Z;
    const T x = (dn * (a0 * qx + a1 * qyr + a2) + b0 * den) * iz;
    const T y = (dn * (a3 * qx + a4 * qyr + a5) + b1 * den) * iz;
    const T wu = w[u];
    const T pos = dn * den;
    const T zden = Z * den - min_z * (den * den);
    const bool ok = row_ok & (qx >= T(0)) & (qx <= wmax) & (pos > T(0)) & (zden > T(0)) &
                    (x >= T(0)) & (x <= xmax) & (y >= T(0)) & (y <= ymax) & (wu != T(0));
    a[u] = ok ? wu : T(0);
    // clamped into the image (NaN -> 0) so that invalid samples still index real pixels
    const T xc = std::min(xmax, std::max(T(0), x));
    const T yc = std::min(ymax, std::max(T(0), y));
    const int32_t x0 = static_cast<int32_t>(xc);  // xc >= 0: truncation is floor
    const int32_t y0 = static_cast<int32_t>(yc);
    fxs[u] = xc - T(x0);
    fys[u] = yc - T(y0);
    i00[u] = base + y0 * Wsi + x0;
    oxs[u] = x0 + 1 < Wsi ? 1 : 0;  // border clamp of the right / lower corner
    oys[u] = y0 + 1 < Hsi ? Wsi : 0;
  }
  return true;
}

// Per-pixel geometry rows of the selected sources vw (length W) for row_warp<T, true>.
template <typename T>
inline void select_row_geometry(const Problem<T>& P, const int32_t* vw, Scratch<T>& sc) {
  const int64_t W = P.W;
  const int32_t plane = static_cast<int32_t>(P.Hs * P.Ws);
  for (int64_t u = 0; u < W; ++u) {
    const T* g = P.geo_flat + 12 * vw[u];
    for (int k = 0; k < 12; ++k) sc.gsel[k * W + u] = g[k];
    sc.base[u] = vw[u] * plane;
  }
}

// Per-pixel offsets of slot j of row v (compact supports) for row_warp<T, SEL, true>.
template <typename T>
inline void compact_row_offsets(const Problem<T>& P, int64_t j, int64_t v, Scratch<T>& sc) {
  const int32_t* sl = P.slot + (j * P.H + v) * P.W;
  for (int64_t u = 0; u < P.W; ++u) {
    sc.sdx[u] = static_cast<int32_t>(P.dx[sl[u]]);
    sc.sdy[u] = static_cast<int32_t>(P.dy[sl[u]]);
  }
}

// acc[c] += r[c] * (w00 p00[c] + w01 p01[c] + w10 p10[c] + w11 p11[c]) for c < C (CC = C when
// known at compile time, else 0 and the runtime C).
template <typename T, int CC>
__attribute__((always_inline)) inline void channel_madd(T* __restrict acc, const T* __restrict r,
                                                        const T* __restrict p00, const T* __restrict p01,
                                                        const T* __restrict p10, const T* __restrict p11, T w00,
                                                        T w01, T w10, T w11, int64_t C) {
  const int64_t n = CC > 0 ? CC : C;
#pragma GCC ivdep
  for (int64_t c = 0; c < n; ++c) {
    acc[c] += r[c] * (w00 * p00[c] + w01 * p01[c] + w10 * p10[c] + w11 * p11[c]);
  }
}

// ---------------------------------------------------------------------------------------------
// Group-wise correlation of one row:
// out[s, n, g, v, u] = sum_q a_q(u) mean_{c in g} ref[c](q) src[s, c](q'), accumulated per
// channel and reduced to groups once per pixel.
// SEL: row = (j, n, v) over the per-pixel selected sources P.view[j] (output J x N x G x H x W).
// COMPACT: P.Q slots with per-pixel offsets P.slot and weights (Q x H x W), see row_warp.
template <typename T, int CC, bool SEL = false, bool COMPACT = false>
__attribute__((always_inline)) inline void correlation_row_impl(const Problem<T>& P, int64_t row, Scratch<T>& sc) {
  const int64_t N = P.N, H = P.H, W = P.W, C = P.C, G = P.G, HW = H * W;
  const int64_t s = row / (N * H);  // SEL: j
  const int64_t n = (row / H) % N;
  const int64_t v = row % H;
  const SourceGeo<T>& g = P.geo[SEL ? 0 : s];
  const T* src_s = SEL ? P.src : P.src + s * P.Hs * P.Ws * C;
  if constexpr (SEL) select_row_geometry(P, P.view + s * HW + v * W, sc);
  row_planes(P, n, v, sc);
  T* acc = sc.acc.data();
  std::fill(sc.acc.begin(), sc.acc.end(), T(0));
  for (int64_t q = 0; q < P.Q; ++q) {
    if constexpr (COMPACT) compact_row_offsets(P, q, v, sc);
    if (!row_warp<T, SEL, COMPACT>(P, g, q, v, sc)) continue;
    const int64_t qy = COMPACT ? v : v + P.dy[q], dx = COMPACT ? 0 : P.dx[q];
    const T* ref_row = P.ref + qy * W * C;
    const int32_t* ridx = sc.ridx.data();
    for (int64_t u = 0; u < W; ++u) {
      const T wq = sc.a[u];
      if (wq == T(0)) continue;
      // the sample's reference pixel (valid samples only, so it lies inside the image)
      const T* r = COMPACT ? P.ref + int64_t(ridx[u]) * C : ref_row + (u + dx) * C;
      const T fx = sc.fx[u], fy = sc.fy[u];
      const T* p00 = src_s + int64_t(sc.i00[u]) * C;
      const T* p01 = p00 + int64_t(sc.ox[u]) * C;
      const T* p10 = p00 + int64_t(sc.oy[u]) * C;
      const T* p11 = p10 + int64_t(sc.ox[u]) * C;
      channel_madd<T, CC>(acc + u * C, r, p00, p01, p10, p11, wq * ((T(1) - fx) * (T(1) - fy)),
                          wq * (fx * (T(1) - fy)), wq * ((T(1) - fx) * fy), wq * (fx * fy), C);
    }
  }
  const int64_t Cg = C / G;
  const T inv_cg = T(1) / T(Cg);
  T* o = P.out + ((s * N + n) * G) * HW + v * W;
  for (int64_t u = 0; u < W; ++u) {
    const T* ac = acc + u * C;
    for (int64_t k = 0; k < G; ++k) {
      T sum = T(0);
      for (int64_t j = 0; j < Cg; ++j) sum += ac[k * Cg + j];
      o[k * HW + u] = sum * inv_cg;
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Weighted NCC of one row (formula and accumulation order of `pipeline.scoring.support_ncc`;
// moments in the input type, of the samples shifted by the pixel's own reference intensity:
// NCC is shift-invariant, and the shift keeps the single-pass variance E[x^2] - E[x]^2 from
// cancelling in float32 (a flat patch's moments are then near 0, not near its brightness^2);
// float32 moments vectorise twice as wide as the double ones they replaced).
// SEL: row = (j, n, v) over the per-pixel selected sources P.view[j] (output J x N x H x W);
// else row = (s, n, v) (output S x N x H x W).
// COMPACT: P.Q slots with per-pixel offsets P.slot and weights (Q x H x W), see row_warp.
template <typename T, bool SEL = false, bool COMPACT = false>
__attribute__((always_inline)) inline void ncc_row_impl(const Problem<T>& P, int64_t row, Scratch<T>& sc) {
  const int64_t N = P.N, H = P.H, W = P.W, HW = H * W;
  const int64_t s = row / (N * H);  // SEL: j
  const int64_t n = (row / H) % N;
  const int64_t v = row % H;
  const SourceGeo<T>& g = P.geo[SEL ? 0 : s];
  const T* src_s = SEL ? P.src : P.src + s * P.Hs * P.Ws;
  if constexpr (SEL) select_row_geometry(P, P.view + s * HW + v * W, sc);
  row_planes(P, n, v, sc);
  T* sa = sc.mom.data();
  T* sx = sa + W;
  T* sy = sx + W;
  T* sxx = sy + W;
  T* syy = sxx + W;
  T* sxy = syy + W;
  std::fill(sc.mom.begin(), sc.mom.end(), T(0));
  const T* centre = P.ref + v * W;  // NCC is shift-invariant: moments of (x - c, y - c) cancel far less
  const T* a = sc.a.data();
  T* xv = sc.xv.data();
  T* yv = sc.yv.data();
  const int Wi = static_cast<int>(W);
  for (int64_t q = 0; q < P.Q; ++q) {
    if constexpr (COMPACT) compact_row_offsets(P, q, v, sc);
    if (!row_warp<T, SEL, COMPACT>(P, g, q, v, sc)) continue;
    const int64_t qy = COMPACT ? v : v + P.dy[q];
    const int dx = COMPACT ? 0 : static_cast<int>(P.dx[q]);
    const int32_t* ridx = sc.ridx.data();
    const T* ref_row = P.ref + qy * W;
    // gather, branch-free (adaptive sampling makes the valid pattern random): invalid samples
    // read clamped pixels and are zeroed
    for (int u = 0; u < Wi; ++u) {
      const T fx = sc.fx[u], fy = sc.fy[u];
      const T* p = src_s + sc.i00[u];
      const int32_t ox = sc.ox[u], oy = sc.oy[u];
      const T y = ((T(1) - fx) * (T(1) - fy)) * p[0] + (fx * (T(1) - fy)) * p[ox] + ((T(1) - fx) * fy) * p[oy] +
                  (fx * fy) * p[oy + ox];
      const T m = a[u] != T(0) ? T(1) : T(0);
      yv[u] = y * m;
      if constexpr (COMPACT) {
        xv[u] = P.ref[ridx[u]] * m;
      } else {
        const int ux = std::min(std::max(u + dx, 0), Wi - 1);
        xv[u] = ref_row[ux] * m;
      }
    }
    // moments (SIMD; invalid samples add exact zeros)
#pragma GCC ivdep
    for (int u = 0; u < Wi; ++u) {
      const T au = a[u], x = xv[u] - centre[u], y = yv[u] - centre[u];
      const T ax = au * x;
      const T ay = au * y;
      sa[u] += au;
      sx[u] += ax;
      sy[u] += ay;
      sxx[u] += ax * x;
      syy[u] += ay * y;
      sxy[u] += ax * y;
    }
  }
  const T* total = P.total + v * W;
  T* o = P.out + (s * N + n) * HW + v * W;
  const T mvar = P.min_var, mfrac = P.min_weight_fraction;
  const T invalid = P.invalid;
#pragma GCC ivdep
  for (int u = 0; u < Wi; ++u) {  // SIMD: one reciprocal, no short-circuit
    const T A = std::max(sa[u], T(1e-12));
    const T iA = T(1) / A;
    const T mx = sx[u] * iA, my = sy[u] * iA;
    const T vx = sxx[u] * iA - mx * mx;
    const T vy = syy[u] * iA - my * my;
    const T cxy = sxy[u] * iA - mx * my;
    const bool ok = (sa[u] >= mfrac * total[u]) & (sa[u] > T(0)) & (vx >= mvar) & (vy >= mvar);
    const T c = std::min(T(1), std::max(T(-1), cxy / std::sqrt(std::max(vx * vy, T(1e-20)))));
    o[u] = ok ? c : invalid;
  }
}

template <typename T, bool SEL = false, bool COMPACT = false>
__attribute__((always_inline)) inline void correlation_row_any(const Problem<T>& P, int64_t row, Scratch<T>& sc) {
  switch (P.C) {
    case 8: return correlation_row_impl<T, 8, SEL, COMPACT>(P, row, sc);
    case 16: return correlation_row_impl<T, 16, SEL, COMPACT>(P, row, sc);
    case 32: return correlation_row_impl<T, 32, SEL, COMPACT>(P, row, sc);
    case 64: return correlation_row_impl<T, 64, SEL, COMPACT>(P, row, sc);
    default: return correlation_row_impl<T, 0, SEL, COMPACT>(P, row, sc);
  }
}

PF_CLONES void correlation_row(const Problem<float>& P, int64_t row, Scratch<float>& sc) {
  correlation_row_any(P, row, sc);
}
PF_CLONES void correlation_row(const Problem<double>& P, int64_t row, Scratch<double>& sc) {
  correlation_row_any(P, row, sc);
}
PF_CLONES void correlation_sel_row(const Problem<float>& P, int64_t row, Scratch<float>& sc) {
  correlation_row_any<float, true>(P, row, sc);
}
PF_CLONES void correlation_sel_row(const Problem<double>& P, int64_t row, Scratch<double>& sc) {
  correlation_row_any<double, true>(P, row, sc);
}
PF_CLONES void correlation_compact_row(const Problem<float>& P, int64_t row, Scratch<float>& sc) {
  correlation_row_any<float, false, true>(P, row, sc);
}
PF_CLONES void correlation_compact_row(const Problem<double>& P, int64_t row, Scratch<double>& sc) {
  correlation_row_any<double, false, true>(P, row, sc);
}
PF_CLONES void correlation_sel_compact_row(const Problem<float>& P, int64_t row, Scratch<float>& sc) {
  correlation_row_any<float, true, true>(P, row, sc);
}
PF_CLONES void correlation_sel_compact_row(const Problem<double>& P, int64_t row, Scratch<double>& sc) {
  correlation_row_any<double, true, true>(P, row, sc);
}
PF_CLONES void ncc_row(const Problem<float>& P, int64_t row, Scratch<float>& sc) { ncc_row_impl(P, row, sc); }
PF_CLONES void ncc_row(const Problem<double>& P, int64_t row, Scratch<double>& sc) { ncc_row_impl(P, row, sc); }
PF_CLONES void ncc_compact_row(const Problem<float>& P, int64_t row, Scratch<float>& sc) {
  ncc_row_impl<float, false, true>(P, row, sc);
}
PF_CLONES void ncc_compact_row(const Problem<double>& P, int64_t row, Scratch<double>& sc) {
  ncc_row_impl<double, false, true>(P, row, sc);
}
PF_CLONES void ncc_sel_compact_row(const Problem<float>& P, int64_t row, Scratch<float>& sc) {
  ncc_row_impl<float, true, true>(P, row, sc);
}
PF_CLONES void ncc_sel_compact_row(const Problem<double>& P, int64_t row, Scratch<double>& sc) {
  ncc_row_impl<double, true, true>(P, row, sc);
}
PF_CLONES void ncc_sel_row(const Problem<float>& P, int64_t row, Scratch<float>& sc) {
  ncc_row_impl<float, true>(P, row, sc);
}
PF_CLONES void ncc_sel_row(const Problem<double>& P, int64_t row, Scratch<double>& sc) {
  ncc_row_impl<double, true>(P, row, sc);
}

template <typename T>
Problem<T> make_problem(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& depth,
                        const at::Tensor& normal, const at::Tensor& kinv, const std::vector<SourceGeo<T>>& geo,
                        const Offsets& off, const at::Tensor& weights, at::Tensor& out) {
  Problem<T> P{};
  P.ref = ref.data_ptr<T>();
  P.src = src.data_ptr<T>();
  P.depth = depth.data_ptr<T>();
  P.normal = normal.data_ptr<T>();
  P.weights = weights.data_ptr<T>();
  P.out = out.data_ptr<T>();
  for (int i = 0; i < 9; ++i) P.Kinv[i] = kinv.data_ptr<T>()[i];
  P.geo = geo.data();
  P.dx = off.dx.data();
  P.dy = off.dy.data();
  P.S = src.size(0);
  P.N = depth.size(0);
  P.H = depth.size(1);
  P.W = depth.size(2);
  P.Hs = src.size(1);
  P.Ws = src.size(2);
  P.Q = static_cast<int64_t>(off.dx.size());
  return P;
}

// Points P at the per-pixel selected sources (view, J x H x W) if any; returns the row count
// (J or S) x N x H of the call.
template <typename T>
int64_t attach_view(Problem<T>& P, const at::Tensor* view, const at::Tensor& geo) {
  if (view != nullptr) {
    P.view = view->data_ptr<int32_t>();
    P.J = view->size(0);
    P.geo_flat = geo.data_ptr<T>();
  }
  return (view != nullptr ? P.J : P.S) * P.N * P.H;
}

// Points P at the compact supports (slot, Q' x H x W, with weights Q' x H x W) if any: P.Q
// becomes the slot count.
template <typename T>
void attach_slot(Problem<T>& P, const at::Tensor* slot) {
  if (slot != nullptr) {
    P.slot = slot->data_ptr<int32_t>();
    P.Q = slot->size(0);
  }
}

// Runs row(P, r, scratch) for r in [0, rows) on the OpenMP threads, one Scratch per thread.
template <typename T, typename RowFn>
void parallel_rows(const Problem<T>& P, int64_t rows, bool ncc, bool sel, RowFn row) {
  const int nthreads = std::max(1, at::get_num_threads());
#pragma omp parallel num_threads(nthreads)
  {
    Scratch<T> sc(P.W, P.C, ncc, sel);
#pragma omp for schedule(dynamic, 2)
    for (int64_t r = 0; r < rows; ++r) row(P, r, sc);
  }
}

template <typename T>
void correlation_impl(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& depth,
                      const at::Tensor& normal, const at::Tensor& kinv, const at::Tensor& geo,
                      const at::Tensor& offsets, const at::Tensor& weights, int64_t G, T min_z,
                      at::Tensor& out, const at::Tensor* view = nullptr, const at::Tensor* slot = nullptr) {
  const auto sgeo = unpack_geo<T>(geo);
  const Offsets off(offsets);
  Problem<T> P = make_problem<T>(ref, src, depth, normal, kinv, sgeo, off, weights, out);
  attach_slot(P, slot);
  P.C = ref.size(2);
  P.G = G;
  P.min_z = min_z;
  const int64_t rows = attach_view(P, view, geo);
  using Row = void (*)(const Problem<T>&, int64_t, Scratch<T>&);
  const bool compact = slot != nullptr;
  const Row row = view != nullptr
                      ? (compact ? static_cast<Row>(correlation_sel_compact_row) : static_cast<Row>(correlation_sel_row))
                      : (compact ? static_cast<Row>(correlation_compact_row) : static_cast<Row>(correlation_row));
  parallel_rows(P, rows, false, view != nullptr, row);
}

template <typename T>
void ncc_impl(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& depth, const at::Tensor& normal,
              const at::Tensor& kinv, const at::Tensor& geo, const at::Tensor& offsets, const at::Tensor& weights,
              T min_z, T min_var, T min_weight_fraction, T invalid, at::Tensor& out,
              const at::Tensor* view = nullptr, const at::Tensor* slot = nullptr) {
  const auto sgeo = unpack_geo<T>(geo);
  const Offsets off(offsets);
  Problem<T> P = make_problem<T>(ref, src, depth, normal, kinv, sgeo, off, weights, out);
  attach_slot(P, slot);  // compact supports: Q slots per pixel instead of the offset count
  P.C = 1;
  P.G = 1;
  P.min_z = min_z;
  P.min_var = min_var;
  P.min_weight_fraction = min_weight_fraction;
  P.invalid = invalid;
  // Total support weight per pixel (the plain path's weights.sum(0), summed in q order).
  const int64_t HW = P.H * P.W;
  std::vector<T> total(HW, T(0));
  for (int64_t q = 0; q < P.Q; ++q)
    for (int64_t i = 0; i < HW; ++i) total[i] += P.weights[q * HW + i];
  P.total = total.data();
  const int64_t rows = attach_view(P, view, geo);
  using Row = void (*)(const Problem<T>&, int64_t, Scratch<T>&);
  const bool compact = slot != nullptr;
  const Row row = view != nullptr ? (compact ? static_cast<Row>(ncc_sel_compact_row) : static_cast<Row>(ncc_sel_row))
                                  : (compact ? static_cast<Row>(ncc_compact_row) : static_cast<Row>(ncc_row));
  parallel_rows(P, rows, true, view != nullptr, row);
}

// ---------------------------------------------------------------------------------------------
// Forward-backward reprojection error (`pipeline.geometry.reprojection_error`, same steps):
// X = d K_ref^-1 p; Xs = R X + t; x_s = proj(K_s Xs) (z clamped to MIN_Z); x_m = A x_s + a (map
// grid); D = sample(src_depth, x_m) (nearest: round half to even, or bilinear with clamped
// corners; 0 outside [0, Wm-1] x [0, Hm-1]); Y = D K_s^-1 [x_s, 1]; Yr = R' Y + t' (ref_T_src);
// p' = proj(K_ref Yr); err = |p' - p|; invalid_value unless z_s > MIN_Z, inside, D > 0 and
// z_r > MIN_Z.
// geo (S, 48): K_s (9), K_s^-1 (9), R (9), t (3), R' (9), t' (3), A (2x2) and a (2).
// view (optional, J x H x W int32): per-pixel source of output row j (out J x N x H x W).
template <typename T>
void reprojection_impl(const at::Tensor& depth, const at::Tensor& kref, const at::Tensor& geo,
                       const at::Tensor& src_depth, int64_t mode, T min_z, T invalid_value, at::Tensor& out,
                       const at::Tensor* view = nullptr) {
  const int64_t N = depth.size(0), H = depth.size(1), W = depth.size(2);
  const int64_t S = src_depth.size(0), Hm = src_depth.size(1), Wm = src_depth.size(2);
  const int64_t HW = H * W;
  const T* dep = depth.data_ptr<T>();
  const T* sd = src_depth.data_ptr<T>();
  const T* g_all = geo.data_ptr<T>();
  T Kr[9], Kri[9];
  for (int i = 0; i < 9; ++i) {
    Kr[i] = kref.data_ptr<T>()[i];
    Kri[i] = kref.data_ptr<T>()[9 + i];
  }
  T* o = out.data_ptr<T>();
  const int32_t* vw = view != nullptr ? view->data_ptr<int32_t>() : nullptr;
  const int64_t rows = (view != nullptr ? view->size(0) : S) * N * H;
  const int nthreads = std::max(1, at::get_num_threads());
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 4)
  for (int64_t row = 0; row < rows; ++row) {
    const int64_t s_row = row / (N * H);  // the source, or with view the output row j
    const int64_t n = (row / H) % N;
    const int64_t v = row % H;
    const T vf = T(v);
    for (int64_t u = 0; u < W; ++u) {
      const int64_t s = vw != nullptr ? int64_t(vw[(s_row * H + v) * W + u]) : s_row;
      const T* g = g_all + 48 * s;
      const T *Ks = g, *Ksi = g + 9, *R = g + 18, *t = g + 27, *Rb = g + 30, *tb = g + 39, *A = g + 42;
      const T* map = sd + s * Hm * Wm;
      const T uf = T(u);
      const T d = dep[n * HW + v * W + u];
      const T X0 = d * (Kri[0] * uf + Kri[1] * vf + Kri[2]);
      const T X1 = d * (Kri[3] * uf + Kri[4] * vf + Kri[5]);
      const T X2 = d * (Kri[6] * uf + Kri[7] * vf + Kri[8]);
      const T s0 = R[0] * X0 + R[1] * X1 + R[2] * X2 + t[0];
      const T s1 = R[3] * X0 + R[4] * X1 + R[5] * X2 + t[1];
      const T s2 = R[6] * X0 + R[7] * X1 + R[8] * X2 + t[2];
      const T p0 = Ks[0] * s0 + Ks[1] * s1 + Ks[2] * s2;
      const T p1 = Ks[3] * s0 + Ks[4] * s1 + Ks[5] * s2;
      const T zs = Ks[6] * s0 + Ks[7] * s1 + Ks[8] * s2;
      const T zsc = std::max(zs, min_z);
      const T us = p0 / zsc, vs = p1 / zsc;
      const T um = A[0] * us + A[1] * vs + A[4];
      const T vm = A[2] * us + A[3] * vs + A[5];
      bool inside;
      T Ds = T(0);
      if (mode == 0) {  // nearest
        const T ui = std::nearbyint(um), vi = std::nearbyint(vm);
        inside = ui >= T(0) && ui <= T(Wm - 1) && vi >= T(0) && vi <= T(Hm - 1);
        if (inside) Ds = map[static_cast<int64_t>(vi) * Wm + static_cast<int64_t>(ui)];
      } else {  // bilinear, border-clamped corners
        inside = um >= T(0) && um <= T(Wm - 1) && vm >= T(0) && vm <= T(Hm - 1);
        if (inside) {
          const int64_t x0 = static_cast<int64_t>(um), y0 = static_cast<int64_t>(vm);
          const int64_t x1 = std::min<int64_t>(x0 + 1, Wm - 1), y1 = std::min<int64_t>(y0 + 1, Hm - 1);
          const T fx = um - T(x0), fy = vm - T(y0);
          Ds = (T(1) - fx) * (T(1) - fy) * map[y0 * Wm + x0] + fx * (T(1) - fy) * map[y0 * Wm + x1] +
               (T(1) - fx) * fy * map[y1 * Wm + x0] + fx * fy * map[y1 * Wm + x1];
        }
      }
      const T r0 = Ksi[0] * us + Ksi[1] * vs + Ksi[2];
      const T r1 = Ksi[3] * us + Ksi[4] * vs + Ksi[5];
      const T r2 = Ksi[6] * us + Ksi[7] * vs + Ksi[8];
      const T Y0 = Ds * r0, Y1 = Ds * r1, Y2 = Ds * r2;
      const T b0 = Rb[0] * Y0 + Rb[1] * Y1 + Rb[2] * Y2 + tb[0];
      const T b1 = Rb[3] * Y0 + Rb[4] * Y1 + Rb[5] * Y2 + tb[1];
      const T b2 = Rb[6] * Y0 + Rb[7] * Y1 + Rb[8] * Y2 + tb[2];
      const T q0 = Kr[0] * b0 + Kr[1] * b1 + Kr[2] * b2;
      const T q1 = Kr[3] * b0 + Kr[4] * b1 + Kr[5] * b2;
      const T zr = Kr[6] * b0 + Kr[7] * b1 + Kr[8] * b2;
      const T zrc = std::max(zr, min_z);
      const T eu = q0 / zrc - uf, ev = q1 / zrc - vf;
      const bool ok = (zs > min_z) && inside && (Ds > T(0)) && (zr > min_z);
      o[(s_row * N + n) * HW + v * W + u] = ok ? std::sqrt(eu * eu + ev * ev) : invalid_value;
    }
  }
}

at::Tensor reprojection_error(at::Tensor depth, at::Tensor kref, at::Tensor geo, at::Tensor src_depth,
                              int64_t mode, double min_z, double invalid_value) {
  TORCH_CHECK(depth.dim() == 3 && src_depth.dim() == 3, "depth (N,H,W), src_depth (S,Hm,Wm) expected");
  auto out = at::empty({src_depth.size(0), depth.size(0), depth.size(1), depth.size(2)}, depth.options());
  AT_DISPATCH_FLOATING_TYPES(depth.scalar_type(), "reprojection_error", [&] {
    reprojection_impl<scalar_t>(depth, kref, geo, src_depth, mode, static_cast<scalar_t>(min_z),
                                static_cast<scalar_t>(invalid_value), out);
  });
  return out;
}

// view: (J, H, W) int32 per-pixel source; returns (J, N, H, W) errors through those sources only.
at::Tensor reprojection_error_selected(at::Tensor depth, at::Tensor kref, at::Tensor geo, at::Tensor src_depth,
                                       at::Tensor view, int64_t mode, double min_z, double invalid_value) {
  TORCH_CHECK(depth.dim() == 3 && src_depth.dim() == 3, "depth (N,H,W), src_depth (S,Hm,Wm) expected");
  TORCH_CHECK(view.dim() == 3 && view.size(1) == depth.size(1) && view.size(2) == depth.size(2) &&
                  view.is_contiguous() && view.scalar_type() == at::kInt,
              "view must be a contiguous int32 (J, H, W) tensor");
  auto out = at::empty({view.size(0), depth.size(0), depth.size(1), depth.size(2)}, depth.options());
  AT_DISPATCH_FLOATING_TYPES(depth.scalar_type(), "reprojection_error_selected", [&] {
    reprojection_impl<scalar_t>(depth, kref, geo, src_depth, mode, static_cast<scalar_t>(min_z),
                                static_cast<scalar_t>(invalid_value), out, &view);
  });
  return out;
}

// slot: empty, or (Q', H, W) int32 offset indices per pixel with weights (Q', H, W) (compact
// supports: only the kept samples of adaptive sampling are warped).
void check_slot(const at::Tensor& slot, const at::Tensor& weights, int64_t H, int64_t W) {
  if (slot.numel() == 0) return;
  TORCH_CHECK(slot.dim() == 3 && slot.size(1) == H && slot.size(2) == W && slot.is_contiguous() &&
                  slot.scalar_type() == at::kInt && weights.size(0) == slot.size(0),
              "slot must be a contiguous int32 (Q', H, W) tensor matching the weights");
}

// out: (S, N, G, H, W) contiguous, written in full (the wrapper passes one source at a time).
// slot: compact supports as in check_slot (empty: dense (Q, H, W) weights).
at::Tensor support_correlation(at::Tensor ref, at::Tensor src, at::Tensor depth, at::Tensor normal,
                               at::Tensor kinv, at::Tensor geo, at::Tensor offsets, at::Tensor weights,
                               at::Tensor slot, int64_t G, double min_z, at::Tensor out) {
  TORCH_CHECK(ref.dim() == 3 && src.dim() == 4, "ref (H,W,C), src (S,Hs,Ws,C) expected");
  TORCH_CHECK(G >= 1 && ref.size(2) % G == 0, "C must be divisible by G");
  const int64_t S = src.size(0), N = depth.size(0), H = ref.size(0), W = ref.size(1);
  TORCH_CHECK(out.is_contiguous() && out.dim() == 5 && out.size(0) == S && out.size(1) == N && out.size(2) == G &&
                  out.size(3) == H && out.size(4) == W && out.scalar_type() == ref.scalar_type(),
              "out must be a contiguous (S, N, G, H, W) tensor of ref's dtype");
  check_slot(slot, weights, H, W);
  AT_DISPATCH_FLOATING_TYPES(ref.scalar_type(), "support_correlation", [&] {
    correlation_impl<scalar_t>(ref, src, depth, normal, kinv, geo, offsets, weights, G,
                               static_cast<scalar_t>(min_z), out, nullptr, slot.numel() ? &slot : nullptr);
  });
  return out;
}

// view: (J, H, W) int32 source index per pixel; src (S, Hs, Ws, C) all sources channel-last.
// Returns (J, N, G, H, W): the correlation of candidate n at pixel p with source view[j, p].
// slot: compact supports as in check_slot (empty: dense weights).
at::Tensor support_correlation_selected(at::Tensor ref, at::Tensor src, at::Tensor depth, at::Tensor normal,
                                        at::Tensor kinv, at::Tensor geo, at::Tensor offsets, at::Tensor weights,
                                        at::Tensor view, at::Tensor slot, int64_t G, double min_z) {
  TORCH_CHECK(ref.dim() == 3 && src.dim() == 4, "ref (H,W,C), src (S,Hs,Ws,C) expected");
  TORCH_CHECK(G >= 1 && ref.size(2) % G == 0, "C must be divisible by G");
  const int64_t N = depth.size(0), H = ref.size(0), W = ref.size(1);
  TORCH_CHECK(view.dim() == 3 && view.size(1) == H && view.size(2) == W && view.is_contiguous() &&
                  view.scalar_type() == at::kInt,
              "view must be a contiguous int32 (J, H, W) tensor");
  TORCH_CHECK(src.size(0) * src.size(1) * src.size(2) < (int64_t(1) << 31),
              "source stack too large for int32 pixel indexing");
  check_slot(slot, weights, H, W);
  auto out = at::empty({view.size(0), N, G, H, W}, ref.options());
  AT_DISPATCH_FLOATING_TYPES(ref.scalar_type(), "support_correlation_selected", [&] {
    correlation_impl<scalar_t>(ref, src, depth, normal, kinv, geo, offsets, weights, G,
                               static_cast<scalar_t>(min_z), out, &view, slot.numel() ? &slot : nullptr);
  });
  return out;
}

at::Tensor support_ncc(at::Tensor ref, at::Tensor src, at::Tensor depth, at::Tensor normal, at::Tensor kinv,
                       at::Tensor geo, at::Tensor offsets, at::Tensor weights, at::Tensor slot, double min_z,
                       double min_var, double min_weight_fraction, double invalid) {
  TORCH_CHECK(ref.dim() == 2 && src.dim() == 3, "ref (H,W), src (S,Hs,Ws) expected");
  const int64_t S = src.size(0), N = depth.size(0), H = ref.size(0), W = ref.size(1);
  check_slot(slot, weights, H, W);
  auto out = at::empty({S, N, H, W}, ref.options());
  AT_DISPATCH_FLOATING_TYPES(ref.scalar_type(), "support_ncc", [&] {
    ncc_impl<scalar_t>(ref, src, depth, normal, kinv, geo, offsets, weights, static_cast<scalar_t>(min_z),
                       static_cast<scalar_t>(min_var), static_cast<scalar_t>(min_weight_fraction),
                       static_cast<scalar_t>(invalid), out, nullptr, slot.numel() ? &slot : nullptr);
  });
  return out;
}

// view: (J, H, W) int32 source index per pixel in [0, S); out (J, N, H, W): the NCC of
// candidate n at pixel p against source view[j, p] only (the wrapper validates the indices).
at::Tensor support_ncc_selected(at::Tensor ref, at::Tensor src, at::Tensor depth, at::Tensor normal,
                                at::Tensor kinv, at::Tensor geo, at::Tensor offsets, at::Tensor weights,
                                at::Tensor view, at::Tensor slot, double min_z, double min_var,
                                double min_weight_fraction, double invalid) {
  TORCH_CHECK(ref.dim() == 2 && src.dim() == 3, "ref (H,W), src (S,Hs,Ws) expected");
  const int64_t N = depth.size(0), H = ref.size(0), W = ref.size(1);
  TORCH_CHECK(view.dim() == 3 && view.size(1) == H && view.size(2) == W && view.is_contiguous() &&
                  view.scalar_type() == at::kInt,
              "view must be a contiguous int32 (J, H, W) tensor");
  TORCH_CHECK(src.numel() < (int64_t(1) << 31), "source image stack too large for int32 indexing");
  check_slot(slot, weights, H, W);
  auto out = at::empty({view.size(0), N, H, W}, ref.options());
  AT_DISPATCH_FLOATING_TYPES(ref.scalar_type(), "support_ncc_selected", [&] {
    ncc_impl<scalar_t>(ref, src, depth, normal, kinv, geo, offsets, weights, static_cast<scalar_t>(min_z),
                       static_cast<scalar_t>(min_var), static_cast<scalar_t>(min_weight_fraction),
                       static_cast<scalar_t>(invalid), out, &view, slot.numel() ? &slot : nullptr);
  });
  return out;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("support_correlation", &support_correlation,
        "Fused supporting-pixel group-wise correlation (S, N, G, H, W), forward only");
  m.def("support_correlation_selected", &support_correlation_selected,
        "Fused group-wise correlation (J, N, G, H, W) against per-pixel selected sources, forward only");
  m.def("support_ncc", &support_ncc, "Fused supporting-pixel weighted NCC (S, N, H, W), forward only");
  m.def("support_ncc_selected", &support_ncc_selected,
        "Fused weighted NCC (J, N, H, W) against per-pixel selected sources, forward only");
  m.def("reprojection_error", &reprojection_error,
        "Fused forward-backward reprojection error (S, N, H, W) through source depth maps");
  m.def("reprojection_error_selected", &reprojection_error_selected,
        "Fused reprojection error (J, N, H, W) through per-pixel selected source depth maps");
  m.def("num_threads", []() { return at::get_num_threads(); });
}
