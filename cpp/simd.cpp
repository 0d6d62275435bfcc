#include "simd.h"

#if defined(__x86_64__)
#include <immintrin.h>
#endif

#include <algorithm>
#include <cmath>
#include <vector>

namespace cir {

namespace {

template <typename T>
inline void patch_dots_impl(const T* a, const T* level, const int64_t* offsets, int count, int64_t C, double scale,
                            double* out) {
  for (int k = 0; k < count; ++k) {
    const T* m = level + offsets[k];
    T acc = 0;
#pragma omp simd reduction(+ : acc)
    for (int64_t c = 0; c < C; ++c) acc += a[c] * m[c];
    out[k] = scale * double(acc);
  }
}

template <typename T>
inline void patch_dots_adjoint_impl(const T* a, T* ga, const T* level, T* glevel, const int64_t* offsets, const T* gv,
                                    int count, int64_t C) {
  for (int k = 0; k < count; ++k) {
    const T* m = level + offsets[k];
    T* gm = glevel + offsets[k];
    const T g = gv[k];
#pragma omp simd
    for (int64_t c = 0; c < C; ++c) {
      ga[c] += g * m[c];
      gm[c] += g * a[c];
    }
  }
}

}  // namespace

#if defined(__GNUC__) && defined(__x86_64__)
#define CIR_HAVE_AVX2_PATH 1

#endif

CIR_CLONES void patch_dots(const float* a, const float* level, const int64_t* offsets, int count, int64_t C,
                           double scale, double* out) {
  patch_dots_impl(a, level, offsets, count, C, scale, out);
}
CIR_CLONES void patch_dots(const double* a, const double* level, const int64_t* offsets, int count, int64_t C,
                           double scale, double* out) {
  patch_dots_impl(a, level, offsets, count, C, scale, out);
}
CIR_CLONES void patch_dots_adjoint(const float* a, float* ga, const float* level, float* glevel,
                                   const int64_t* offsets, const float* gv, int count, int64_t C) {
  patch_dots_adjoint_impl(a, ga, level, glevel, offsets, gv, count, C);
}
CIR_CLONES void patch_dots_adjoint(const double* a, double* ga, const double* level, double* glevel,
                                   const int64_t* offsets, const double* gv, int count, int64_t C) {
  patch_dots_adjoint_impl(a, ga, level, glevel, offsets, gv, count, C);
}

CIR_CLONES void accumulate_normal_equations(const double* J, const double* Jw, const double* rw, int n, int stride,
                                            double* H, double* g) {
  for (int i = 0; i < 6; ++i) {
    const double* wi = Jw + i * stride;
    for (int j = i; j < 6; ++j) {
      const double* cj = J + j * stride;
      double s = 0;
#pragma omp simd reduction(+ : s)
      for (int k = 0; k < n; ++k) s += wi[k] * cj[k];
      H[6 * i + j] += s;
    }
    const double* ci = J + i * stride;
    double s = 0;
#pragma omp simd reduction(+ : s)
    for (int k = 0; k < n; ++k) s += ci[k] * rw[k];
    g[i] += s;
  }
}

namespace {

template <typename T>
inline int64_t padded_taps_impl(const T* __restrict coords, int64_t n, int32_t W, int32_t H, int32_t* __restrict pidx,
                                T* __restrict ax, T* __restrict ay) {
  T nonfinite = 0;
  const T lo = T(-2), hx = T(W) + 1, hy = T(H) + 1, big = T(3e38);
  const int32_t Wp = W + kPadBefore + kPadAfter, m = int32_t(n);
#pragma omp simd reduction(+ : nonfinite)
  for (int32_t q = 0; q < m; ++q) {
    T x = coords[2 * q], y = coords[2 * q + 1];
    const bool finite = (std::fabs(x) <= big) & (std::fabs(y) <= big);  // false for NaN and inf
    nonfinite += finite ? T(0) : T(1);
    x = std::min(std::max(finite ? x : lo, lo), hx);
    y = std::min(std::max(finite ? y : lo, lo), hy);
    const T xt = T(int32_t(x)), yt = T(int32_t(y));  // floor by truncation: x, y >= -2
    const T xf = xt - T(xt > x), yf = yt - T(yt > y);
    ax[q] = x - xf;
    ay[q] = y - yf;
    pidx[q] = (int32_t(yf) + kPadBefore) * Wp + int32_t(xf) + kPadBefore;
  }
  return int64_t(nonfinite);
}

template <typename T>
inline void padded_blend_impl(const T* __restrict mp, int32_t Wp, const int32_t* __restrict pidx,
                              const T* __restrict ax, const T* __restrict ay, int64_t n, T* __restrict out) {
#pragma omp simd
  for (int64_t q = 0; q < n; ++q) {
    const T* p = mp + pidx[q];
    const T top = p[0] + ax[q] * (p[1] - p[0]), bottom = p[Wp] + ax[q] * (p[Wp + 1] - p[Wp]);
    out[q] = top + ay[q] * (bottom - top);
  }
}

template <typename T>
inline void padded_coord_grad_impl(const T* __restrict mp, int32_t Wp, const int32_t* __restrict pidx,
                                   const T* __restrict ax, const T* __restrict ay, const T* __restrict g, int64_t n,
                                   T* __restrict gx, T* __restrict gy) {
#pragma omp simd
  for (int64_t q = 0; q < n; ++q) {
    const T* p = mp + pidx[q];
    const T v00 = p[0], v01 = p[1], v10 = p[Wp], v11 = p[Wp + 1];
    gx[q] += g[q] * ((v01 - v00) * (1 - ay[q]) + (v11 - v10) * ay[q]);
    gy[q] += g[q] * ((v10 - v00) * (1 - ax[q]) + (v11 - v01) * ax[q]);
  }
}

template <typename T>
inline void padded_coord_grad_xy_impl(const T* __restrict mp, int32_t Wp, const int32_t* __restrict pidx,
                                      const T* __restrict ax, const T* __restrict ay, const T* __restrict g,
                                      int64_t n, T* __restrict gxy) {
#pragma omp simd
  for (int64_t q = 0; q < n; ++q) {
    const T* p = mp + pidx[q];
    const T v00 = p[0], v01 = p[1], v10 = p[Wp], v11 = p[Wp + 1];
    gxy[2 * q] = g[q] * ((v01 - v00) * (1 - ay[q]) + (v11 - v10) * ay[q]);
    gxy[2 * q + 1] = g[q] * ((v10 - v00) * (1 - ax[q]) + (v11 - v01) * ax[q]);
  }
}

// Scalar: neighbouring samples often share corners. Each corner row is one
// 2-lane read-modify-write (SSE, in every x86-64).
template <typename T>
inline void scatter_pair(T* p, T a, T b) {
  p[0] += a;
  p[1] += b;
}
#if defined(__x86_64__)
template <>
inline void scatter_pair<float>(float* p, float a, float b) {
  const __m128 v = _mm_castpd_ps(_mm_load_sd(reinterpret_cast<const double*>(p)));
  _mm_store_sd(reinterpret_cast<double*>(p), _mm_castps_pd(_mm_add_ps(v, _mm_setr_ps(a, b, 0.f, 0.f))));
}
template <>
inline void scatter_pair<double>(double* p, double a, double b) {
  _mm_storeu_pd(p, _mm_add_pd(_mm_loadu_pd(p), _mm_setr_pd(a, b)));
}
#endif

template <typename T>
inline void padded_scatter_impl(T* gp, int32_t Wp, const int32_t* pidx, const T* ax, const T* ay, const T* g,
                                int64_t n) {
  for (int64_t q = 0; q < n; ++q) {
    const T gb = g[q] * ay[q], gt = g[q] - gb;  // bottom and top rows' shares
    const T a = ax[q];
    T* p = gp + pidx[q];
    scatter_pair(p, gt - gt * a, gt * a);
    scatter_pair(p + Wp, gb - gb * a, gb * a);
  }
}

}  // namespace

#ifdef CIR_HAVE_AVX2_PATH
// Explicit AVX2 forms of the two vector loops (GCC leaves the generic ones scalar).
__attribute__((target("avx2,fma"))) int64_t padded_taps_avx2(const float* coords, int64_t n, int32_t W, int32_t H,
                                                             int32_t* pidx, float* ax, float* ay) {
  const __m256 lo = _mm256_set1_ps(-2.f), hx = _mm256_set1_ps(float(W) + 1), hy = _mm256_set1_ps(float(H) + 1);
  const __m256 big = _mm256_set1_ps(3e38f);
  const __m256 absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  const __m256i Wp = _mm256_set1_epi32(W + kPadBefore + kPadAfter);
  const __m256i offset = _mm256_set1_epi32(kPadBefore * (W + kPadBefore + kPadAfter) + kPadBefore);
  int64_t nonfinite = 0;
  for (int64_t q = 0; q + 8 <= n; q += 8) {
    const __m256 a = _mm256_loadu_ps(coords + 2 * q), b = _mm256_loadu_ps(coords + 2 * q + 8);
    __m256 x = _mm256_shuffle_ps(a, b, _MM_SHUFFLE(2, 0, 2, 0));  // de-interleave, then restore lane order
    __m256 y = _mm256_shuffle_ps(a, b, _MM_SHUFFLE(3, 1, 3, 1));
    x = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(x), _MM_SHUFFLE(3, 1, 2, 0)));
    y = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(y), _MM_SHUFFLE(3, 1, 2, 0)));
    const __m256 finite = _mm256_and_ps(_mm256_cmp_ps(_mm256_and_ps(x, absmask), big, _CMP_LE_OQ),
                                        _mm256_cmp_ps(_mm256_and_ps(y, absmask), big, _CMP_LE_OQ));
    nonfinite += 8 - __builtin_popcount(_mm256_movemask_ps(finite));
    x = _mm256_min_ps(_mm256_max_ps(_mm256_blendv_ps(lo, x, finite), lo), hx);
    y = _mm256_min_ps(_mm256_max_ps(_mm256_blendv_ps(lo, y, finite), lo), hy);
    const __m256 xf = _mm256_floor_ps(x), yf = _mm256_floor_ps(y);
    _mm256_storeu_ps(ax + q, _mm256_sub_ps(x, xf));
    _mm256_storeu_ps(ay + q, _mm256_sub_ps(y, yf));
    const __m256i i = _mm256_add_epi32(_mm256_mullo_epi32(_mm256_cvttps_epi32(yf), Wp), _mm256_cvttps_epi32(xf));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(pidx + q), _mm256_add_epi32(i, offset));
  }
  return nonfinite;  // samples from 8 * (n / 8) on are left to the caller
}

