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

template <typename T>
inline int64_t bilinear_taps_impl(const T* __restrict coords, int64_t n, int32_t W, int32_t H, int32_t* __restrict idx,
                                  T* __restrict w, T* __restrict inside, T* __restrict fx, T* __restrict fy) {
  T nonfinite = 0;  // counted in T so all lanes have the same width
  // Branch-free (selects, min/max, float compares) so that the loop
  // vectorises. Far-away and non-finite coordinates are moved to -2, whose
  // four corners all lie outside: the same zeros, without integer overflow.
  const T lo = T(-2), hx = T(W) + 1, hy = T(H) + 1, big = T(3e38);
  const T wmax = T(W - 1), hmax = T(H - 1);
  const int32_t m = int32_t(n);
#pragma omp simd reduction(+ : nonfinite)
  for (int32_t q = 0; q < m; ++q) {
    T x = coords[2 * q], y = coords[2 * q + 1];
    const bool finite = (std::fabs(x) <= big) & (std::fabs(y) <= big);  // false for NaN and inf
    nonfinite += finite ? T(0) : T(1);
    x = finite ? x : lo;
    y = finite ? y : lo;
    x = std::min(std::max(x, lo), hx);
    y = std::min(std::max(y, lo), hy);
    // floor by truncation (x, y >= -2 here): vectorises where std::floor may not
    const T xt = T(int32_t(x)), yt = T(int32_t(y));
    const T xf = xt - T(xt > x), yf = yt - T(yt > y);
    const T ax = x - xf, ay = y - yf;
    const T kx0 = T(xf >= T(0)) * T(xf <= wmax), kx1 = T(xf >= T(-1)) * T(xf <= wmax - 1);
    const T ky0 = T(yf >= T(0)) * T(yf <= hmax), ky1 = T(yf >= T(-1)) * T(yf <= hmax - 1);
    const int32_t cx0 = int32_t(std::min(std::max(xf, T(0)), wmax));
    const int32_t cx1 = int32_t(std::min(std::max(xf + 1, T(0)), wmax));
    const int32_t cy0 = int32_t(std::min(std::max(yf, T(0)), hmax));
    const int32_t cy1 = int32_t(std::min(std::max(yf + 1, T(0)), hmax));
    idx[q] = cy0 * W + cx0;
    idx[m + q] = cy0 * W + cx1;
    idx[2 * m + q] = cy1 * W + cx0;
    idx[3 * m + q] = cy1 * W + cx1;
    inside[q] = ky0 * kx0;
    inside[m + q] = ky0 * kx1;
    inside[2 * m + q] = ky1 * kx0;
    inside[3 * m + q] = ky1 * kx1;
    w[q] = ky0 * kx0 * (1 - ax) * (1 - ay);
    w[m + q] = ky0 * kx1 * ax * (1 - ay);
    w[2 * m + q] = ky1 * kx0 * (1 - ax) * ay;
    w[3 * m + q] = ky1 * kx1 * ax * ay;
    fx[q] = ax;
    fy[q] = ay;
  }
  return int64_t(nonfinite);
}

template <typename T>
inline void blend_row_impl(const T* m, const int32_t* idx, const T* w, int64_t n, T* out) {
#pragma omp simd
  for (int64_t q = 0; q < n; ++q)
    out[q] = w[q] * m[idx[q]] + w[n + q] * m[idx[n + q]] + w[2 * n + q] * m[idx[2 * n + q]] +
             w[3 * n + q] * m[idx[3 * n + q]];
}

template <typename T>
inline void blend_row_coord_grad_impl(const T* m, const int32_t* idx, const T* inside, const T* fx, const T* fy,
                                      const T* g, int64_t n, T* gx, T* gy) {
#pragma omp simd
  for (int64_t q = 0; q < n; ++q) {
    const T v00 = inside[q] * m[idx[q]], v01 = inside[n + q] * m[idx[n + q]];
    const T v10 = inside[2 * n + q] * m[idx[2 * n + q]], v11 = inside[3 * n + q] * m[idx[3 * n + q]];
    gx[q] += g[q] * ((v01 - v00) * (1 - fy[q]) + (v11 - v10) * fy[q]);
    gy[q] += g[q] * ((v10 - v00) * (1 - fx[q]) + (v11 - v01) * fx[q]);
  }
}

