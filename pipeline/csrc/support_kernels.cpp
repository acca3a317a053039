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
// centres at integers. Invalid samples and zero-weight samples contribute nothing (they are
// skipped, which is what makes adaptive support sampling cheaper here).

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

// One pixel's candidate plane, prepared for its supporting samples.
template <typename T>
struct PixelPlane {
  T dnum;        // d * (m . r_p)
  T mp, m0, m1;  // m . r_p and the change of m . r_q per unit dx, dy (m . K^-1 columns 0, 1)
};

template <typename T>
inline void prepare_plane(const T* Kinv, T u, T v, T d, T nx, T ny, T nz, PixelPlane<T>& pl) {
  const T rx = Kinv[0] * u + Kinv[1] * v + Kinv[2];
  const T ry = Kinv[3] * u + Kinv[4] * v + Kinv[5];
  const T rz = Kinv[6] * u + Kinv[7] * v + Kinv[8];
  pl.mp = nx * rx + ny * ry + nz * rz;
  pl.dnum = d * pl.mp;
  pl.m0 = nx * Kinv[0] + ny * Kinv[3] + nz * Kinv[6];
  pl.m1 = nx * Kinv[1] + ny * Kinv[4] + nz * Kinv[7];
}

// Bilinear footprint of a source sample: 4 flat pixel indices and weights.
template <typename T>
struct Footprint {
  int64_t i00, i01, i10, i11;
  T w00, w01, w10, w11;
};

// Warps supporting pixel (qx, qy) = p + (dx, dy) of plane `pl` into source `g`.
// Returns false when the sample is invalid (see the file comment).
template <typename T>
inline bool warp_sample(const SourceGeo<T>& g, const PixelPlane<T>& pl, T qx, T qy, T dx, T dy,
                        int64_t Hs, int64_t Ws, T min_z, Footprint<T>& f) {
  T den = pl.mp + pl.m0 * dx + pl.m1 * dy;
  if (std::abs(den) < T(1e-8)) den = T(-1e-8);
  const T dq = pl.dnum / den;
  if (!(dq > T(0))) return false;
  const T z = dq * (g.A[6] * qx + g.A[7] * qy + g.A[8]) + g.b[2];
  if (!(z > min_z)) return false;
  const T x = (dq * (g.A[0] * qx + g.A[1] * qy + g.A[2]) + g.b[0]) / z;
  const T y = (dq * (g.A[3] * qx + g.A[4] * qy + g.A[5]) + g.b[1]) / z;
  if (!(x >= T(0) && x <= T(Ws - 1) && y >= T(0) && y <= T(Hs - 1))) return false;
  const int64_t x0 = static_cast<int64_t>(x);  // x >= 0: truncation is floor
  const int64_t y0 = static_cast<int64_t>(y);
  const T fx = x - T(x0);
  const T fy = y - T(y0);
  const int64_t x1 = std::min<int64_t>(x0 + 1, Ws - 1);
  const int64_t y1 = std::min<int64_t>(y0 + 1, Hs - 1);
  f.i00 = y0 * Ws + x0;
  f.i01 = y0 * Ws + x1;
  f.i10 = y1 * Ws + x0;
  f.i11 = y1 * Ws + x1;
  f.w00 = (T(1) - fx) * (T(1) - fy);
  f.w01 = fx * (T(1) - fy);
  f.w10 = (T(1) - fx) * fy;
  f.w11 = fx * fy;
  return true;
}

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