// g * d(sample)/dx and g * d(sample)/dy for the 8 taps from q on.
__attribute__((target("avx2,fma"))) inline void coord_grad8(const float* mp, int32_t Wp, const int32_t* pidx,
                                                           const float* ax, const float* ay, const float* g,
                                                           int64_t q, __m256& gx, __m256& gy) {
  const __m256 one = _mm256_set1_ps(1.f);
  const __m256i i = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(pidx + q));
  const __m256 v00 = _mm256_i32gather_ps(mp, i, 4), v01 = _mm256_i32gather_ps(mp + 1, i, 4);
  const __m256 v10 = _mm256_i32gather_ps(mp + Wp, i, 4), v11 = _mm256_i32gather_ps(mp + Wp + 1, i, 4);
  const __m256 a = _mm256_loadu_ps(ax + q), b = _mm256_loadu_ps(ay + q), gq = _mm256_loadu_ps(g + q);
  gx = _mm256_mul_ps(gq, _mm256_fmadd_ps(_mm256_sub_ps(v01, v00), _mm256_sub_ps(one, b),
                                         _mm256_mul_ps(_mm256_sub_ps(v11, v10), b)));
  gy = _mm256_mul_ps(gq, _mm256_fmadd_ps(_mm256_sub_ps(v10, v00), _mm256_sub_ps(one, a),
                                         _mm256_mul_ps(_mm256_sub_ps(v11, v01), a)));
}