// Single-channel form writing the interleaved (x, y) coordinate gradient directly.
template <typename T>
inline void blend_row_coord_grad_xy_impl(const T* m, const int32_t* idx, const T* inside, const T* fx, const T* fy,
                                         const T* g, int64_t n, T* gxy) {
#pragma omp simd
  for (int64_t q = 0; q < n; ++q) {
    const T v00 = inside[q] * m[idx[q]], v01 = inside[n + q] * m[idx[n + q]];
    const T v10 = inside[2 * n + q] * m[idx[2 * n + q]], v11 = inside[3 * n + q] * m[idx[3 * n + q]];
    gxy[2 * q] = g[q] * ((v01 - v00) * (1 - fy[q]) + (v11 - v10) * fy[q]);
    gxy[2 * q + 1] = g[q] * ((v10 - v00) * (1 - fx[q]) + (v11 - v01) * fx[q]);
  }
}

}  // namespace

#if defined(__GNUC__) && defined(__x86_64__)
#define CIR_HAVE_AVX2_PATH 1

// GCC does not vectorise the generic loop above well (it keeps a scalar
// version hot), so the float case, the one the refiner runs, gets an explicit
// AVX2 path, chosen at run time when the CPU has it.
__attribute__((target("avx2,fma"))) int64_t bilinear_taps_avx2(const float* coords, int64_t n, int32_t W,
                                                               int32_t H, int32_t* idx, float* w, float* inside,
                                                               float* fx, float* fy) {
  const __m256 lo = _mm256_set1_ps(-2.f), hx = _mm256_set1_ps(float(W) + 1), hy = _mm256_set1_ps(float(H) + 1);
  const __m256 big = _mm256_set1_ps(3e38f), zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.f);
  const __m256 wmax = _mm256_set1_ps(float(W - 1)), hmax = _mm256_set1_ps(float(H - 1));
  const __m256 wmax1 = _mm256_set1_ps(float(W - 2)), hmax1 = _mm256_set1_ps(float(H - 2));
  const __m256 minus1 = _mm256_set1_ps(-1.f);
  const __m256 absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  const __m256i Wv = _mm256_set1_epi32(W);
  int64_t nonfinite = 0, q = 0;
  for (; q + 8 <= n; q += 8) {
    const __m256 a = _mm256_loadu_ps(coords + 2 * q), b = _mm256_loadu_ps(coords + 2 * q + 8);
    // de-interleave (x0 y0 x1 y1 ...) into x and y, restoring the order across lanes
    __m256 x = _mm256_shuffle_ps(a, b, _MM_SHUFFLE(2, 0, 2, 0));
    __m256 y = _mm256_shuffle_ps(a, b, _MM_SHUFFLE(3, 1, 3, 1));
    x = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(x), _MM_SHUFFLE(3, 1, 2, 0)));
    y = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(y), _MM_SHUFFLE(3, 1, 2, 0)));
    const __m256 finite = _mm256_and_ps(_mm256_cmp_ps(_mm256_and_ps(x, absmask), big, _CMP_LE_OQ),
                                        _mm256_cmp_ps(_mm256_and_ps(y, absmask), big, _CMP_LE_OQ));
    nonfinite += 8 - __builtin_popcount(_mm256_movemask_ps(finite));
    x = _mm256_min_ps(_mm256_max_ps(_mm256_blendv_ps(lo, x, finite), lo), hx);
    y = _mm256_min_ps(_mm256_max_ps(_mm256_blendv_ps(lo, y, finite), lo), hy);
    const __m256 xf = _mm256_floor_ps(x), yf = _mm256_floor_ps(y);
    const __m256 ax = _mm256_sub_ps(x, xf), ay = _mm256_sub_ps(y, yf);
    const __m256 kx0 = _mm256_and_ps(_mm256_and_ps(_mm256_cmp_ps(xf, zero, _CMP_GE_OQ), _mm256_cmp_ps(xf, wmax, _CMP_LE_OQ)), one);
    const __m256 kx1 = _mm256_and_ps(_mm256_and_ps(_mm256_cmp_ps(xf, minus1, _CMP_GE_OQ), _mm256_cmp_ps(xf, wmax1, _CMP_LE_OQ)), one);
    const __m256 ky0 = _mm256_and_ps(_mm256_and_ps(_mm256_cmp_ps(yf, zero, _CMP_GE_OQ), _mm256_cmp_ps(yf, hmax, _CMP_LE_OQ)), one);
    const __m256 ky1 = _mm256_and_ps(_mm256_and_ps(_mm256_cmp_ps(yf, minus1, _CMP_GE_OQ), _mm256_cmp_ps(yf, hmax1, _CMP_LE_OQ)), one);
    const __m256i cx0 = _mm256_cvttps_epi32(_mm256_min_ps(_mm256_max_ps(xf, zero), wmax));
    const __m256i cx1 = _mm256_cvttps_epi32(_mm256_min_ps(_mm256_max_ps(_mm256_add_ps(xf, one), zero), wmax));
    const __m256i cy0 = _mm256_mullo_epi32(_mm256_cvttps_epi32(_mm256_min_ps(_mm256_max_ps(yf, zero), hmax)), Wv);
    const __m256i cy1 =
        _mm256_mullo_epi32(_mm256_cvttps_epi32(_mm256_min_ps(_mm256_max_ps(_mm256_add_ps(yf, one), zero), hmax)), Wv);
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(idx + q), _mm256_add_epi32(cy0, cx0));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(idx + n + q), _mm256_add_epi32(cy0, cx1));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(idx + 2 * n + q), _mm256_add_epi32(cy1, cx0));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(idx + 3 * n + q), _mm256_add_epi32(cy1, cx1));
    const __m256 k00 = _mm256_mul_ps(ky0, kx0), k01 = _mm256_mul_ps(ky0, kx1);
    const __m256 k10 = _mm256_mul_ps(ky1, kx0), k11 = _mm256_mul_ps(ky1, kx1);
    if (inside) {  // the forward needs only indices and weights
      _mm256_storeu_ps(inside + q, k00);
      _mm256_storeu_ps(inside + n + q, k01);
      _mm256_storeu_ps(inside + 2 * n + q, k10);
      _mm256_storeu_ps(inside + 3 * n + q, k11);
    }
    const __m256 bx = _mm256_sub_ps(one, ax), by = _mm256_sub_ps(one, ay);
    _mm256_storeu_ps(w + q, _mm256_mul_ps(k00, _mm256_mul_ps(bx, by)));
    _mm256_storeu_ps(w + n + q, _mm256_mul_ps(k01, _mm256_mul_ps(ax, by)));
    _mm256_storeu_ps(w + 2 * n + q, _mm256_mul_ps(k10, _mm256_mul_ps(bx, ay)));
    _mm256_storeu_ps(w + 3 * n + q, _mm256_mul_ps(k11, _mm256_mul_ps(ax, ay)));
    if (fx) {
      _mm256_storeu_ps(fx + q, ax);
      _mm256_storeu_ps(fy + q, ay);
    }
  }
  return nonfinite;  // samples from 8 * (n / 8) on are left to the caller
}
#endif