// ---------------------------------------------------------------------------------------------
// Group-wise correlation.
// ref (H, W, C) channel-last; src (S, Hs, Ws, C) channel-last; depth (N, H, W); normal (N, 3, H, W);
// kinv (9); geo (S, 12); offsets (Q, 2) int64 (dx, dy); weights (Q, H, W).
// out (S, N, G, H, W) = sum_q w_q(p) valid mean_{c in g} ref[c](p + o_q) src[s, c](q').
template <typename T>
void correlation_impl(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& depth,
                      const at::Tensor& normal, const at::Tensor& kinv, const at::Tensor& geo,
                      const at::Tensor& offsets, const at::Tensor& weights, int64_t G, T min_z,
                      at::Tensor& out) {
  const int64_t H = ref.size(0), W = ref.size(1), C = ref.size(2);
  const int64_t S = src.size(0), Hs = src.size(1), Ws = src.size(2);
  const int64_t N = depth.size(0);
  const int64_t Q = offsets.size(0);
  const int64_t Cg = C / G;
  const int64_t HW = H * W;
  const T inv_cg = T(1) / T(Cg);

  const T* ref_p = ref.data_ptr<T>();
  const T* src_p = src.data_ptr<T>();
  const T* dep_p = depth.data_ptr<T>();
  const T* nrm_p = normal.data_ptr<T>();
  const T* w_p = weights.data_ptr<T>();
  T* out_p = out.data_ptr<T>();
  T Kinv[9];
  for (int i = 0; i < 9; ++i) Kinv[i] = kinv.data_ptr<T>()[i];
  const auto sgeo = unpack_geo<T>(geo);
  const Offsets off(offsets);

  const int64_t rows = S * N * H;
  const int nthreads = std::max(1, at::get_num_threads());
#pragma omp parallel num_threads(nthreads)
  {
    std::vector<T> acc(G), prod(C);
#pragma omp for schedule(dynamic, 2)
    for (int64_t row = 0; row < rows; ++row) {
      const int64_t s = row / (N * H);
      const int64_t n = (row / H) % N;
      const int64_t v = row % H;
      const T* src_s = src_p + s * Hs * Ws * C;
      const SourceGeo<T>& g = sgeo[s];
      T* out_row = out_p + ((s * N + n) * G) * HW + v * W;
      for (int64_t u = 0; u < W; ++u) {
        const int64_t pix = v * W + u;
        std::fill(acc.begin(), acc.end(), T(0));
        const T* nn = nrm_p + n * 3 * HW + pix;
        PixelPlane<T> pl;
        prepare_plane<T>(Kinv, T(u), T(v), dep_p[n * HW + pix], nn[0], nn[HW], nn[2 * HW], pl);
        for (int64_t q = 0; q < Q; ++q) {
          const T wq = w_p[q * HW + pix];
          if (wq == T(0)) continue;
          const int64_t qx = u + off.dx[q], qy = v + off.dy[q];
          if (qx < 0 || qx >= W || qy < 0 || qy >= H) continue;
          Footprint<T> f;
          if (!warp_sample<T>(g, pl, T(qx), T(qy), T(off.dx[q]), T(off.dy[q]), Hs, Ws, min_z, f)) continue;
          const T* r = ref_p + (qy * W + qx) * C;
          const T* p00 = src_s + f.i00 * C;
          const T* p01 = src_s + f.i01 * C;
          const T* p10 = src_s + f.i10 * C;
          const T* p11 = src_s + f.i11 * C;
          T* pr = prod.data();
#pragma omp simd
          for (int64_t c = 0; c < C; ++c) {
            pr[c] = r[c] * (f.w00 * p00[c] + f.w01 * p01[c] + f.w10 * p10[c] + f.w11 * p11[c]);
          }
          const T scale = wq * inv_cg;
          for (int64_t k = 0; k < G; ++k) {
            T sum = T(0);
            const T* pg = pr + k * Cg;
            for (int64_t j = 0; j < Cg; ++j) sum += pg[j];
            acc[k] += scale * sum;
          }
        }
        for (int64_t k = 0; k < G; ++k) out_row[k * HW + u] = acc[k];
      }
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Weighted NCC (formula and accumulation order of `pipeline.scoring.support_ncc`; moments in
// double).
// ref (H, W); src (S, Hs, Ws); depth, normal, kinv, geo, offsets, weights as above.
// out (S, N, H, W).
template <typename T>
void ncc_impl(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& depth,
              const at::Tensor& normal, const at::Tensor& kinv, const at::Tensor& geo,
              const at::Tensor& offsets, const at::Tensor& weights, T min_z, T min_var,
              T min_weight_fraction, T invalid, at::Tensor& out) {
  const int64_t H = ref.size(0), W = ref.size(1);
  const int64_t S = src.size(0), Hs = src.size(1), Ws = src.size(2);
  const int64_t N = depth.size(0);
  const int64_t Q = offsets.size(0);
  const int64_t HW = H * W;

  const T* ref_p = ref.data_ptr<T>();
  const T* src_p = src.data_ptr<T>();
  const T* dep_p = depth.data_ptr<T>();
  const T* nrm_p = normal.data_ptr<T>();
  const T* w_p = weights.data_ptr<T>();
  T* out_p = out.data_ptr<T>();
  T Kinv[9];
  for (int i = 0; i < 9; ++i) Kinv[i] = kinv.data_ptr<T>()[i];
  const auto sgeo = unpack_geo<T>(geo);
  const Offsets off(offsets);

  // Total support weight per pixel (the plain path's weights.sum(0), summed in q order).
  std::vector<T> total(HW, T(0));
  for (int64_t q = 0; q < Q; ++q)
    for (int64_t i = 0; i < HW; ++i) total[i] += w_p[q * HW + i];

  const int64_t rows = S * N * H;
  const int nthreads = std::max(1, at::get_num_threads());
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 2)
  for (int64_t row = 0; row < rows; ++row) {
    const int64_t s = row / (N * H);
    const int64_t n = (row / H) % N;
    const int64_t v = row % H;
    const T* src_s = src_p + s * Hs * Ws;
    const SourceGeo<T>& g = sgeo[s];
    T* out_row = out_p + (s * N + n) * HW + v * W;
    for (int64_t u = 0; u < W; ++u) {
      const int64_t pix = v * W + u;
      const T* nn = nrm_p + n * 3 * HW + pix;
      PixelPlane<T> pl;
      prepare_plane<T>(Kinv, T(u), T(v), dep_p[n * HW + pix], nn[0], nn[HW], nn[2 * HW], pl);
      // Moments in double whatever T: with few samples of nearly flat intensities the
      // single-pass variance E[x^2] - E[x]^2 cancels badly in float32.
      double sa = 0, sx = 0, sy = 0, sxx = 0, syy = 0, sxy = 0;
      for (int64_t q = 0; q < Q; ++q) {
        const T wq = w_p[q * HW + pix];
        if (wq == T(0)) continue;
        const int64_t qx = u + off.dx[q], qy = v + off.dy[q];
        if (qx < 0 || qx >= W || qy < 0 || qy >= H) continue;
        Footprint<T> f;
        if (!warp_sample<T>(g, pl, T(qx), T(qy), T(off.dx[q]), T(off.dy[q]), Hs, Ws, min_z, f)) continue;
        const double xv = ref_p[qy * W + qx];
        const double yv =
            f.w00 * src_s[f.i00] + f.w01 * src_s[f.i01] + f.w10 * src_s[f.i10] + f.w11 * src_s[f.i11];
        const double a = wq;
        const double ax = a * xv;
        const double ay = a * yv;
        sa += a;
        sx += ax;
        sy += ay;
        sxx += ax * xv;
        syy += ay * yv;
        sxy += ax * yv;
      }
      const double A = std::max(sa, 1e-12);
      const double mx = sx / A, my = sy / A;
      const double vx = sxx / A - mx * mx;
      const double vy = syy / A - my * my;
      const double cxy = sxy / A - mx * my;
      const bool ok = sa >= double(min_weight_fraction) * double(total[pix]) && sa > 0 &&
                      vx >= double(min_var) && vy >= double(min_var);
      T r = invalid;
      if (ok) {
        const double c = cxy / std::sqrt(std::max(vx * vy, 1e-20));
        r = static_cast<T>(std::min(std::max(c, -1.0), 1.0));
      }
      out_row[u] = r;
    }
  }
}

at::Tensor support_correlation(at::Tensor ref, at::Tensor src, at::Tensor depth, at::Tensor normal,
                               at::Tensor kinv, at::Tensor geo, at::Tensor offsets, at::Tensor weights,
                               int64_t G, double min_z) {
  TORCH_CHECK(ref.dim() == 3 && src.dim() == 4, "ref (H,W,C), src (S,Hs,Ws,C) expected");
  TORCH_CHECK(G >= 1 && ref.size(2) % G == 0, "C must be divisible by G");
  const int64_t S = src.size(0), N = depth.size(0), H = ref.size(0), W = ref.size(1);
  auto out = at::empty({S, N, G, H, W}, ref.options());
  AT_DISPATCH_FLOATING_TYPES(ref.scalar_type(), "support_correlation", [&] {
    correlation_impl<scalar_t>(ref, src, depth, normal, kinv, geo, offsets, weights, G,
                               static_cast<scalar_t>(min_z), out);
  });
  return out;
}

at::Tensor support_ncc(at::Tensor ref, at::Tensor src, at::Tensor depth, at::Tensor normal, at::Tensor kinv,
                       at::Tensor geo, at::Tensor offsets, at::Tensor weights, double min_z, double min_var,
                       double min_weight_fraction, double invalid) {
  TORCH_CHECK(ref.dim() == 2 && src.dim() == 3, "ref (H,W), src (S,Hs,Ws) expected");
  const int64_t S = src.size(0), N = depth.size(0), H = ref.size(0), W = ref.size(1);
  auto out = at::empty({S, N, H, W}, ref.options());
  AT_DISPATCH_FLOATING_TYPES(ref.scalar_type(), "support_ncc", [&] {
    ncc_impl<scalar_t>(ref, src, depth, normal, kinv, geo, offsets, weights, static_cast<scalar_t>(min_z),
                       static_cast<scalar_t>(min_var), static_cast<scalar_t>(min_weight_fraction),
                       static_cast<scalar_t>(invalid), out);
  });
  return out;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("support_correlation", &support_correlation,
        "Fused supporting-pixel group-wise correlation (S, N, G, H, W), forward only");
  m.def("support_ncc", &support_ncc, "Fused supporting-pixel weighted NCC (S, N, H, W), forward only");
  m.def("num_threads", []() { return at::get_num_threads(); });
}