__attribute__((target("avx2,fma"))) void padded_coord_grad_avx2(const float* mp, int32_t Wp, const int32_t* pidx,
                                                                const float* ax, const float* ay, const float* g,
                                                                int64_t n, float* gx, float* gy) {
  for (int64_t q = 0; q + 8 <= n; q += 8) {
    __m256 dx, dy;
    coord_grad8(mp, Wp, pidx, ax, ay, g, q, dx, dy);
    _mm256_storeu_ps(gx + q, _mm256_add_ps(dx, _mm256_loadu_ps(gx + q)));
    _mm256_storeu_ps(gy + q, _mm256_add_ps(dy, _mm256_loadu_ps(gy + q)));
  }
}

__attribute__((target("avx2,fma"))) void padded_coord_grad_xy_avx2(const float* mp, int32_t Wp, const int32_t* pidx,
                                                                   const float* ax, const float* ay, const float* g,
                                                                   int64_t n, float* gxy) {
  for (int64_t q = 0; q + 8 <= n; q += 8) {
    __m256 dx, dy;
    coord_grad8(mp, Wp, pidx, ax, ay, g, q, dx, dy);
    const __m256 lo = _mm256_unpacklo_ps(dx, dy), hi = _mm256_unpackhi_ps(dx, dy);  // (x0 y0 x1 y1 | x4 y4 x5 y5), ...
    _mm256_storeu_ps(gxy + 2 * q, _mm256_permute2f128_ps(lo, hi, 0x20));
    _mm256_storeu_ps(gxy + 2 * q + 8, _mm256_permute2f128_ps(lo, hi, 0x31));
  }
}
__attribute__((target("avx2,fma"))) void padded_blend_avx2(const float* mp, int32_t Wp, const int32_t* pidx,
                                                           const float* ax, const float* ay, int64_t n, float* out) {
  for (int64_t q = 0; q + 8 <= n; q += 8) {
    const __m256i i = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(pidx + q));
    const __m256 v00 = _mm256_i32gather_ps(mp, i, 4), v01 = _mm256_i32gather_ps(mp + 1, i, 4);
    const __m256 v10 = _mm256_i32gather_ps(mp + Wp, i, 4), v11 = _mm256_i32gather_ps(mp + Wp + 1, i, 4);
    const __m256 a = _mm256_loadu_ps(ax + q), b = _mm256_loadu_ps(ay + q);
    const __m256 top = _mm256_fmadd_ps(a, _mm256_sub_ps(v01, v00), v00);
    const __m256 bottom = _mm256_fmadd_ps(a, _mm256_sub_ps(v11, v10), v10);
    _mm256_storeu_ps(out + q, _mm256_fmadd_ps(b, _mm256_sub_ps(bottom, top), top));
  }
}