int64_t bilinear_taps(const float* coords, int64_t n, int32_t W, int32_t H, int32_t* idx, float* w, float* inside,
                      float* fx, float* fy) {
#ifdef CIR_HAVE_AVX2_PATH
  static const bool avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  if (avx2 && n >= 8) {
    const int64_t nonfinite = bilinear_taps_avx2(coords, n, W, H, idx, w, inside, fx, fy);
    const int64_t done = n - n % 8;
    if (done == n) return nonfinite;
    // the remainder, through the generic loop on scratch rows laid out like the full ones
    const int64_t m = n - done;
    int32_t ti[4 * 8];
    float tw[4 * 8], tin[4 * 8], tfx[8], tfy[8];
    const int64_t extra = bilinear_taps_impl(coords + 2 * done, m, W, H, ti, tw, tin, tfx, tfy);
    for (int64_t j = 0; fx && j < m; ++j) {
      fx[done + j] = tfx[j];
      fy[done + j] = tfy[j];
    }
    for (int k = 0; k < 4; ++k)
      for (int64_t j = 0; j < m; ++j) {
        idx[k * n + done + j] = ti[k * m + j];
        w[k * n + done + j] = tw[k * m + j];
        if (inside) inside[k * n + done + j] = tin[k * m + j];
      }
    return nonfinite + extra;
  }
#endif
  if (!inside || !fx) {  // the generic loop stores everything: give it scratch
    std::vector<float> scratch(6 * n);
    return bilinear_taps_impl(coords, n, W, H, idx, w, scratch.data(), scratch.data() + 4 * n,
                              scratch.data() + 5 * n);
  }
  return bilinear_taps_impl(coords, n, W, H, idx, w, inside, fx, fy);
}
CIR_CLONES int64_t bilinear_taps(const double* coords, int64_t n, int32_t W, int32_t H, int32_t* idx, double* w,
                                 double* inside, double* fx, double* fy) {
  return bilinear_taps_impl(coords, n, W, H, idx, w, inside, fx, fy);
}
CIR_CLONES void blend_row(const float* m, const int32_t* idx, const float* w, int64_t n, float* out) {
  blend_row_impl(m, idx, w, n, out);
}
CIR_CLONES void blend_row(const double* m, const int32_t* idx, const double* w, int64_t n, double* out) {
  blend_row_impl(m, idx, w, n, out);
}
CIR_CLONES void blend_row_coord_grad(const float* m, const int32_t* idx, const float* inside, const float* fx,
                                     const float* fy, const float* g, int64_t n, float* gx, float* gy) {
  blend_row_coord_grad_impl(m, idx, inside, fx, fy, g, n, gx, gy);
}
CIR_CLONES void blend_row_coord_grad(const double* m, const int32_t* idx, const double* inside, const double* fx,
                                     const double* fy, const double* g, int64_t n, double* gx, double* gy) {
  blend_row_coord_grad_impl(m, idx, inside, fx, fy, g, n, gx, gy);
}

CIR_CLONES void blend_row_coord_grad_xy(const float* m, const int32_t* idx, const float* inside, const float* fx,
                                        const float* fy, const float* g, int64_t n, float* gxy) {
  blend_row_coord_grad_xy_impl(m, idx, inside, fx, fy, g, n, gxy);
}
CIR_CLONES void blend_row_coord_grad_xy(const double* m, const int32_t* idx, const double* inside,
                                        const double* fx, const double* fy, const double* g, int64_t n,
                                        double* gxy) {
  blend_row_coord_grad_xy_impl(m, idx, inside, fx, fy, g, n, gxy);
}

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

// gm[idx[k n + q]] += w[k n + q] g[q] over the four corners k. The two corners
// of a row are usually neighbours in memory: one 2-lane read-modify-write
// (SSE, part of every x86-64) then does the work of two scalar ones.
namespace {
template <typename T>
inline void scatter_pair(T* p, T a, T b) {
  p[0] += a;
  p[1] += b;
}
#if defined(__x86_64__) || defined(__SSE2__)
template <>
inline void scatter_pair<float>(float* p, float a, float b) {
  const __m128 v = _mm_loadl_pi(_mm_setzero_ps(), reinterpret_cast<const __m64*>(p));
  _mm_storel_pi(reinterpret_cast<__m64*>(p), _mm_add_ps(v, _mm_setr_ps(a, b, 0.f, 0.f)));
}
template <>
inline void scatter_pair<double>(double* p, double a, double b) {
  _mm_storeu_pd(p, _mm_add_pd(_mm_loadu_pd(p), _mm_setr_pd(a, b)));
}
#endif

template <typename T>
inline void scatter_row_impl(T* gm, const int32_t* idx, const T* w, const T* g, int64_t n) {
  for (int64_t q = 0; q < n; ++q) {
    const T gq = g[q];
    const int32_t i00 = idx[q], i01 = idx[n + q], i10 = idx[2 * n + q], i11 = idx[3 * n + q];
    const T g00 = w[q] * gq, g01 = w[n + q] * gq, g10 = w[2 * n + q] * gq, g11 = w[3 * n + q] * gq;
    if (i01 == i00 + 1 && i11 == i10 + 1) {
      scatter_pair(gm + i00, g00, g01);
      scatter_pair(gm + i10, g10, g11);
    } else {  // at the map's edge the clamped corners coincide: one at a time
      gm[i00] += g00;
      gm[i01] += g01;
      gm[i10] += g10;
      gm[i11] += g11;
    }
  }
}
}  // namespace

void scatter_row(float* gm, const int32_t* idx, const float* w, const float* g, int64_t n) {
  scatter_row_impl(gm, idx, w, g, n);
}
void scatter_row(double* gm, const int32_t* idx, const double* w, const double* g, int64_t n) {
  scatter_row_impl(gm, idx, w, g, n);
}

}  // namespace cir