static const bool have_avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#endif

int64_t padded_taps(const float* coords, int64_t n, int32_t W, int32_t H, int32_t* pidx, float* ax, float* ay) {
  int64_t done = 0, nonfinite = 0;
#ifdef CIR_HAVE_AVX2_PATH
  if (have_avx2) {
    nonfinite = padded_taps_avx2(coords, n, W, H, pidx, ax, ay);
    done = n - n % 8;
  }
#endif
  return nonfinite + padded_taps_impl(coords + 2 * done, n - done, W, H, pidx + done, ax + done, ay + done);
}
CIR_CLONES int64_t padded_taps(const double* coords, int64_t n, int32_t W, int32_t H, int32_t* pidx, double* ax,
                               double* ay) {
  return padded_taps_impl(coords, n, W, H, pidx, ax, ay);
}
void padded_blend(const float* mp, int32_t Wp, const int32_t* pidx, const float* ax, const float* ay, int64_t n,
                  float* out) {
  int64_t done = 0;
#ifdef CIR_HAVE_AVX2_PATH
  if (have_avx2) {
    padded_blend_avx2(mp, Wp, pidx, ax, ay, n, out);
    done = n - n % 8;
  }
#endif
  padded_blend_impl(mp, Wp, pidx + done, ax + done, ay + done, n - done, out + done);
}
CIR_CLONES void padded_blend(const double* mp, int32_t Wp, const int32_t* pidx, const double* ax, const double* ay,
                             int64_t n, double* out) {
  padded_blend_impl(mp, Wp, pidx, ax, ay, n, out);
}
void padded_coord_grad(const float* mp, int32_t Wp, const int32_t* pidx, const float* ax, const float* ay,
                       const float* g, int64_t n, float* gx, float* gy) {
  int64_t done = 0;
#ifdef CIR_HAVE_AVX2_PATH
  if (have_avx2) {
    padded_coord_grad_avx2(mp, Wp, pidx, ax, ay, g, n, gx, gy);
    done = n - n % 8;
  }
#endif
  padded_coord_grad_impl(mp, Wp, pidx + done, ax + done, ay + done, g + done, n - done, gx + done, gy + done);
}
CIR_CLONES void padded_coord_grad(const double* mp, int32_t Wp, const int32_t* pidx, const double* ax,
                                  const double* ay, const double* g, int64_t n, double* gx, double* gy) {
  padded_coord_grad_impl(mp, Wp, pidx, ax, ay, g, n, gx, gy);
}
void padded_coord_grad_xy(const float* mp, int32_t Wp, const int32_t* pidx, const float* ax, const float* ay,
                          const float* g, int64_t n, float* gxy) {
  int64_t done = 0;
#ifdef CIR_HAVE_AVX2_PATH
  if (have_avx2) {
    padded_coord_grad_xy_avx2(mp, Wp, pidx, ax, ay, g, n, gxy);
    done = n - n % 8;
  }
#endif
  padded_coord_grad_xy_impl(mp, Wp, pidx + done, ax + done, ay + done, g + done, n - done, gxy + 2 * done);
}
CIR_CLONES void padded_coord_grad_xy(const double* mp, int32_t Wp, const int32_t* pidx, const double* ax,
                                     const double* ay, const double* g, int64_t n, double* gxy) {
  padded_coord_grad_xy_impl(mp, Wp, pidx, ax, ay, g, n, gxy);
}
void padded_scatter(float* gp, int32_t Wp, const int32_t* pidx, const float* ax, const float* ay, const float* g,
                    int64_t n) {
  padded_scatter_impl(gp, Wp, pidx, ax, ay, g, n);
}
void padded_scatter(double* gp, int32_t Wp, const int32_t* pidx, const double* ax, const double* ay,
                    const double* g, int64_t n) {
  padded_scatter_impl(gp, Wp, pidx, ax, ay, g, n);
}

}  // namespace cir
